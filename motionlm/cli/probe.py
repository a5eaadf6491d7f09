"""`motionlm probe gap|lane|brake`: does a model react to what a driver must react to?

    motionlm probe gap --model runs/ft --data data/highway500            # brake for a car ahead?
    motionlm probe lane --model runs/ft --data data/highway500 --json lane.json
    motionlm probe brake --model runs/ft --data data/highway500 --rollouts 16 --scenes all

Open-road ego windows of the dataset (by default its held-out tail, `--scenes held-out`) are
edited and the ego's sampled futures read; what each probe measures is described in
`motionlm.eval.probes`. Prints a table; `--json FILE` also writes the numbers.
"""

from __future__ import annotations

import argparse

from motionlm.cli import CliError


def add_cli(parser: argparse.ArgumentParser) -> None:
    from motionlm.eval.probes import PROBES

    parser.add_argument(
        "probe",
        choices=PROBES,
        help="gap: a slower car ahead at several gaps; lane: the ego off its lane centre; "
        "brake: no car ahead at all",
    )
    parser.add_argument("--model", required=True, help="run, checkpoint or pretrained_model dir")
    parser.add_argument("--data", required=True, help="dataset directory (motionlm collect)")
    parser.add_argument(
        "--rollouts",
        type=int,
        default=None,
        help="sampled futures per window (default: 32 for gap and brake, 16 for lane)",
    )
    parser.add_argument(
        "--scenes",
        default="held-out",
        help="held-out (every 3rd of the dataset's last 12 %%, the default) | all | a list "
        "such as 0,4,10-19",
    )
    parser.add_argument("--json", default=None, metavar="OUT", help="also write the result here")


def parse_scenes(text: str, num_scenes: int) -> list[int] | None:
    """--scenes text -> scene indices (None: the probes' held-out default)."""
    text = text.strip().lower()
    if text == "held-out":
        return None
    if text == "all":
        return list(range(num_scenes))
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        try:
            first, last = int(lo), int(hi or lo)
        except ValueError:
            raise CliError(f"--scenes {text!r}: expected held-out, all or e.g. 0,4,10-19") from None
        if not 0 <= first <= last < num_scenes:
            raise CliError(f"--scenes {part.strip()}: the dataset has scenes 0..{num_scenes - 1}")
        out += range(first, last + 1)
    return out


def run_cli(args: argparse.Namespace) -> int:
    from motionlm.checkpoint import check_dataset_compatible, load_pretrained
    from motionlm.config import save_json
    from motionlm.dataset import Dataset
    from motionlm.eval.probes import format_probe, open_road_windows, run_probe

    if args.rollouts is not None and args.rollouts < 1:
        raise CliError(f"--rollouts must be >= 1, got {args.rollouts}")
    pre = load_pretrained(args.model)
    ds = Dataset(args.data)
    check_dataset_compatible(pre, float(ds.info["dt"]), f"--data {args.data}")
    windows = open_road_windows(ds, pre.features, parse_scenes(args.scenes, len(ds)))
    if not windows:
        raise CliError(
            f"--data {args.data}: no open-road ego windows (4 s of logged future, no car within "
            f"60 m ahead in the lane) in --scenes {args.scenes}"
            + (" (a small dataset: try --scenes all)" if args.scenes == "held-out" else "")
        )
    result = run_probe(args.probe, pre, windows, args.rollouts)
    result = {"model": str(args.model), "data": str(args.data), **result}
    print(format_probe(result))
    if args.json:
        save_json(result, args.json)
        print(f"wrote {args.json}")
    return 0
