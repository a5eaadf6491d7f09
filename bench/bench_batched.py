"""Lockstep closed-loop episodes: episodes/s with E = 8 environments per process vs E = 1.

    python -m bench.bench_batched            # full sizes
    python -m bench.bench_batched --quick    # shorter episodes (< 2 min)

The default-size model (random weights, float32, `ModelConfig.for_features(FeatureConfig(),
vocab)` as bench_eval builds it; timing does not depend on the weights), 16 rollouts per
replan, highway-v0 with its default traffic, one torch thread. E = 1 runs the episodes one
after the other (`run_episode`); E = 8 steps 8 of them in lockstep in one process
(`run_episodes_lockstep`): at each replan the 8 windows are sampled in one model call. The
same seeds on both sides (the episodes are identical; checked here too). Reported: the
speed-up in episodes/s, and the policy share at E = 8 = seconds inside the batched model calls
/ wall time of the lockstep run (goal < 0.15).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import torch

from bench.bench_eval import _random_checkpoint
from motionlm.agent.batching import PlanBatcher, replicas
from motionlm.agent.policy import load_policy
from motionlm.eval import closed_loop as cl

WALL = ("wall_s", "policy_s", "policy_ms_per_replan")


def run(quick: bool = False) -> list[dict]:
    E = 8
    duration = 3 if quick else 15
    over = {"duration": duration}
    seeds = [100000 + i for i in range(E)]
    with tempfile.TemporaryDirectory() as tmp:
        path = os.environ.get("MOTIONLM_BENCH_MODEL") or str(_random_checkpoint(Path(tmp)))
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            make = lambda: load_policy(path, num_rollouts=16)  # noqa: E731
            pols = replicas(make, E)
            envs = [cl.make_eval_env("highway-v0", over, cl.DEFAULT_MIX) for _ in range(E)]
            cl.run_episode(pols[0], "highway-v0", 99, over, env=envs[0], max_steps=6)  # warm
            t0 = time.perf_counter()
            seq = [cl.run_episode(pols[0], "highway-v0", s, over, env=envs[0])[0] for s in seeds]
            t_seq = time.perf_counter() - t0
            batcher = PlanBatcher(E)
            t0 = time.perf_counter()
            lock = cl.run_episodes_lockstep(
                pols, "highway-v0", seeds, over, envs=envs, batcher=batcher
            )
            t_lock = time.perf_counter() - t0
        finally:
            torch.set_num_threads(threads)
    strip = lambda r: {k: v for k, v in r.items() if k not in WALL}  # noqa: E731
    same = [strip(a) for a in seq] == [strip(r) for r, _ in lock]
    steps = sum(r["steps"] for r in seq)
    eps_seq, eps_lock = E / t_seq, E / t_lock
    share_seq = sum(r["policy_s"] for r in seq) / t_seq
    share = batcher.stats.seconds / t_lock
    st = batcher.stats
    config = {
        "model": os.environ.get("MOTIONLM_BENCH_MODEL") or "random default-size model",
        "envs_per_worker": E,
        "episodes": E,
        "steps": steps,
        "duration_s": duration,
        "rollouts": 16,
        "env": "highway-v0",
        "dtype": "float32",
        "torch_threads": 1,
        "identical_episodes": same,
        "batched_calls": st.calls,
        "windows_per_call": st.windows / max(1, st.calls),
        "wall_s": {"E=1": t_seq, "E=8": t_lock},
        "policy_share_E1": share_seq,
        "load_1min": os.getloadavg()[0],
    }
    return [
        {
            "name": "episodes_per_s_8_envs_per_worker",
            "value": eps_lock,
            "unit": "episodes/s",
            "goal": "> E = 1 (identical episodes)",
            "met": eps_lock > eps_seq and same,
            "baseline": eps_seq,
            "ratio": eps_lock / eps_seq,
            "config": config,
        },
        {
            "name": "policy_time_share_8_envs_per_worker",
            "value": share,
            "unit": "fraction of wall time in batched model calls",
            "goal": "< 0.15",
            "met": share < 0.15,
            "baseline": share_seq,
            "ratio": share / share_seq if share_seq else None,
            "config": config,
        },
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    res = run(args.quick)
    text = json.dumps(res, indent=2, default=str)
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
