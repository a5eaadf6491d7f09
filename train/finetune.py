"""`motionlm finetune`: fine-tune a pre-trained model on good driving.

    motionlm finetune --init runs/pre --data data/highway --out runs/ft
    motionlm finetune --init runs/pre/checkpoints/002000 --data data/highway --out runs/ft lr=1e-4
    motionlm finetune --init runs/pre --data data/highway --out runs/ft --resume
    motionlm finetune --init runs/pre --data data/highway --out runs/ft --catk   # closed loop
    torchrun --nproc_per_node 2 -m motionlm.train.finetune --init runs/pre --data ... --out ...

The model, tokenizer and feature config come from the checkpoint (strictly loaded; a dataset
whose dt differs is refused). Windows are centred on "good" agents only (driver label in
`good_labels` and never crashed / off road), the loss is on the centre agent (slot 0, the
policy) unless `loss_agents=all`, and the encoder trains at `encoder_lr_scale` (default 0.1)
of the lower fine-tuning lr (default 3e-4; `freeze_encoder=true` freezes it instead).
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import replace
from pathlib import Path

from motionlm.train.pretrain import _is_rank0, add_common_cli, print_result, resolve_config
from motionlm.train.pretrain import main as _main

log = logging.getLogger(__name__)


def add_cli(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--init",
        required=True,
        metavar="RUN_OR_CKPT",
        help="pre-trained run dir, step dir or pretrained_model dir",
    )
    parser.add_argument("--catk", action="store_true", help="closed-loop CAT-K fine-tuning")
    add_common_cli(parser)


def run_cli(args: argparse.Namespace) -> int:
    from motionlm.train.loop import TrainConfig, train

    base = TrainConfig.finetune_defaults()
    if args.catk:
        # CAT-K's fine-tuning settings: lr 5e-5, no label smoothing (see motionlm.train.catk).
        base = replace(base, catk=True, lr=5e-5, label_smoothing=0.0)
    cfg = resolve_config(base, args.config, args.overrides, Path(args.out), args.resume)
    result = train(cfg, args.data, args.out, init=args.init, resume=args.resume, mode="finetune")
    if _is_rank0():
        print_result(result)
    return 0


def main(argv: list[str] | None = None) -> int:
    return _main(argv, command="finetune")


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    raise SystemExit(main())
