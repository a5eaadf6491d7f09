"""`motionlm dagger-probe`: why a DAgger run does (not) beat its BC init (train.dagger.probe).

    motionlm dagger-probe runs/dagger --data data/highway --out runs/dagger/probe
    motionlm dagger-probe runs/dagger --data data/highway --model init round runs/other/ft \\
        --max-windows 256 --out runs/dagger/probe

Writes OUT/probe.json and OUT/probe.md: per round (and per condition of a suite run) the
label content, the visited states against the good-driving data and each model's ego token
NLL on the labelled windows and on good-data windows, and at the labelled states that hold a
small heading error to their lane, which way the expert's first token turns against each
model's first-token probabilities (raw and in the --top-p nucleus). --model entries: "init" (the run's
init checkpoint), "round" (each round's own fine-tuned checkpoint) or a checkpoint path.
"""

from __future__ import annotations

import argparse


def add_cli(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", help="a DAgger run directory (motionlm dagger --out)")
    parser.add_argument(
        "--data",
        default=None,
        help="the good-driving dataset (e.g. the one BC was fine-tuned on); without it the "
        "visited-state comparison and the good-data NLL are left out",
    )
    parser.add_argument(
        "--model",
        nargs="*",
        default=["init", "round"],
        help="checkpoints to measure: 'init', 'round' or paths (default: init round)",
    )
    parser.add_argument("--out", required=True, help="output directory (probe.json, probe.md)")
    parser.add_argument(
        "--max-windows",
        type=int,
        default=512,
        help="labelled windows per round and model (a seeded sample beyond; default 512)",
    )
    parser.add_argument("--max-data-scenes", type=int, default=200, help="good-data scenes read")
    parser.add_argument("--seed", type=int, default=0, help="seed of the window samples")
    parser.add_argument(
        "--top-p",
        type=float,
        default=0.5,
        help="nucleus of the recovery measurement's first token (default 0.5: eval's)",
    )
    parser.add_argument(
        "--heading-band",
        type=float,
        nargs=2,
        default=[0.008, 0.045],
        metavar=("LO", "HI"),
        help="heading errors to the lane (rad) that count as a drift (default 0.008 0.045)",
    )
    parser.add_argument(
        "--edge-near",
        type=float,
        default=3.0,
        metavar="M",
        help="a road edge this close sideways (m) puts a labelled state in an outer lane "
        "(default 3: highway-env's lane centres sit 2 m from its edges)",
    )


def run_cli(args: argparse.Namespace) -> int:
    from motionlm.train.dagger.probe import ProbeConfig, ProbeError, probe_run, write_probe

    if args.max_windows < 1:
        raise ProbeError(f"--max-windows must be >= 1, got {args.max_windows}")
    cfg = ProbeConfig(
        max_windows=args.max_windows,
        seed=args.seed,
        max_data_scenes=args.max_data_scenes,
        recovery_heading_rad=(float(args.heading_band[0]), float(args.heading_band[1])),
        top_p=args.top_p,
        edge_near_m=args.edge_near,
    )
    report = probe_run(args.run, args.data, tuple(args.model), cfg)
    out = write_probe(report, args.out)
    print((out / "probe.md").read_text())
    return 0
