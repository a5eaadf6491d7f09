"""`motionlm tokenizer`: fit a k-disks vocabulary, report reconstruction statistics.

    motionlm tokenizer fit --data data/highway --kind kdisks --size 2048 --out vocab.safetensors
    motionlm tokenizer stats --data data/highway                     # default Verlet tokenizer
    motionlm tokenizer stats --data data/highway --vocab vocab.safetensors --json stats.json
    motionlm tokenizer stats --data data/highway --kind verlet --preset motionlm
    motionlm tokenizer stats --data data/womd --suggest --clip-target 0.005   # Verlet ranges
    motionlm tokenizer fit --data data/womd --types car,truck --out vocab.safetensors

`stats` prints the greedy reconstruction error (ADE, FDE, max in metres at 1, 3, 5, 8 s), the
token usage (entropy in bits, dead tokens) and the share of clipped steps
(`motionlm.tokenizer.stats`), then per agent type a markdown table: agent windows, clipped
steps and the mean / max round-trip error at 1, 3, 5, 8 s over all and over unclipped agents.
`--suggest` adds the smallest Verlet ranges that keep each type under `--clip-target`
clipped steps, the tokenizer config for the vehicle types (`--suggest-types`) as the value of
the training config's `tokenizer` key, and that config's measured clip rate on the same
windows. `--types` keeps windows whose centre agent is of those types (and, for `fit`, fits
only the actions of modeled agents of those types).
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
    fit.add_argument("--types", default=None, help="agent types to fit on, e.g. car,truck")

    st = sub.add_parser("stats", help="reconstruction error and token usage on a dataset")
    st.add_argument("--data", required=True, help="dataset directory")
    st.add_argument("--kind", default=None, choices=["verlet", "kdisks"], help="default verlet")
    st.add_argument("--vocab", default=None, help="tokenizer .safetensors (needed for kdisks)")
    st.add_argument("--preset", default="default", help="Verlet preset: default | motionlm")
    st.add_argument("--max-windows", type=int, default=2000, help="windows sampled")
    st.add_argument("--seed", type=int, default=0, help="window sampling seed")
    st.add_argument("--json", default=None, help="also write the statistics to this JSON file")
    st.add_argument("--types", default=None, help="only windows centred on these agent types")
    st.add_argument(
        "--suggest", action="store_true", help="smallest Verlet ranges under --clip-target"
    )
    st.add_argument("--clip-target", type=float, default=0.005, help="share of clipped steps")
    st.add_argument(
        "--suggest-types", default="car,truck", help="types the suggested config must cover"
    )


def _types(text: str | None) -> list[str] | None:
    """'car,truck' -> ['car', 'truck'] (checked); None -> None."""
    if text is None:
        return None
    from motionlm.tokenizer.stats import type_ids

    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise CliError(f"--types {text!r}: name at least one agent type")
    try:
        type_ids(names)
    except ValueError as e:
        raise CliError(f"--types: {e}") from None
    return names


def run_cli(args: argparse.Namespace) -> int:
    return run_fit(args) if args.action == "fit" else run_stats(args)


def run_fit(args: argparse.Namespace) -> int:
    import numpy as np

    from motionlm.tokenizer import KDisksConfig, save_tokenizer
    from motionlm.tokenizer.stats import (
        dataset_typed_windows,
        fit_kdisks_tokenizer,
        format_stats,
        reconstruction_stats,
        type_ids,
    )

    types = _types(args.types)
    windows, kinds = dataset_typed_windows(
        args.data, KDisksConfig.token_dt, args.max_windows, args.seed, types
    )
    keep = None if types is None else np.isin(kinds, type_ids(types))
    try:
        tok, radius, actions = fit_kdisks_tokenizer(
            windows,
            args.size,
            seed=args.seed,
            heading_weight=args.heading_weight,
            refine=args.refine,
            coverage=args.coverage,
            keep=keep,
        )
    except ValueError as e:
        raise CliError(f"dataset {args.data}: {e} (--max-windows, --size)") from None
    save_tokenizer(tok, args.out)
    report = reconstruction_stats(tok, windows)
    fitted_on = f" of {', '.join(types)}" if types else ""
    print(f"k-disks: {args.size} tokens, radius {radius:.4f} m, {actions} actions{fitted_on}")
    print(format_stats(report))
    print(f"wrote {args.out}")
    return 0


def run_stats(args: argparse.Namespace) -> int:
    from motionlm.config import save_json
    from motionlm.tokenizer.stats import (
        dataset_typed_windows,
        format_stats,
        format_type_table,
        reconstruction_stats,
    )

    tok = _tokenizer(args)
    types = _types(args.types)
    windows, kinds = dataset_typed_windows(
        args.data, tok.token_dt, args.max_windows, args.seed, types
    )
    report = reconstruction_stats(tok, windows, agent_types=kinds)
    report["data"] = str(args.data)
    report["tokenizer"] = tok.to_dict()
    print(format_stats(report))
    print()
    print(format_type_table(report["by_type"]))
    if args.suggest:
        report["suggestion"] = _suggest(args, tok, windows, kinds, report)
    if args.json:
        save_json(report, args.json)
        print(f"wrote {args.json}")
    return 0


def _suggest(args: argparse.Namespace, tok, windows, kinds, report) -> dict:
    """Print and return `suggest_verlet_range` of the report, with the suggested config's
    clip rate per type measured on the same windows ("measured_clip_rate")."""
    from motionlm.tokenizer import VerletConfig, build_tokenizer
    from motionlm.tokenizer.stats import (
        format_suggestion,
        reconstruction_stats,
        suggest_verlet_range,
    )

    base = tok.cfg if isinstance(getattr(tok, "cfg", None), VerletConfig) else VerletConfig()
    try:
        sug = suggest_verlet_range(
            report, args.clip_target, _types(args.suggest_types) or (), base=base
        )
    except ValueError as e:
        raise CliError(f"--suggest: {e}") from None
    print()
    print(format_suggestion(sug))
    if sug["config"] is not None:
        check = reconstruction_stats(build_tokenizer(sug["config"]), windows, agent_types=kinds)
        sug["measured_clip_rate"] = {t: r["clip_rate"] for t, r in check["by_type"].items()}
        print(
            "measured with it: "
            + ", ".join(f"{t} {100 * c:.3f} %" for t, c in sug["measured_clip_rate"].items())
            + " clipped steps"
        )
    return sug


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
