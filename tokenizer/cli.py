"""`motionlm tokenizer`: fit a k-disks vocabulary, report reconstruction statistics.

    motionlm tokenizer fit --data data/highway --kind kdisks --size 2048 --out vocab.safetensors
    motionlm tokenizer stats --data data/highway                     # default Verlet tokenizer
    motionlm tokenizer stats --data data/highway --vocab vocab.safetensors --json stats.json
    motionlm tokenizer stats --data data/highway --kind verlet --preset motionlm

`stats` prints the greedy reconstruction error (ADE, FDE, max in metres at 1, 3, 5, 8 s), the
token usage (entropy in bits, dead tokens) and the share of clipped steps.
"""

from __future__ import annotations

import argparse
import json
import logging
from typing import Any

from motionlm.cli import CliError
from motionlm.config import save_json
from motionlm.features import FeatureConfig
from motionlm.tokenizer import (
    KDisksConfig,
    KDisksTokenizer,
    MotionTokenizer,
    VerletConfig,
    VerletTokenizer,
    fit_kdisks,
    load_tokenizer,
    save_tokenizer,
)
from motionlm.tokenizer.stats import local_actions, reconstruction_stats, sample_windows

logger = logging.getLogger(__name__)


def add_cli(parser: argparse.ArgumentParser) -> None:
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


def _open_dataset(path: str) -> Any:
    try:
        from motionlm.dataset import Dataset
    except ImportError as e:  # pragma: no cover - the dataset module ships with the package
        raise CliError(f"motionlm.dataset is not available: {e}") from None
    return Dataset(path)


def _windows(args: argparse.Namespace, token_dt: float) -> list:
    ds = _open_dataset(args.data)
    if len(ds) == 0:
        raise CliError(f"dataset {args.data} has no scenes")
    dt = float(ds[0].dt)
    k = round(token_dt / dt)
    if k < 1 or abs(k * dt - token_dt) > 1e-6:
        raise CliError(
            f"tokenizer token_dt={token_dt} is not a multiple of dataset {args.data} dt={dt}"
        )
    cfg = FeatureConfig(dt=dt, token_dt=token_dt)
    windows = sample_windows(ds, cfg, max_windows=args.max_windows, seed=args.seed)
    if not windows:
        raise CliError(f"dataset {args.data}: no windows with a token of future")
    return windows


def _tokenizer(args: argparse.Namespace) -> MotionTokenizer:
    if args.vocab is not None:
        tok = load_tokenizer(args.vocab)
        if args.kind is not None and args.kind != tok.kind:
            raise CliError(f"--kind {args.kind} but {args.vocab} holds a {tok.kind} tokenizer")
        return tok
    if args.kind == "kdisks":
        raise CliError("--kind kdisks needs --vocab FILE (fit one with `motionlm tokenizer fit`)")
    return VerletTokenizer(VerletConfig.preset(args.preset))


def format_stats(report: dict[str, Any]) -> str:
    """A small plain-text table of a `reconstruction_stats` report."""
    u = report["usage"]
    lines = [
        f"{report['kind']} tokenizer, V={report['vocab_size']}: {report['windows']} windows, "
        f"{report['agents']} agents, {report['tokens']} tokens",
        f"{'horizon':>8} {'ADE m':>9} {'FDE m':>9} {'max m':>9} {'max unclipped':>14} {'agents':>7}",
    ]
    for h, r in report["horizons"].items():
        lines.append(
            f"{h:>8} {r['ade']:9.4f} {r['fde']:9.4f} {r['max']:9.4f} "
            f"{r['max_unclipped']:14.4f} {r['count']:7d}"
        )
    lines += [
        f"token entropy {u['entropy_bits']:.2f} bits (max {u['max_entropy_bits']:.2f}), "
        f"dead tokens {u['dead_tokens']}/{report['vocab_size']}, "
        f"clipped {100 * report['share_clipped']:.3f} % of steps "
        f"({100 * report['share_agents_clipped']:.2f} % of agents), "
        f"heading MAE {report['heading_mae_deg']:.3f} deg",
    ]
    return "\n".join(lines)


def run_cli(args: argparse.Namespace) -> int:
    if args.action == "fit":
        token_dt = KDisksConfig.token_dt
        windows = _windows(args, token_dt)
        samples = local_actions(windows)
        if samples.shape[0] < args.size:
            raise CliError(
                f"dataset {args.data}: {samples.shape[0]} actions for a vocabulary of "
                f"{args.size}; sample more windows (--max-windows) or lower --size"
            )
        vocab, radius = fit_kdisks(
            samples,
            args.size,
            seed=args.seed,
            heading_weight=args.heading_weight,
            refine=args.refine,
            coverage=args.coverage,
        )
        tok = KDisksTokenizer(
            vocab,
            KDisksConfig(token_dt=token_dt, size=args.size, heading_weight=args.heading_weight),
        )
        save_tokenizer(tok, args.out)
        report = reconstruction_stats(tok, windows)
        print(f"k-disks: {args.size} tokens, radius {radius:.4f} m, {samples.shape[0]} actions")
        print(format_stats(report))
        print(f"wrote {args.out}")
        return 0
    tok = _tokenizer(args)
    report = reconstruction_stats(tok, _windows(args, tok.token_dt))
    report["data"] = str(args.data)
    report["tokenizer"] = tok.to_dict()
    print(format_stats(report))
    if args.json:
        save_json(report, args.json)
        print(f"wrote {args.json}")
    logger.debug("stats: %s", json.dumps(report))
    return 0
