"""`motionlm export`: a checkpoint -> an export directory (see `motionlm.export`)."""

from __future__ import annotations

import argparse
import json

from motionlm.export import FORMATS, export_model
from motionlm.runtime import QUANTIZATIONS, SPEC_FILE


def add_cli(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="RUN dir, step dir or pretrained_model dir")
    parser.add_argument("--format", choices=FORMATS, default="onnx", dest="fmt")
    parser.add_argument("--out", required=True, help="export directory to write")
    parser.add_argument(
        "--tolerance", type=float, default=1e-4, help="max abs diff allowed vs the eager model"
    )
    parser.add_argument("--no-check", action="store_true", help="skip the parity checks")
    parser.add_argument(
        "--quantize",
        choices=QUANTIZATIONS,
        default=None,
        help="int8: the decoder step's MatMul weights as int8 (onnxruntime dynamic "
        "quantisation; logits head and embedding tables stay float; ONNX only)",
    )
    parser.add_argument(
        "--check-data",
        default=None,
        help="dataset dir: also check parity on its logged closing windows (data_* keys)",
    )


def run_cli(args: argparse.Namespace) -> int:
    from motionlm.checkpoint import load_pretrained

    pre = load_pretrained(args.model)
    out = export_model(
        pre,
        args.out,
        args.fmt,
        args.tolerance,
        check=not args.no_check,
        quantize=args.quantize,
        check_data=args.check_data,
    )
    spec = json.loads((out / SPEC_FILE).read_text())
    total = sum(f["bytes"] for f in spec["files"].values())
    print(f"exported {args.model} -> {out} ({args.fmt}, {total / 1e6:.2f} MB)")
    for k, v in spec["parity"].items():
        print(f"  {k}: {v:.3g}")
    return 0
