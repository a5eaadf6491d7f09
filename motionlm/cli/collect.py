"""`motionlm collect`: simulate expert-driven highway-env scenes into a dataset.

    motionlm collect --env highway --scenes 200 --out data/highway --workers 2 --seed 0
    motionlm collect --scenes 100000 --out data/big --workers 64 --backend ray --address auto
    motionlm collect --suite cover --scenes 400 --out data/cover --workers 2   # conditions
    motionlm collect --env merge --scenes 20 --out data/merge --duration 15 \\
        --env-config vehicles_count=10 --mix expert=0.5,reckless=0.5 --shard-size 32

The simulation is `motionlm.train.collect` (`CollectConfig`, `collect`).
"""

from __future__ import annotations

import argparse

from motionlm.cli import add_backend_args, add_env_config_arg, parse_env_config


def add_cli(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", default="highway-v0", help="highway | merge | roundabout")
    parser.add_argument("--scenes", type=int, default=100, help="number of scenes")
    parser.add_argument("--out", required=True, help="dataset directory to create")
    parser.add_argument("--workers", type=int, default=1, help="simulation processes")
    add_backend_args(parser)
    parser.add_argument(
        "--envs-per-worker",
        type=int,
        default=1,
        help="scenes per worker task (the expert drives: nothing to batch; the same bytes)",
    )
    parser.add_argument("--seed", type=int, default=0, help="scene i uses reset seed SEED+i")
    parser.add_argument("--duration", type=float, default=None, help="seconds per scene")
    add_env_config_arg(parser)
    parser.add_argument(
        "--mix",
        default=None,
        help="NPC driver mix, e.g. expert=0.5,noisy=0.5 (default: the labelled collection mix); "
        "none: highway-env's stock IDM cars, the traffic `motionlm eval` drives in",
    )
    parser.add_argument(
        "--suite",
        default=None,
        help="a covering collection: a condition suite (built-in name, e.g. cover, or a .toml "
        "file; motionlm.sim.conditions); each scene draws a condition and its sampled config "
        "from its seed, recorded in info.json (scene_conditions). --env, --env-config and --mix "
        "then come from the conditions; --duration still overrides theirs",
    )
    parser.add_argument("--shard-size", type=int, default=64, help="scenes per shard")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset")


def _cli_mix(text: str | None) -> dict[str, float] | None:
    """--mix text -> CollectConfig.mix: None for "none" (stock traffic), else label -> p."""
    from motionlm.sim.drivers import parse_mix

    if text is not None and text.strip().lower() == "none":
        return None
    return parse_mix(text).to_dict()


def run_cli(args: argparse.Namespace) -> int:
    from motionlm.dataset import Dataset, summary
    from motionlm.sim.env import make_env
    from motionlm.train.collect import CollectConfig, collect

    suite = None
    if args.suite:
        from motionlm.sim.conditions import load_suite

        if args.env_config or args.mix is not None:
            raise ValueError(
                "--suite sets the env config and driver mix per scene: drop "
                "--env-config / --mix (edit the suite's conditions instead)"
            )
        suite = load_suite(args.suite).to_dict()
    cfg = CollectConfig(
        out=args.out,
        env=args.env,
        scenes=args.scenes,
        seed=args.seed,
        workers=args.workers,
        backend=args.backend,
        address=args.address,
        envs_per_worker=args.envs_per_worker,
        duration=args.duration,
        env_config=parse_env_config(args.env_config),
        mix=_cli_mix(args.mix),
        shard_size=args.shard_size,
        suite=suite,
    )
    # Validate env config keys in the parent, before spawning workers.
    if suite is None:
        make_env(cfg.env, cfg.env_overrides())
    path = collect(cfg, progress=True, overwrite=args.overwrite)
    s = summary(Dataset(path))
    print(
        f"wrote {s['scenes']} scenes ({s['agents']} agents, {s['ego_hours']:.2f} h ego driving, "
        f"{s['crashes']['agents']} crashed agents, {s['crashes']['ego']} ego crashes, "
        f"{s['size_bytes'] / 1e6:.1f} MB) to {path}"
    )
    return 0
