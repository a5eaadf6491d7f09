"""`motionlm tokenizer`: fit a k-disks vocabulary, report reconstruction statistics.

    motionlm tokenizer fit --data data/highway --kind kdisks --size 2048 --out vocab.safetensors
    motionlm tokenizer stats --data data/highway                     # default Verlet tokenizer
    motionlm tokenizer stats --data data/highway --vocab vocab.safetensors --json stats.json
    motionlm tokenizer stats --data data/highway --kind verlet --preset motionlm

`stats` prints the greedy reconstruction error (ADE, FDE, max in metres at 1, 3, 5, 8 s), the
token usage (entropy in bits, dead tokens) and the share of clipped steps
(`motionlm.tokenizer.stats`).
"""

from __future__ import annotations

import argparse

from motionlm.cli import CliError


def add_cli(parser: argparse.ArgumentParser) -> None:
    from motionlm.tokenizer import KDisksConfig

    sub = parser.add_subparsers(dest="action", required=True)
    fit = sub.add_parser("fit", help="fit a k-disks vocabulary on a dataset")
    fit.add_argument("--data", required=True, help="dataset directory (motionlm collect)")
    fit.add_argument("--kind", default="kdisks", choices=["kdisks"], help="only k-disks is fitted")
    fit.add_argument("--size", type=int, default=KDisksConfig.size, help="vocabulary size V")
    fit.add_argument("--out", required=True, help="output tokenizer .safetensors")
    fit.add_argument("--seed", type=int, default=0, help="window sampling and k-disks seed")
    fit.add_argument("--max-windows", type=int, default=5000, help="windows sampled for actions")
    fit.add_argument(
        "--heading-weight", type=float, default=KDisksConfig.heading_weight, help="metres/radian"
    )
    fit.add_argument("--refine", action="store_true", help="move tokens to their disk means")
    fit.add_argument("--coverage", type=float, default=0.99, help="share of actions within r")

    st = sub.add_parser("stats", help="reconstruction error and token usage on a dataset")
    st.add_argument("--data", required=True, help="dataset directory")
    st.add_argument("--kind", default=None, choices=["verlet", "kdisks"], help="default verlet")
    st.add_argument("--vocab", default=None, help="tokenizer .safetensors (needed for kdisks)")
    st.add_argument("--preset", default="default", help="Verlet preset: default | motionlm")
    st.add_argument("--max-windows", type=int, default=2000, help="windows sampled")
    st.add_argument("--seed", type=int, default=0, help="window sampling seed")
    st.add_argument("--json", default=None, help="also write the statistics to this JSON file")


def run_cli(args: argparse.Namespace) -> int:
    return run_fit(args) if args.action == "fit" else run_stats(args)


def run_fit(args: argparse.Namespace) -> int:
    from motionlm.tokenizer import KDisksConfig, save_tokenizer
    from motionlm.tokenizer.stats import (
        dataset_windows,
        fit_kdisks_tokenizer,
        format_stats,
        reconstruction_stats,
    )

    windows = dataset_windows(args.data, KDisksConfig.token_dt, args.max_windows, args.seed)
    try:
        tok, radius, actions = fit_kdisks_tokenizer(
            windows,
            args.size,
            seed=args.seed,
            heading_weight=args.heading_weight,
            refine=args.refine,
            coverage=args.coverage,
        )
    except ValueError as e:
        raise CliError(f"dataset {args.data}: {e} (--max-windows, --size)") from None
    save_tokenizer(tok, args.out)
    report = reconstruction_stats(tok, windows)
    print(f"k-disks: {args.size} tokens, radius {radius:.4f} m, {actions} actions")
    print(format_stats(report))
    print(f"wrote {args.out}")
    return 0


def run_stats(args: argparse.Namespace) -> int:
    from motionlm.config import save_json
    from motionlm.tokenizer.stats import dataset_windows, format_stats, reconstruction_stats

    tok = _tokenizer(args)
    windows = dataset_windows(args.data, tok.token_dt, args.max_windows, args.seed)
    report = reconstruction_stats(tok, windows)
    report["data"] = str(args.data)
    report["tokenizer"] = tok.to_dict()
    print(format_stats(report))
    if args.json:
        save_json(report, args.json)
        print(f"wrote {args.json}")
    return 0


def _tokenizer(args: argparse.Namespace):
    """--vocab FILE, or the Verlet tokenizer of --preset."""
    from motionlm.tokenizer import VerletConfig, VerletTokenizer, load_tokenizer

    if args.vocab is not None:
        tok = load_tokenizer(args.vocab)
        if args.kind is not None and args.kind != tok.kind:
            raise CliError(f"--kind {args.kind} but {args.vocab} holds a {tok.kind} tokenizer")
        return tok
    if args.kind == "kdisks":
        raise CliError("--kind kdisks needs --vocab FILE (fit one with `motionlm tokenizer fit`)")
    return VerletTokenizer(VerletConfig.preset(args.preset))
