"""Pre-training runs: the config a run resolves to, and `pretrain`.

    from motionlm.train.pretrain import pretrain
    result = pretrain("data/highway", "runs/pre", overrides=["max_steps=3000"])
    result = pretrain("data/highway", "runs/pre", resume=True)             # continue bit-exactly

    torchrun --nproc_per_node 2 -m motionlm.cli pretrain --data data/highway --out runs/pre

A run's config is resolved in layers (`resolve_config`): the defaults <- RUN/config.json (with
--resume: the run's own settings) <- a JSON config file <- `key=value` overrides (nested keys
with dots, values parsed as JSON; a misspelled key is an error that suggests the closest
one). RUN/config.json is the resolved config. The command line is `motionlm pretrain`
(motionlm/cli/pretrain.py); `python -m motionlm.cli pretrain` runs that same command, which is
what torchrun starts in every process (`torchrun ... -m motionlm.cli pretrain ...`).
"""

from __future__ import annotations

import copy
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from motionlm.config import ConfigError, merge_config, read_json_object


def resolve_config(
    base: Any,
    config_file: str | os.PathLike | None,
    overrides: Sequence[str],
    run: Path,
    resume: bool,
    mode: str = "pretrain",
):
    """base defaults <- RUN/config.json (resume) <- config_file <- overrides.

    On resume, keys the run's config.json lacks (it was written before they existed) take
    the values the run was trained with, `DEFAULTS_BEFORE_RECIPE` of its mode, not today's
    defaults."""
    layers = []
    if resume and (run / "checkpoints").is_dir() and not (run / "config.json").exists():
        # Defaults in place of the run's settings would continue a different schedule.
        raise ConfigError(
            f"--resume: run config {run / 'config.json'} is missing (the run's lr, max_steps "
            "and other settings are unknown)"
        )
    if resume and (run / "config.json").exists():
        from motionlm.train.loop import DEFAULTS_BEFORE_RECIPE

        p = run / "config.json"
        saved = read_json_object(p, "run config")
        run_mode = saved.pop("mode", None)
        run_mode = run_mode if isinstance(run_mode, str) else mode
        saved.pop("init", None)
        recorded = _with_missing(saved, DEFAULTS_BEFORE_RECIPE.get(run_mode, {}))
        layers.append((f"run config {p}", recorded))
    if config_file:
        p = Path(config_file)
        layers.append((f"config file {p}", read_json_object(p, "config file")))
    return merge_config(base, layers, list(overrides))


def _with_missing(data: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """`data` with the (nested) keys of `defaults` it lacks added; `data` wins."""
    out = copy.deepcopy(defaults)
    for k, v in data.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _with_missing(v, out[k])
        else:
            out[k] = v
    return out


def pretrain(
    data: str | os.PathLike | Sequence[str | os.PathLike],
    out: str | os.PathLike,
    config_file: str | os.PathLike | None = None,
    overrides: Sequence[str] = (),
    resume: bool = False,
):
    """Pre-train (or with `resume` continue) the run `out` on every actor of `data`."""
    from motionlm.train.loop import TrainConfig, train

    cfg = resolve_config(TrainConfig(), config_file, overrides, Path(out), resume, "pretrain")
    return train(cfg, data, out, resume=resume, mode="pretrain")


def is_rank0() -> bool:
    """Whether this is the process that prints (rank 0 under torchrun, or the only one)."""
    return os.environ.get("RANK", "0") == "0"
