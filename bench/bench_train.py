"""Training throughput: steps/s, tokens/s, data-wait share and peak RSS of the default config.

    python -m bench.bench_train            # 8 collected highway scenes of 40 s, 3 x 60 steps
    python -m bench.bench_train --quick    # 3 scenes of 15 s, 3 x 8 steps
    python -m bench.bench_train --data data/highway500 --steps 100

Three loader set-ups are measured in one run on the same data and model (round-robin,
twice each), so their ratios compare: tokenising in the loader worker (the default, num_workers=1), tokenising in the main
process under no_grad (num_workers=1), and everything in the main process (num_workers=0).
Rates come from RUN/metrics.jsonl, skipping the first logged interval (warm-up). Peak RSS is
the larger of this process's and its children's (loader workers) maximum resident set.
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def _dataset(root: Path, quick: bool) -> Path:
    from motionlm.train.collect import CollectConfig, collect

    cfg = CollectConfig(
        out=str(root / "data"),
        scenes=3 if quick else 8,
        duration=15.0 if quick else 40.0,
        seed=0,
        workers=1,
    )
    return collect(cfg)


def _rates(run: Path) -> dict[str, float]:
    recs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    tr = [r for r in recs if r["kind"] == "train"][1:] or [r for r in recs if r["kind"] == "train"]
    return {
        "steps_per_s": float(np.mean([r["steps_per_s"] for r in tr])),
        "tokens_per_s": float(np.mean([r["tokens_per_s"] for r in tr])),
        "data_wait_share": float(np.mean([r["data_wait_share"] for r in tr])),
        "num_parameters": float(next(r for r in recs if r["kind"] == "info")["num_parameters"]),
    }


def _peak_rss_mb() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 1024.0  # Linux reports KiB


def measure(data: Path, steps: int, out: Path) -> dict[str, dict[str, Any]]:
    from motionlm.train.loop import TrainConfig, train

    setups = {
        "tokenize_in_worker": {"num_workers": 1, "tokenize_in": "worker"},
        "tokenize_in_main": {"num_workers": 1, "tokenize_in": "main"},
        "no_workers": {"num_workers": 0, "tokenize_in": "main"},
    }
    # Round-robin A B C C B A: the shared machine's load drifts, so each set-up sees both the
    # early and the late part of the run and the ratios compare like with like.
    order = [*setups, *reversed(list(setups))]
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in setups}
    for k, name in enumerate(order):
        kw = setups[name]
        cfg = TrainConfig(
            max_steps=steps,
            log_every=max(steps // 4, 1),
            eval_every=0,
            save_every=0,
            val_rollout_windows=0,
            val_windows=32,
            progress=False,
            **kw,
        )
        t = time.perf_counter()
        train(cfg, data, out / f"{name}-{k}")
        wall = time.perf_counter() - t
        runs[name].append({**_rates(out / f"{name}-{k}"), "wall_s": wall})
    results: dict[str, dict[str, Any]] = {}
    for name, rs in runs.items():
        results[name] = {key: float(np.mean([r[key] for r in rs])) for key in rs[0]}
        results[name]["config"] = {**setups[name], "steps": steps, "repeats": len(rs)}
    return results


def run(quick: bool, data: str | None = None, steps: int | None = None) -> list[dict]:
    from motionlm.train.loop import TrainConfig

    steps = steps or (8 if quick else 60)
    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        root = Path(tmp)
        ds = Path(data) if data else _dataset(root, quick)
        res = measure(ds, steps, root / "runs")
    rss = _peak_rss_mb()
    d = TrainConfig()
    base_cfg = {
        "dataset": str(data) if data else ("3 x 15 s" if quick else "8 x 40 s") + " highway-v0",
        "batch_size": d.batch_size,
        "d_model": d.model.d_model,
        "dec_layers": d.model.dec_layers,
        "steps": steps,
    }
    w, m, z = res["tokenize_in_worker"], res["tokenize_in_main"], res["no_workers"]
    return [
        {
            "name": "train_steps_per_s",
            "value": w["steps_per_s"],
            "unit": "steps/s",
            "goal": None,
            "met": None,
            "baseline": z["steps_per_s"],
            "ratio": w["steps_per_s"] / max(z["steps_per_s"], 1e-9),
            "config": {**base_cfg, "baseline": "num_workers=0", "params": w["num_parameters"]},
        },
        {
            "name": "train_tokens_per_s",
            "value": w["tokens_per_s"],
            "unit": "target tokens/s",
            "goal": None,
            "met": None,
            "baseline": None,
            "ratio": None,
            "config": base_cfg,
        },
        {
            "name": "data_wait_share",
            "value": w["data_wait_share"],
            "unit": "share of step time",
            "goal": "< 0.10",
            "met": bool(w["data_wait_share"] < 0.10),
            "baseline": z["data_wait_share"],
            "ratio": None,
            "config": {**base_cfg, "baseline": "num_workers=0"},
        },
        {
            "name": "tokenize_in_worker_vs_main",
            "value": w["steps_per_s"],
            "unit": "steps/s",
            "goal": "worker >= main (pick the faster as default)",
            "met": bool(w["steps_per_s"] >= m["steps_per_s"]),
            "baseline": m["steps_per_s"],
            "ratio": w["steps_per_s"] / max(m["steps_per_s"], 1e-9),
            "config": {**base_cfg, "main_data_wait_share": m["data_wait_share"]},
        },
        {
            "name": "peak_rss",
            "value": rss,
            "unit": "MiB",
            "goal": None,
            "met": None,
            "baseline": None,
            "ratio": None,
            "config": base_cfg,
        },
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--data", default=None, help="use this dataset instead of collecting one")
    ap.add_argument("--steps", type=int, default=None)
    args = ap.parse_args()
    for e in run(args.quick, args.data, args.steps):
        print(json.dumps(e))


if __name__ == "__main__":
    main()
