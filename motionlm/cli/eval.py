"""`motionlm eval`: closed-loop evaluation in highway-env, open-loop metrics, scenario replay.

    motionlm eval --model expert --episodes 4 --seed 100000 --out /tmp/e
    motionlm eval --model runs/ft --episodes 20 --out runs/eval --workers 2 \\
        --baselines expert,constant-velocity --rrd runs/eval/episode.rrd
    motionlm eval --model runs/ft --env merge --env-config duration=20 vehicles_count=15 --out /tmp/m
    motionlm eval --model runs/ft --episodes 200 --workers 32 --backend ray --address auto \\
        --out runs/eval                      # episodes on the Ray cluster (motionlm[ray])
    motionlm eval --model runs/export --episodes 10 --out runs/eval-onnx      # exported model
    motionlm eval --model runs/ft --open-loop --data data/highway --max-windows 500 --out /tmp/ol
    motionlm eval --model runs/ft --open-loop --data data/womd-val --out /tmp/womd  # real logs
    motionlm eval --model runs/ft --scenarios runs/dagger/scenarios --out /tmp/s
    motionlm eval --env replay --data data/womd-val data/av2-val --model runs/ft \
        --episodes 20 --baselines logged,constant-velocity,idm --out /tmp/r   # log replay
    motionlm eval --suite default --model runs/ft --baselines constant-velocity \
        --out runs/suite --workers 2                # every condition of a suite: one table
    motionlm eval --suite my_suite.toml --model runs/ft --conditions merge,roundabout \
        --episodes 20 --out runs/suite-road

--suite NAME|FILE runs the model, the baselines and the expert (always: progress is reported as
a percentage of the expert's) on every condition of a condition suite (a built-in name or a
.toml file, `motionlm.sim.conditions`); --conditions picks a subset; seeds and episodes are the
suite's unless --seed / --episodes say otherwise. Output: OUT/<condition>/<policy>/ per cell,
OUT/suite.json, suite.md (the table printed) and suite.png (`motionlm.eval.suite`). A rerun
reuses the cells already evaluated with the same config; --overwrite re-runs cells that differ.

--env replay drives the ego of converted real scenes (`motionlm.sim.replay`): the scenes of
all --data dirs in order (dirs as given, each dataset in its index order); episode i replays
scene i mod n from its current step, the policy sampling with seed --seed + i. --ego picks
the driven agent (sdc, an agent index or track:<id>), --others log | idm the other agents.

--model: "expert", "constant-velocity", a run / checkpoint dir, or an export dir; the
diagnostics "expert-plan" / "expert-tokens" follow the expert's own continuation through the
plan interface (raw / through the tokenizer): the ceiling of replanning + tracking.
Evaluation seeds default to 100000.. (held out: collection uses 0..). The evaluations are
`motionlm.eval.closed_loop`, `motionlm.eval.open_loop` and `motionlm.eval.scenarios`.
"""

from __future__ import annotations

import argparse
import json

from motionlm.agent.policy import CLOSED_LOOP_TOP_P, OPEN_LOOP_TOP_P, PLAN_CHOICES, PLAN_STARTS
from motionlm.cli import add_backend_args, add_env_config_arg, parse_env_config
from motionlm.eval.closed_loop import DEFAULT_MIX, EVAL_SEED


def add_cli(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model",
        required=True,
        help="expert | constant-velocity | perturbed-expert | drifting-expert | stopping-expert | "
        "expert-plan | expert-tokens | "
        "run/checkpoint dir | export dir",
    )
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="closed-loop episodes (default 10; with --suite: the suite's episodes)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=None,
        help=f"episode i uses seed SEED+i (default {EVAL_SEED}; with --suite: the suite's seed)",
    )
    parser.add_argument(
        "--env",
        default=None,
        help="highway (default) | merge | roundabout | replay (real logs)",
    )
    add_env_config_arg(parser)
    parser.add_argument(
        "--mix",
        default=None,
        help="NPC drivers: none (highway-env's stock IDM, default) | default (the collection "
        "mix, with reckless and noisy drivers) | label=p,...",
    )
    parser.add_argument("--workers", type=int, default=1, help="episode processes")
    add_backend_args(parser)
    parser.add_argument(
        "--envs-per-worker",
        type=int,
        default=1,
        help="episodes each process steps in lockstep, their replans batched into one model "
        "call (the same episodes; default 1)",
    )
    parser.add_argument("--rrd", default=None, help="write the first episode to this .rrd file")
    parser.add_argument(
        "--baselines",
        default="",
        help="comma list of policies to compare, e.g. expert,constant-velocity",
    )
    parser.add_argument(
        "--rollouts",
        type=int,
        default=None,
        help="rollouts per replan (default 16); with --agents model: rollouts per scene "
        "(default 32, as WOSAC)",
    )
    parser.add_argument(
        "--agents",
        default="log",
        choices=("log", "model"),
        help="--env replay: log = the ego is driven, the others as --others says; model = sim "
        "agents: --model drives every agent valid at the current step (logged | "
        "constant-velocity | a checkpoint), --rollouts joint rollouts per scene of the first "
        "--episodes scenes, saved in OUT/rollouts/ (a WOSAC submission's content) and scored "
        "for realism (OUT/realism.json, realism.md)",
    )
    parser.add_argument(
        "--plan-choice",
        default="mode",
        choices=PLAN_CHOICES,
        help="ego plan: most likely mode of the ego's futures, greedy tokens, one sample, or "
        "checked (the most likely mode of the futures that do not run into another car "
        "within 3 s: a planner on the model's proposals, see motionlm.agent.plan_check)",
    )
    parser.add_argument(
        "--plan-tokens", type=int, default=None, help="tokens sampled per replan (default: all)"
    )
    parser.add_argument(
        "--plan-start",
        default="trained",
        choices=PLAN_STARTS,
        help="where a plan's tokens start: trained (as the checkpoint was trained, "
        "features.start_delta: the ego's position 0.5 s ago, or its current velocity, the "
        "pre-training default) or velocity (its current velocity: a zero-change token keeps "
        "the current speed)",
    )
    parser.add_argument(
        "--replan-every",
        type=float,
        default=0.5,
        metavar="S",
        help="seconds between replans (a multiple of the 0.1 s simulation step; default: the "
        "0.5 s token rate)",
    )
    parser.add_argument(
        "--max-jerk",
        type=float,
        default=None,
        metavar="J",
        help="plan followers: rate-limit the tracker's acceleration command to J m/s^3 "
        "(default: off, the deadbeat tracker); braking at or below --jerk-bypass-acc passes "
        "at once",
    )
    parser.add_argument(
        "--jerk-bypass-acc",
        type=float,
        default=None,
        metavar="A",
        help="with --max-jerk: a command at or below A m/s^2 is never rate limited (default "
        "-3.0; 0 lets any increase of braking through)",
    )
    parser.add_argument(
        "--interpolation",
        default=None,
        choices=("hermite", "c2"),
        help="plan followers: how plans are resampled to 10 Hz: hermite (Catmull-Rom, the "
        "default) or c2 (the cubic spline with continuous acceleration)",
    )
    parser.add_argument(
        "--start-velocity",
        default=None,
        choices=("speed", "discrete"),
        help="plan followers: a replan's spline starts at the speed (default) or at the "
        "discrete bicycle's midpoint speed, speed - last acceleration * dt / 2 (with --interpolation "
        "c2 a smooth plan is then tracked at its own jerk)",
    )
    parser.add_argument(
        "--longitudinal",
        default=None,
        choices=("track", "profile"),
        help="plan followers' speed control: track (the deadbeat position tracker, the default) "
        "or profile (at each replan fit the plan's acceleration over its first "
        "--profile-horizon seconds and approach it from the current one, open loop; a plan "
        "that brakes hard within its first second is followed at once)",
    )
    parser.add_argument(
        "--profile-horizon",
        type=float,
        default=None,
        metavar="S",
        help="--longitudinal profile: seconds of the plan the acceleration profile fits "
        "(default 2.0)",
    )
    parser.add_argument(
        "--mode-hysteresis",
        type=float,
        default=1.0,
        metavar="R",
        help="--plan-choice mode/checked: keep the mode closest to the previous plan unless the "
        "most likely one is more than R times as likely (default 1.0: off)",
    )
    parser.add_argument(
        "--check-brake",
        type=float,
        default=None,
        metavar="A",
        help="--plan-choice checked: where every proposal runs into another car within 3 s, "
        "brake at A m/s^2 (0 < A <= 6) along the lane into its centre or a neighbour's if "
        "that runs into it later; where every free proposal leaves the road, keep the lane at "
        "their pace (on a road with a route, the roundabout's: the route) (default: off)",
    )
    parser.add_argument(
        "--check-braking-others",
        action="store_true",
        help="--plan-choice checked: also check each plan against every other car braking on "
        "at the deceleration its last 0.2 s show",
    )
    parser.add_argument(
        "--plan-blend-steps",
        type=int,
        default=0,
        metavar="N",
        help="plan followers: blend a new plan's path from the previous plan's over its first "
        "N frames (default 0: off)",
    )
    parser.add_argument("--temperature", type=float, default=1.0, help="sampling temperature")
    parser.add_argument(
        "--top-p",
        type=float,
        default=None,
        help=f"nucleus sampling mass (default: {CLOSED_LOOP_TOP_P} in closed loop, where the token "
        f"distribution's tail drives cars off the road; {OPEN_LOOP_TOP_P} open loop, where "
        "minADE over 6 modes wants diverse rollouts)",
    )
    parser.add_argument("--open-loop", action="store_true", help="open-loop metrics on --data")
    parser.add_argument(
        "--data",
        default=None,
        nargs="+",
        help="dataset dir for --open-loop: simulated scenes, or logged scenarios (WOMD / AV2, "
        "one window at each scene's current step; WOMD-style metrics in motion_metrics.md); "
        "with --env replay: one or more converted datasets whose scenes are replayed",
    )
    parser.add_argument(
        "--ego",
        default="sdc",
        help="--env replay: the driven agent: sdc (the logging vehicle), an agent index, or "
        "track:<id>",
    )
    parser.add_argument(
        "--others",
        default="log",
        choices=("log", "idm"),
        help="--env replay: the other agents replay the log, or (idm) vehicles the ego blocks "
        "follow their logged path at IDM speed",
    )
    parser.add_argument("--max-windows", type=int, default=500, help="open-loop windows")
    parser.add_argument("--scenarios", default=None, help="replay a scenario directory")
    parser.add_argument(
        "--suite",
        default=None,
        metavar="NAME|FILE",
        help="a condition suite (built-in name, e.g. default, or a .toml file): the model, "
        "--baselines and the expert on each condition; OUT/suite.json, suite.md, suite.png",
    )
    parser.add_argument(
        "--conditions",
        default=None,
        help="--suite: comma list of the conditions to run (default: all)",
    )
    parser.add_argument(
        "--compare",
        default=None,
        metavar="POLICY",
        help="--suite: pair every other policy with this one (a --model / --baselines spec "
        "or its dir name) seed by seed: mean differences ± SE and a 2-SE verdict in suite.md",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="--suite: re-run cells whose OUT/<condition>/<policy>/metrics.json holds another "
        "config (default: an error; cells with the same config are reused)",
    )


# Options that --suite sets per condition, or that are other evaluation modes.
_SUITE_CONFLICTS = (
    ("env", "--env"),
    ("env_config", "--env-config"),
    ("mix", "--mix"),
    ("data", "--data"),
    ("open_loop", "--open-loop"),
    ("scenarios", "--scenarios"),
    ("rrd", "--rrd"),
)


def run_cli(args: argparse.Namespace) -> int:
    out = args.out
    if args.suite is not None:
        return _suite(args)
    for flag, value in (
        ("--conditions", args.conditions),
        ("--overwrite", args.overwrite),
        ("--compare", args.compare),
    ):
        if value:
            raise ValueError(f"{flag} is for --suite")
    args.episodes = 10 if args.episodes is None else args.episodes
    args.seed = EVAL_SEED if args.seed is None else args.seed
    args.env = "highway-v0" if args.env is None else args.env
    args.mix = DEFAULT_MIX if args.mix is None else args.mix
    replay = str(args.env).strip().lower() == "replay"
    if args.agents == "model":
        if not replay:
            raise ValueError("--agents model (sim agents) needs --env replay and --data")
        return _sim_agents(args)
    if args.rollouts is None:
        args.rollouts = 16
    if args.open_loop:
        if not args.data:
            raise ValueError("--open-loop needs --data DIR (a dataset from motionlm collect)")
        if len(args.data) != 1:
            raise ValueError(f"--open-loop takes one --data dir, got {len(args.data)}")
        args.data = args.data[0]
        from motionlm.eval.open_loop import evaluate_open_loop

        res = evaluate_open_loop(
            args.model,
            args.data,
            out,
            max_windows=args.max_windows,
            num_rollouts=max(args.rollouts, 6),
            seed=args.seed,
            top_p=OPEN_LOOP_TOP_P if args.top_p is None else args.top_p,
            temperature=args.temperature,
        )
        from motionlm.eval.motion_metrics import metrics_markdown

        skip = ("config", "motion_metrics")
        print(json.dumps({k: v for k, v in res.items() if k not in skip}, indent=2))
        for name, m in res["motion_metrics"].items():
            print("\n" + metrics_markdown(m, title=f"{name} decoding"))
        print(f"\nwrote {out}/open_loop.json, motion_metrics.json, motion_metrics.md")
        return 0
    follow_kw = _follow_kwargs(args)
    model_kw = {**_model_kwargs(args), **follow_kw}
    from motionlm.agent.policy import BUILTIN_POLICIES

    builtin = BUILTIN_POLICIES.get(args.model.strip().lower())
    if builtin in ("expert-plan", "expert-tokens"):
        policy_kwargs: dict = {"replan_every_s": args.replan_every, **follow_kw}
    else:
        policy_kwargs = {} if builtin else model_kw
    if args.scenarios:
        from motionlm.eval.scenarios import evaluate_scenarios

        s = evaluate_scenarios(args.model, args.scenarios, out, policy_kwargs=policy_kwargs)
        print(f"scenarios: {s['passed']}/{s['num_scenarios']} passed -> {out}/scenarios.md")
        return 0 if s["failed"] == 0 else 1
    from motionlm.eval.closed_loop import evaluate, evaluate_with_baselines

    env_overrides = parse_env_config(args.env_config)
    if replay:
        if not args.data:
            raise ValueError("--env replay needs --data DIR [DIR ...] (converted datasets)")
        env_overrides = {
            **(env_overrides or {}),
            "data": [str(d) for d in args.data],
            "ego": args.ego,
            "others": args.others,
        }
    elif args.data:
        raise ValueError("--data is for --open-loop or --env replay")
    kw = dict(
        episodes=args.episodes,
        seed=args.seed,
        env=args.env,
        env_overrides=env_overrides,
        workers=args.workers,
        rrd=args.rrd,
        policy_kwargs=policy_kwargs,
        progress=True,
        mix=args.mix,
        backend=args.backend,
        address=args.address,
        envs_per_worker=args.envs_per_worker,
    )
    baselines = [b.strip() for b in args.baselines.split(",") if b.strip()]
    if baselines:
        results = evaluate_with_baselines(args.model, baselines, out, **kw)
    else:
        r = evaluate(args.model, out_dir=out, **kw)
        results = {r["policy"]: r}
    from motionlm.eval.report import metrics_table

    print(metrics_table({n: r for n, r in results.items()}))
    print(
        f"\nwrote {out}/metrics.json, episodes.jsonl, report.md"
        + (f", {args.rrd}" if args.rrd else "")
    )
    return 0


def _model_kwargs(args: argparse.Namespace) -> dict:
    """The closed-loop policy kwargs of a checkpoint / export --model."""
    kw = {
        "num_rollouts": args.rollouts,
        "plan_choice": args.plan_choice,
        "temperature": args.temperature,
        "top_p": CLOSED_LOOP_TOP_P if args.top_p is None else args.top_p,
        "replan_every_s": args.replan_every,
        "plan_start": args.plan_start,
    }
    if args.plan_tokens is not None:
        kw["plan_tokens"] = args.plan_tokens
    if args.mode_hysteresis != 1.0:
        kw["mode_hysteresis"] = args.mode_hysteresis
    if args.check_brake is not None:
        kw["check_brake"] = args.check_brake
    if args.check_braking_others:
        kw["check_braking_others"] = True
    return kw


def _follow_kwargs(args: argparse.Namespace) -> dict:
    """Plan followers' smoothing options (models and expert-plan), only those given."""
    kw: dict = {}
    if args.max_jerk is not None:
        kw["max_jerk"] = args.max_jerk
    if args.jerk_bypass_acc is not None:
        if args.max_jerk is None:
            raise ValueError("--jerk-bypass-acc needs --max-jerk")
        kw["jerk_bypass_acc"] = args.jerk_bypass_acc
    if args.interpolation is not None:
        kw["interpolation"] = args.interpolation
    if args.start_velocity is not None:
        kw["start_velocity"] = args.start_velocity
    if args.longitudinal is not None:
        kw["longitudinal"] = args.longitudinal
    if args.profile_horizon is not None:
        if args.longitudinal != "profile":
            raise ValueError("--profile-horizon needs --longitudinal profile")
        kw["profile_horizon_s"] = args.profile_horizon
    if args.plan_blend_steps:
        kw["plan_blend_steps"] = args.plan_blend_steps
    return kw


def _suite(args: argparse.Namespace) -> int:
    """`--suite`: the model, the baselines and the expert on each condition (motionlm.eval.suite)."""
    given = [flag for attr, flag in _SUITE_CONFLICTS if getattr(args, attr)]
    if args.agents != "log":
        given.append("--agents")
    if given:
        raise ValueError(
            f"--suite sets the env, its config and the driver mix per condition: drop "
            f"{' / '.join(given)} (edit the suite's conditions, or pick some with --conditions)"
        )
    from motionlm.eval.suite import evaluate_suite, paired_table, suite_table
    from motionlm.sim.conditions import load_suite

    suite = load_suite(args.suite)
    names = [c.strip() for c in (args.conditions or "").split(",") if c.strip()]
    suite = suite.select(names or None)
    if args.rollouts is None:
        args.rollouts = 16
    baselines = [b.strip() for b in args.baselines.split(",") if b.strip()]
    res = evaluate_suite(
        [args.model, *baselines],
        suite,
        args.out,
        episodes=args.episodes,
        seed=args.seed,
        workers=args.workers,
        envs_per_worker=args.envs_per_worker,
        policy_kwargs={**_model_kwargs(args), **_follow_kwargs(args)},
        progress=True,
        backend=args.backend,
        address=args.address,
        overwrite=args.overwrite,
        compare=args.compare,
    )
    print(suite_table(res))
    if res.get("paired"):
        print("\n" + paired_table(res))
    reused = sum(c["reused"] for row in res["cells"].values() for c in row.values())
    print(
        f"\nwrote {args.out}/suite.json, suite.md, suite.png"
        + (f" ({reused} cells reused from an earlier run)" if reused else "")
    )
    return 0


def _sim_agents(args: argparse.Namespace) -> int:
    """`--env replay --agents model`: sim-agent rollouts and realism (motionlm.eval.sim_agents)."""
    from pathlib import Path

    from motionlm.agent.sim_agents import SIM_AGENTS_TOP_P, WOSAC_ROLLOUTS
    from motionlm.eval.sim_agents import evaluate_sim_agents

    if not args.data:
        raise ValueError("--env replay --agents model needs --data DIR [DIR ...]")
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    kw = dict(
        num_rollouts=WOSAC_ROLLOUTS if args.rollouts is None else args.rollouts,
        seed=args.seed,
        temperature=args.temperature,
        top_p=SIM_AGENTS_TOP_P if args.top_p is None else args.top_p,
        max_scenes=args.episodes,
    )
    out = Path(args.out)
    results = {str(args.model): evaluate_sim_agents(args.model, args.data, out, **kw)}
    for b in (b.strip() for b in args.baselines.split(",") if b.strip()):
        results[b] = evaluate_sim_agents(b, args.data, out / b, **kw)
    lines = ["| policy | scenes | realism meta-metric | minADE (m) |", "|---|---|---|---|"]
    for name, r in results.items():
        m = r["mean"]
        lines.append(f"| {name} | {m['num_scenes']} | {m['metametric']:.4f} | {m['min_ade']:.2f} |")
    print("\n".join(lines))
    print(f"\nwrote {out}/realism.json, realism.md, rollouts/")
    return 0
