"""`motionlm pretrain`: pre-train the scene encoder + joint decoder on every actor.

    motionlm pretrain --data data/highway --out runs/pre
    motionlm pretrain --data data/highway --out runs/pre --config my.json max_steps=3000 model.d_model=192
    motionlm pretrain --data data/highway --out runs/pre --resume            # continue bit-exactly
    torchrun --nproc_per_node 2 -m motionlm.cli pretrain --data data/highway --out runs/pre

Overrides are `key=value` or `--key=value` (nested keys with dots, values parsed as JSON);
a misspelled key is an error that suggests the closest one. RUN/config.json is the resolved
config. With --resume the run's own config.json is the base (overrides such as a larger
max_steps still apply). The run itself is `motionlm.train.pretrain.pretrain`.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any


def add_common_cli(parser: argparse.ArgumentParser) -> None:
    """The options `pretrain` and `finetune` share: data, run dir, config file, overrides."""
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


def print_result(result: Any) -> None:
    print(f"run: {result.run_dir}  step {result.step}  checkpoint {result.checkpoint}")
    print(f"parameters: {result.num_parameters:,}  final train loss {result.train_loss:.4f}")
    for k, v in result.val.items():
        print(f"  {k}: {v:.4f}")


def add_cli(parser: argparse.ArgumentParser) -> None:
    add_common_cli(parser)


def run_cli(args: argparse.Namespace) -> int:
    from motionlm.train.pretrain import is_rank0, pretrain

    result = pretrain(args.data, args.out, args.config, args.overrides, resume=args.resume)
    if result is not None and is_rank0():
        print_result(result)
    return 0
