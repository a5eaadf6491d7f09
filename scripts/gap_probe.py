"""Does a model brake for a slower car ahead, and more so the closer it is?

    python scripts/gap_probe.py CKPT [CKPT ...] [--data data/highway500] [--rollouts 32]

Open-road ego windows of scenes 440-499 (no car within 60 m ahead in the ego's lane, as
scripts/open_road_brake.py). Into each, a synthetic lead is placed in the ego's lane at gap g
(bumper to bumper) ahead, driving straight at the ego's speed minus the closing speed c for
the whole history; it replaces modeled slot 1 (the nearest other agent). Printed: the mean
2-s speed change of the ego's rollouts (speed over 1.5-2 s minus the current speed) for each
(g, c), the same without the lead, and what IDM (highway-env's parameters) would do over the
same 2 s. A model that reads the gap brakes harder as g falls at c > 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import torch

from motionlm.checkpoint import load_pretrained
from motionlm.dataset import Dataset
from motionlm.features import make_window, stack_windows
from motionlm.rollout import predict

GAPS = (5.0, 10.0, 15.0, 25.0, 40.0)
CLOSING = (0.0, 4.0, 8.0)


def open_road_windows(data: str, features) -> list:
    ds = Dataset(data)
    wins = []
    for si in range(440, min(500, len(ds)), 3):
        sc = ds[si]
        for t0 in (60, 120, 180):
            if t0 + 40 >= sc.tracks.num_steps:
                continue
            w = make_window(sc, t0, sc.ego, features)
            cur, ok = w.agent_feat[:, -1], w.agent_valid[:, -1]
            if any(ok[i] and 0 < cur[i, 0] < 60 and abs(cur[i, 1]) < 2 for i in range(1, len(cur))):
                continue
            wins.append(w)
    return wins


def with_lead(w, gap: float, closing: float, dt: float, slot: int = 1):
    """Window w with slot `slot` replaced by a lead at bumper gap `gap`, speed v_ego - closing."""
    af, av = w.agent_feat.copy(), w.agent_valid.copy()
    H = af.shape[1]
    v_ego = float(np.linalg.norm(af[0, -1, 4:6]))
    v = max(0.0, v_ego - closing)
    length = 5.0
    x0 = gap + 0.5 * (af[0, -1, 6] + length)  # centre-to-centre
    for k in range(H):
        tk = (H - 1 - k) * dt
        af[slot, k] = [x0 - v * tk, 0.0, 1.0, 0.0, v, 0.0, length, 2.0]
    av[slot] = True
    sxy, sh, pxy, sv = (
        w.start_xy.copy(),
        w.start_heading.copy(),
        w.prev_xy.copy(),
        w.start_valid.copy(),
    )
    sxy[slot] = [x0, 0.0]
    sh[slot] = 0.0
    pxy[slot] = [x0 - v * 0.5, 0.0]
    sv[slot] = True
    return dataclasses.replace(
        w,
        agent_feat=af,
        agent_valid=av,
        start_xy=sxy,
        start_heading=sh,
        prev_xy=pxy,
        start_valid=sv,
    )


def idm_dv2(v: float, gap: float, closing: float) -> float:
    """2-s speed change of highway-env's IDM (a 3, b 5, T 1.5, s0 10, delta 4) behind a lead
    at constant speed v - closing; target speed = v (no free-road acceleration)."""
    a_max, b, T, s0, dt = 3.0, 5.0, 1.5, 10.0, 0.1
    vl = max(0.0, v - closing)
    s, ve, v_target = gap, v, max(v, 1e-3)
    for _ in range(20):
        dv = ve - vl
        s_star = s0 + max(0.0, ve * T + ve * dv / (2 * np.sqrt(a_max * b)))
        acc = a_max * (1 - (ve / v_target) ** 4 - (s_star / max(s, 1e-3)) ** 2)
        acc = max(acc, -6.0)
        ve = max(0.0, ve + acc * dt)
        s += (vl - ve) * dt
    return ve - v


def dv2(pre, w, rollouts: int) -> float:
    v0 = float(np.linalg.norm(w.agent_feat[0, -1, 4:6]))
    g = torch.Generator().manual_seed(0)
    pred = predict(pre.model, pre.tokenizer, stack_windows([w]), rollouts, g, top_p=1.0)
    xy = np.asarray(pred.xy[0][:, 0])  # (R, T, 2)
    return float((np.linalg.norm(xy[:, 3] - xy[:, 2], axis=-1) / 0.5).mean() - v0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("ckpts", nargs="+")
    ap.add_argument("--data", default="data/highway500")
    ap.add_argument("--rollouts", type=int, default=32)
    ap.add_argument("--json", default=None, help="also write the table here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    out = {}
    for ck in args.ckpts:
        pre = load_pretrained(ck)
        f = pre.features
        wins = open_road_windows(args.data, f)
        speeds = [float(np.linalg.norm(w.agent_feat[0, -1, 4:6])) for w in wins]
        base = np.mean([dv2(pre, w, args.rollouts) for w in wins])
        tab = {}
        for c in CLOSING:
            for gp in GAPS:
                m = np.mean([dv2(pre, with_lead(w, gp, c, f.dt), args.rollouts) for w in wins])
                ref = np.mean([idm_dv2(v, gp, c) for v in speeds])
                tab[f"g{gp:g}_c{c:g}"] = (round(float(m), 2), round(float(ref), 2))
        out[ck] = {"no_lead": round(float(base), 2), "table": tab, "windows": len(wins)}
        print(f"{ck}: {len(wins)} windows, mean speed {np.mean(speeds):.1f}, no lead {base:+.2f}")
        print("  closing \\ gap " + " ".join(f"{g:>12g}" for g in GAPS))
        for c in CLOSING:
            cells = " ".join(
                f"{tab[f'g{g:g}_c{c:g}'][0]:+6.2f}({tab[f'g{g:g}_c{c:g}'][1]:+5.1f})" for g in GAPS
            )
            print(f"  {c:>5g} m/s     {cells}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
