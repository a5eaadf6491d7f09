"""Ray backend benchmark: closed-loop episodes/s with 2 Ray actors vs the local pool of 2.

    python -m bench.bench_ray            # 16 expert episodes of highway-v0's default length
    python -m bench.bench_ray --quick    # 6 short episodes (< 2 min on 2 cores)

Both sides run `motionlm.eval.closed_loop._run` (the evaluator's worker path) on the same
seeds with the expert policy (so the number is the runner's overhead, not the model's), and
both include starting their 2 worker processes (a spawn pool / 2 actors, each importing
torch and highway-env and building the policy). Ray's own start-up (`ray.init` of a local
instance) is measured once before and reported as a separate entry, not in the rate.
Goal: Ray within 10 % of the local pool (ratio >= 0.9). The episodes must also be equal.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

from motionlm.agent.policy import load_policy
from motionlm.eval import closed_loop as cl
from motionlm.parallel import RunStats

WORKERS = 2


def _timed(backend: str, seeds: list[int], overrides: dict) -> tuple[float, list[dict], int]:
    stats = RunStats()
    t0 = time.perf_counter()
    rows, _ = cl._run(
        functools.partial(load_policy, "expert"),
        "highway-v0",
        seeds,
        overrides,
        WORKERS,
        set(),
        backend=backend,
        stats=stats,
    )
    return time.perf_counter() - t0, rows, stats.restarts


def _strip(rows: list[dict]) -> str:
    """The rows as episodes.jsonl writes them (NaN -> null: NaN != NaN), without timings."""
    skip = ("wall_s", "policy_s", "policy_ms_per_replan")
    return json.dumps(cl._jsonable([{k: v for k, v in r.items() if k not in skip} for r in rows]))


def run(quick: bool) -> list[dict]:
    import ray

    episodes = 6 if quick else 16
    overrides = {"duration": 6} if quick else {}
    seeds = [cl.EVAL_SEED + i for i in range(episodes)]
    t0 = time.perf_counter()
    ray.init(num_cpus=WORKERS, include_dashboard=False, log_to_driver=False)
    startup = time.perf_counter() - t0
    try:
        wall_local, rows_local, _ = _timed("local", seeds, overrides)
        wall_ray, rows_ray, restarts = _timed("ray", seeds, overrides)
    finally:
        ray.shutdown()
    local_eps, ray_eps = episodes / wall_local, episodes / wall_ray
    ratio = ray_eps / local_eps
    config = {
        "policy": "expert",
        "env": "highway-v0",
        "env_overrides": overrides,
        "episodes": episodes,
        "workers": WORKERS,
        "includes_worker_startup": True,
        "identical_episodes": _strip(rows_local) == _strip(rows_ray),
        "worker_restarts": restarts,
    }
    return [
        {
            "name": "ray_episodes_per_s",
            "value": ray_eps,
            "unit": "episodes/s",
            "goal": ">= 0.9x local pool",
            "met": ratio >= 0.9 and config["identical_episodes"],
            "baseline": local_eps,
            "ratio": ratio,
            "config": config,
        },
        {
            "name": "ray_init_s",
            "value": startup,
            "unit": "s",
            "goal": None,
            "met": None,
            "baseline": None,
            "ratio": None,
            "config": {"what": "ray.init of a local instance, num_cpus=2, no dashboard"},
        },
    ]


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")
    args = ap.parse_args()
    rows = run(args.quick)
    for row in rows:
        print(json.dumps(row))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(rows, indent=1) + "\n")
