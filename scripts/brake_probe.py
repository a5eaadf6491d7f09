"""Closed loop: at every replan, does the model's distribution contain the expert's braking?

    python scripts/brake_probe.py MODEL SEEDS SECONDS [--plan-start velocity]
    python scripts/brake_probe.py runs/ft_v5 100002,100003,100004 12

The model drives (16 rollouts, mode of the ego's futures, as `motionlm eval`); at each replan
the expert's continuation from the same state is simulated on a copy of the env (the DAgger
label) and the 2-s speed change (speed over 1.5-2 s minus the current speed) of the expert,
the chosen plan, the mean and the minimum of the 16 rollouts are compared, on all replans and
on those where the expert slows by more than 1.5 m/s. Prints one line per braking replan.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from motionlm.eval import closed_loop as cl
from motionlm.eval.policy import PLAN_STARTS, load_policy
from motionlm.sim.env import env_action
from motionlm.sim.expert import Expert
from motionlm.sim.recorder import SceneRecorder


def dv2(path: np.ndarray, speed: float) -> float:
    """(>= 4, 2) waypoints at 0.5 s -> speed over 1.5-2 s minus `speed` (m/s)."""
    return float(np.linalg.norm(path[3] - path[2]) / 0.5 - speed)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    ap.add_argument("model")
    ap.add_argument("seeds", help="comma list of episode seeds")
    ap.add_argument("seconds", type=float, help="probe the first S seconds of each episode")
    ap.add_argument("--plan-start", default="trained", choices=PLAN_STARTS)
    args = ap.parse_args()
    torch.set_num_threads(1)
    pol = load_policy(args.model, num_rollouts=16, plan_start=args.plan_start)
    env = cl.make_eval_env("highway-v0", {}, cl.DEFAULT_MIX)
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        env.reset(seed=seed)
        rec = SceneRecorder(env, ego_label="learner")
        pol.reset(env, seed, recorder=rec)
        expert = Expert(env)
        step = 0
        while step < args.seconds * 10:
            v = env.unwrapped.vehicle
            action = pol.act(env)
            if pol.replanned:
                p = pol.last_plan
                xy, _, _ = expert.continuation(env, 20)
                e = dv2(xy[4::5], v.speed)
                r = np.array([dv2(f, v.speed) for f in p["futures"]])
                ch = dv2(p["chosen"], v.speed)
                rows.append((e, ch, r.mean(), r.min()))
                if e < -1.5:
                    print(
                        f"seed {seed} t {step / 10:4.1f} s speed {v.speed:5.1f} | 2-s speed change:"
                        f" expert {e:+5.1f} chosen {ch:+5.1f} rollouts mean {r.mean():+5.1f}"
                        f" min {r.min():+5.1f}"
                    )
            _, _, term, trunc, _ = env.step(env_action(env, action))
            rec.record()
            step += 1
            if term or trunc:
                print(f"seed {seed}: ended at {step / 10:.1f} s, crashed={bool(v.crashed)}")
                break
    a = np.array(rows)
    br = a[:, 0] < -1.5
    for name, sel in (("all", np.ones(len(a), bool)), ("expert brakes", br)):
        if sel.any():
            x = a[sel]
            print(
                f"{name}: {int(sel.sum())} replans; 2-s speed change expert {x[:, 0].mean():+.2f},"
                f" chosen {x[:, 1].mean():+.2f}, rollout mean {x[:, 2].mean():+.2f},"
                f" rollout min {x[:, 3].mean():+.2f} m/s"
            )


if __name__ == "__main__":
    main()
