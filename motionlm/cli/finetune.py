"""`motionlm finetune`: fine-tune a pre-trained model on good driving.

    motionlm finetune --init runs/pre --data data/highway --out runs/ft
    motionlm finetune --init runs/pre/checkpoints/002000 --data data/highway --out runs/ft lr=1e-4
    motionlm finetune --init runs/pre --data data/highway --out runs/ft --resume
    motionlm finetune --init runs/pre --data data/highway --out runs/ft --catk   # closed loop
    torchrun --nproc_per_node 2 -m motionlm.train.finetune --init runs/pre --data ... --out ...

Options and overrides as `motionlm pretrain`'s; the run is `motionlm.train.finetune.finetune`
(what is trained, and the defaults it starts from, are described there).
"""

from __future__ import annotations

import argparse

from motionlm.cli.pretrain import add_common_cli, print_result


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
    from motionlm.train.finetune import finetune
    from motionlm.train.pretrain import is_rank0

    result = finetune(
        args.init,
        args.data,
        args.out,
        args.config,
        args.overrides,
        resume=args.resume,
        catk=args.catk,
    )
    if is_rank0():
        print_result(result)
    return 0
