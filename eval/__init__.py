"""Evaluation: closed-loop driving in highway-env, metrics, open-loop metrics, reports, rerun.

    from motionlm.agent import load_policy
    from motionlm.eval import evaluate, run_episode
    summary = evaluate("runs/ft", episodes=20, seed=100000, out_dir="runs/eval", workers=2)
    row, log = run_episode(load_policy("expert"), "highway-v0", seed=100000)

The policies that drive (and their controller) live in `motionlm.agent`. Modules: `metrics`
(registry), `closed_loop` (episodes, workers, outputs), `open_loop` (minADE / minFDE / miss /
overlap), `scenarios` (intervention scenario replay), `probes`, `report` (markdown + PNGs),
`viz` (rerun). The commands over them (`motionlm eval`, `viz`, `probe`) are in
motionlm/cli/. Names below are imported lazily so
`import motionlm.eval.metrics` does not pull in highway-env or torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY: dict[str, str] = {
    "evaluate": "closed_loop",
    "evaluate_with_baselines": "closed_loop",
    "run_episode": "closed_loop",
    "run_episodes": "closed_loop",
    "EVAL_SEED": "closed_loop",
    "EpisodeLog": "metrics",
    "register_metric": "metrics",
    "compute_metrics": "metrics",
    "aggregate_metrics": "metrics",
    "evaluate_open_loop": "open_loop",
    "write_report": "report",
    "record_episode": "viz",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"motionlm.eval.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'motionlm.eval' has no attribute {name!r}")
