"""Does a model steer back to its lane centre when it is off it or drifting?

    python scripts/lane_probe.py CKPT [CKPT ...] [--data data/highway500] [--rollouts 16]

The open-road ego windows of scripts/gap_probe.py (the expert near its lane centre). The ego
is moved sideways by d metres relative to everything else (the map and the other agents are
shifted by -d in the ego frame) and given a lateral drift of u m/s over its history (heading
and velocity rotated to match). Printed: the lateral offset of the ego's median rollout from
its lane centre (mean over windows) after 2 / 4 / 8 s for each (d, u). A lane-keeping driver returns to 0; a model
that holds a small heading error drifts by u * t (session 10: runs/ft_v13 left the road on one
of 100 seeds by a 0.009 rad heading held for 28 s).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch
from gap_probe import open_road_windows

from motionlm.checkpoint import load_pretrained
from motionlm.features import stack_windows
from motionlm.rollout import predict

OFFSETS = (-1.0, -0.5, 0.0, 0.5, 1.0)
DRIFTS = (0.0, 0.2, -0.2)


def shifted(w, d: float, u: float, dt: float):
    """Window w with the ego d m to the left (+y) of where it was and drifting u m/s."""
    af, mf = w.agent_feat.copy(), w.map_feat.copy()
    sxy, pxy = w.start_xy.copy(), w.prev_xy.copy()
    af[1:, :, 1] -= d
    sxy[1:, 1] -= d
    pxy[1:, 1] -= d
    mf[:, :, 1] -= d
    H = af.shape[1]
    v = float(np.linalg.norm(af[0, -1, 4:6]))
    h = np.arctan2(u, max(v, 1e-3))
    for k in range(H):
        tk = (H - 1 - k) * dt
        af[0, k, 0] = -v * np.cos(h) * tk
        af[0, k, 1] = -v * np.sin(h) * tk
        af[0, k, 2:6] = [np.cos(h), np.sin(h), v * np.cos(h), v * np.sin(h)]
    sh = w.start_heading.copy()
    sh[0] = h
    pxy[0] = [-v * np.cos(h) * 0.5, -v * np.sin(h) * 0.5]
    fut = w.future_xy.copy()
    fut[1:, :, 1] -= d
    return dataclasses.replace(
        w, agent_feat=af, map_feat=mf, start_xy=sxy, prev_xy=pxy, start_heading=sh, future_xy=fut
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("ckpts", nargs="+")
    ap.add_argument("--data", default="data/highway500")
    ap.add_argument("--rollouts", type=int, default=16)
    args = ap.parse_args()
    torch.set_num_threads(1)
    for ck in args.ckpts:
        pre = load_pretrained(ck)
        f = pre.features
        wins = open_road_windows(args.data, f)
        print(f"{ck}: {len(wins)} windows; lateral offset from the lane centre (m, + = left)")
        print("  start d, drift u  ->  after 2 s / 4 s / 8 s")
        for u in DRIFTS:
            for d in OFFSETS:
                res = []
                for w in wins:
                    ww = shifted(w, d, u, f.dt)
                    g = torch.Generator().manual_seed(0)
                    pred = predict(pre.model, pre.tokenizer, stack_windows([ww]), args.rollouts, g)
                    y = np.median(np.asarray(pred.xy[0][:, 0, :, 1]), axis=0)  # (T,) frame
                    res.append([y[3] + d, y[7] + d, y[15] + d])  # back to the lane-centre frame
                r = np.mean(res, axis=0)
                print(f"  d {d:+.1f} u {u:+.1f}   {r[0]:+.2f} / {r[1]:+.2f} / {r[2]:+.2f}")


if __name__ == "__main__":
    main()
