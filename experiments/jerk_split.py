"""Where a plan follower's jerk comes from: frames at a replan boundary vs frames within a plan.

    python -m experiments.jerk_split OUT.json /work/runs/ft --episodes 10 --seed 600000 \\
        --duration 20 [--kwargs '{"max_jerk": 2.0}']

Drives `--episodes` highway-v0 episodes (seeds SEED..) with the policy spec (a checkpoint,
`expert`, `expert-plan`, ...) in 2 processes and writes per-episode rows and a summary: the
usual metrics, the mean |jerk| over boundary frames (the first control of a new plan) and
over the other frames, and the count of hard-braking frames (acceleration < -4 m/s^2).
`expert-plan` follows the expert's own continuation through the same replan + tracking path,
so its jerk is what the tracker adds to a plan that has no sampling noise.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

HARD_ACC = -4.0  # m/s^2, as eval.metrics' hard brake


def _episode(args: tuple[str, int, float, dict[str, Any]]) -> dict[str, Any]:
    spec, seed, duration, kw = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from motionlm.agent.policy import load_policy
    from motionlm.eval.closed_loop import run_episode
    from motionlm.eval.metrics import ego_acceleration, ego_jerk

    pol = load_policy(spec, **kw)
    row, log = run_episode(pol, "highway-v0", seed=seed, env_overrides={"duration": duration})
    jerk, ok = ego_jerk(log)  # jerk[j] = (acc[j+1] - acc[j]) / dt
    acc, aok = ego_acceleration(log)
    every = int(getattr(pol, "replan_steps", 1))
    j = np.arange(len(jerk))
    boundary = (j + 1) % every == 0 if every > 1 else np.ones(len(jerk), bool)
    out = {k: v for k, v in row.items() if isinstance(v, (int, float, str, bool))}
    out.update(
        jerk_sum=float(np.abs(jerk[ok]).sum()),
        jerk_n=int(ok.sum()),
        jerk_boundary_sum=float(np.abs(jerk[ok & boundary]).sum()),
        n_boundary=int((ok & boundary).sum()),
        jerk_within_sum=float(np.abs(jerk[ok & ~boundary]).sum()),
        n_within=int((ok & ~boundary).sum()),
        n_hard=int((aok & (acc < HARD_ACC)).sum()),
    )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out", help="output JSON file")
    p.add_argument("spec", help="policy spec (checkpoint dir, expert, expert-plan, ...)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=600000)
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--kwargs", default="{}", help="JSON policy kwargs (load_policy)")
    a = p.parse_args(argv)
    kw = json.loads(a.kwargs)
    t0 = time.time()
    items = [(a.spec, a.seed + i, a.duration, kw) for i in range(a.episodes)]
    with get_context("spawn").Pool(2) as pool:
        rows = pool.map(_episode, items, chunksize=1)

    def total(k: str) -> float:
        return float(sum(r[k] for r in rows))

    summary = {
        "spec": a.spec,
        "kwargs": kw,
        "episodes": a.episodes,
        "seed": a.seed,
        "duration": a.duration,
        "collision": float(np.mean([r["collision"] > 0 for r in rows])),
        "offroad": float(np.mean([r["offroad"] > 0 for r in rows])),
        "hard_brake": float(np.mean([r["hard_brake"] > 0 for r in rows])),
        "mean_abs_jerk": float(np.mean([r["mean_abs_jerk"] for r in rows])),
        "progress_m": float(np.mean([r["progress_m"] for r in rows])),
        "mean_speed": float(np.mean([r["mean_speed"] for r in rows])),
        "jerk_boundary": total("jerk_boundary_sum") / max(total("n_boundary"), 1.0),
        "jerk_within": total("jerk_within_sum") / max(total("n_within"), 1.0),
        "hard_frames": int(total("n_hard")),
        "wall_s": time.time() - t0,
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"summary": summary, "rows": rows}, indent=1, default=float))
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
