"""`motionlm dagger`: DAgger / HG-DAgger rounds in closed loop (motionlm.train.dagger).

    motionlm dagger --init runs/ft --data data/highway --rounds 3 --episodes 8 --out runs/dagger
    motionlm dagger --init runs/ft --data data/highway --rounds 3 --episodes 8 --out runs/hg \\
        --gate ttc,discrepancy gate.ttc_threshold=2.0 train_steps=300
    motionlm dagger ... --out runs/dagger          # rerun: continues after the last finished round
    motionlm dagger --init runs/womd_ft --data data/womd --env replay --rounds 2 --episodes 16 \\
        --out runs/womd_dagger                     # real logs: rollouts in the log replay
    motionlm dagger ... --rollout-workers 16 --backend ray --address auto   # on a Ray cluster
    motionlm dagger --init runs/ft --data data/highway --suite default --episodes 18 \
        --out runs/dagger_suite                    # rollouts + evaluations in every condition
    motionlm dagger ... --suite default --conditions train,merge,roundabout --episodes 6

Flags and `key=value` overrides set DaggerConfig fields; the round evaluation is
motionlm.eval.closed_loop.evaluate, wired in here (motionlm.train never imports motionlm.eval).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from motionlm.cli import add_backend_args
from motionlm.config import load_config
from motionlm.train.dagger.config import DaggerConfig, DaggerError
from motionlm.train.dagger.gates import parse_gate_kinds


def add_cli(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--init", required=True, help="checkpoint (run / step / pretrained_model dir)"
    )
    parser.add_argument(
        "--data",
        required=True,
        action="append",
        help="good-driving dataset the fine-tuning keeps (repeat to concatenate several)",
    )
    parser.add_argument("--rounds", type=int, default=None)
    parser.add_argument("--episodes", type=int, default=None, help="rollout episodes per round")
    parser.add_argument("--out", required=True, help="run directory (rerun it to resume)")
    parser.add_argument("--beta", choices=("linear", "exp"), default=None)
    parser.add_argument("--beta0", type=float, default=None)
    parser.add_argument("--gate", default=None, help="HG-DAgger gates, e.g. ttc,discrepancy")
    parser.add_argument("--label-horizon", type=float, default=None, help="seconds (default 4)")
    parser.add_argument("--seed", type=int, default=None, help="rollout seed base (default 200000)")
    parser.add_argument(
        "--env",
        default=None,
        help="highway | merge | roundabout | replay (converted real scenes, see --replay-data)",
    )
    parser.add_argument(
        "--replay-data",
        action="append",
        default=None,
        help="--env replay: converted datasets whose scenes the rollouts and the round "
        "evaluations replay (repeatable; default: the --data dirs)",
    )
    parser.add_argument(
        "--others", choices=("log", "idm"), default=None, help="--env replay: the other agents"
    )
    parser.add_argument(
        "--rollout-workers",
        type=int,
        default=None,
        help="rollout worker processes (default 1: in this process); the output is the same",
    )
    add_backend_args(parser, default=None)
    parser.add_argument(
        "--envs-per-worker",
        type=int,
        default=None,
        help="episodes stepped in lockstep, their learner replans batched into one model call "
        "(rollouts and round evaluations; the same results; default 1)",
    )
    parser.add_argument(
        "--suite",
        default=None,
        help="drive in a condition suite (built-in name, e.g. default, or a .toml file; "
        "motionlm.sim.conditions): episode i of a round drives condition i mod n, and each "
        "round evaluation runs eval_episodes episodes in every condition; replaces --env and "
        "env_overrides / mix",
    )
    parser.add_argument(
        "--conditions",
        default=None,
        help="--suite: only these of its conditions, comma-separated (e.g. train,merge)",
    )
    parser.add_argument("--config", default=None, help="JSON file of DaggerConfig fields")
    parser.add_argument("overrides", nargs="*", help="key=value DaggerConfig overrides")


def config_from_args(args: argparse.Namespace) -> DaggerConfig:
    flags = {
        "rounds": args.rounds,
        "episodes": args.episodes,
        "beta": args.beta,
        "beta0": args.beta0,
        "label_horizon_s": args.label_horizon,
        "seed": args.seed,
        "rollout_workers": args.rollout_workers,
        "backend": args.backend,
        "address": args.address,
        "envs_per_worker": args.envs_per_worker,
    }
    ov = [f"{k}={json.dumps(v)}" for k, v in flags.items() if v is not None]
    if args.env is not None:
        ov.append(f"env={json.dumps(args.env)}")
    if args.env is not None and args.env.strip().lower() == "replay":
        replay: dict[str, object] = {"data": list(args.replay_data or args.data)}
        if args.others is not None:
            replay["others"] = args.others
        ov.append(f"env_overrides={json.dumps(replay)}")
    elif args.replay_data or args.others:
        raise DaggerError("--replay-data / --others need --env replay")
    if args.suite is not None:
        ov.append(f"suite={json.dumps(_suite(args.suite, args.conditions))}")
    elif args.conditions is not None:
        raise DaggerError("--conditions selects conditions of a --suite: give --suite too")
    if args.gate is not None:
        ov.append(f"gate.kinds={json.dumps(list(parse_gate_kinds(args.gate)))}")
    return load_config(
        DaggerConfig, args.config, ov + [o.removeprefix("--") for o in args.overrides]
    )


def _suite(name: str, conditions: str | None) -> dict[str, object]:
    """--suite / --conditions -> DaggerConfig.suite (the selected conditions' content)."""
    from motionlm.sim.conditions import SuiteError, load_suite

    names = [n.strip() for n in (conditions or "").split(",") if n.strip()]
    try:
        return load_suite(name).select(names or None).to_dict()
    except SuiteError as e:
        raise DaggerError(f"--suite {name}: {e}") from e


def run_cli(args: argparse.Namespace) -> int:
    from motionlm.checkpoint import load_pretrained
    from motionlm.dataset import Dataset
    from motionlm.eval.closed_loop import evaluate
    from motionlm.train.dagger import closed_loop_evaluation, default_hooks, run_dagger

    cfg = config_from_args(args)
    data = [Path(d) for d in args.data]
    for d in data:
        if not (d / "meta" / "info.json").exists():
            raise DaggerError(f"--data {d} is not a dataset (no meta/info.json)")
    for d in data:
        # Every byte now: the data is first read by round 0's fine-tuning, after the
        # evaluation and rollouts, and a bad shard should not cost those.
        Dataset(d).check_files(sha256=True)
    load_pretrained(args.init)  # a bad checkpoint file is named before any episode runs
    # Each round's checkpoint is evaluated in closed loop on the held-out seeds.
    hooks = default_hooks(data[0] if len(data) == 1 else data, closed_loop_evaluation(evaluate))
    rows = run_dagger(cfg, args.init, args.out, hooks)
    print(Path(args.out, "rounds.md").read_text())
    return 0 if rows else 1
