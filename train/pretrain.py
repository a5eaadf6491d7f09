"""`motionlm pretrain`: pre-train the scene encoder + joint decoder on every actor.

    motionlm pretrain --data data/highway --out runs/pre
    motionlm pretrain --data data/highway --out runs/pre --config my.json max_steps=3000 model.d_model=192
    motionlm pretrain --data data/highway --out runs/pre --resume            # continue bit-exactly
    torchrun --nproc_per_node 2 -m motionlm.train.pretrain --data data/highway --out runs/pre

Overrides are `key=value` or `--key=value` (nested keys with dots, values parsed as JSON);
a misspelled key is an error that suggests the closest one. RUN/config.json is the resolved
config. With --resume the run's own config.json is the base (overrides such as a larger
max_steps still apply).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path
from typing import Any

from motionlm.config import ConfigError, merge_config, read_json_object

log = logging.getLogger(__name__)


def add_common_cli(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data",
        action="append",
        required=True,
        metavar="DIR",
        help="dataset directory (repeat to concatenate several)",
    )
    parser.add_argument("--out", required=True, metavar="RUN", help="run directory")
    parser.add_argument("--config", metavar="FILE", help="JSON file of TrainConfig keys")
    parser.add_argument("--resume", action="store_true", help="continue from RUN's last checkpoint")
    parser.add_argument(
        "overrides", nargs="*", metavar="key=value", help="config overrides, e.g. lr=3e-4"
    )
    from motionlm.train.loop import TrainConfig

    keys = ", ".join(f.name for f in dataclasses.fields(TrainConfig))
    parser.epilog = (
        f"config keys (motionlm.train.loop.TrainConfig): {keys}; nested: model.*, features.*"
    )
    # `--key=value` overrides: unknown options become overrides instead of argparse errors.
    parser.parse_args = _parse_with_overrides.__get__(parser)  # type: ignore[method-assign]


def _parse_with_overrides(
    self: argparse.ArgumentParser, args: list[str] | None = None, namespace: Any = None
) -> argparse.Namespace:
    ns, extra = argparse.ArgumentParser.parse_known_args(self, args, namespace)
    bad = [x for x in extra if not (x.startswith("--") and "=" in x)]
    if bad:
        self.error(f"unrecognized arguments: {' '.join(bad)} (overrides look like key=value)")
    ns.overrides = list(ns.overrides or []) + extra
    return ns


def add_cli(parser: argparse.ArgumentParser) -> None:
    add_common_cli(parser)


def resolve_config(
    base: Any, config_file: str | None, overrides: list[str], run: Path, resume: bool
):
    """base defaults <- RUN/config.json (resume) <- --config FILE <- overrides."""
    layers = []
    if resume and (run / "checkpoints").is_dir() and not (run / "config.json").exists():
        # Defaults in place of the run's settings would continue a different schedule.
        raise ConfigError(
            f"--resume: run config {run / 'config.json'} is missing (the run's lr, max_steps "
            "and other settings are unknown)"
        )
    if resume and (run / "config.json").exists():
        p = run / "config.json"
        saved = read_json_object(p, "run config")
        saved.pop("mode", None)
        saved.pop("init", None)
        layers.append((f"run config {p}", saved))
    if config_file:
        p = Path(config_file)
        layers.append((f"config file {p}", read_json_object(p, "config file")))
    return merge_config(base, layers, overrides)


def print_result(result: Any) -> None:
    print(f"run: {result.run_dir}  step {result.step}  checkpoint {result.checkpoint}")
    print(f"parameters: {result.num_parameters:,}  final train loss {result.train_loss:.4f}")
    for k, v in result.val.items():
        print(f"  {k}: {v:.4f}")


def run_cli(args: argparse.Namespace) -> int:
    from motionlm.train.loop import TrainConfig, train

    cfg = resolve_config(TrainConfig(), args.config, args.overrides, Path(args.out), args.resume)
    result = train(cfg, args.data, args.out, resume=args.resume, mode="pretrain")
    if result is not None and _is_rank0():
        print_result(result)
    return 0


def _is_rank0() -> bool:
    import os

    return os.environ.get("RANK", "0") == "0"


def main(argv: list[str] | None = None, command: str = "pretrain") -> int:
    """Entry point for `python -m motionlm.train.pretrain` (torchrun)."""
    from motionlm.cli import main as cli_main

    return cli_main([command, *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    raise SystemExit(main())
