"""Open-loop probes: does a model react to what a driver must react to?

Closed-loop rates say *that* a policy crashes; these probes say whether the model's sampled
futures respond to the one thing that should change them. Each takes logged ego windows with
an open road ahead, edits one thing in them, and reads the ego's rollouts:

- `gap_probe`: a synthetic slower car is placed in the ego's lane at a bumper gap g, closing at
  c m/s. A model that reads the gap brakes harder as g falls and c grows; the reference is
  highway-env's IDM over the same 2 s.
- `lane_probe`: the ego is moved d m sideways off its lane centre and given a lateral drift of
  u m/s. A lane-keeping model returns towards 0; one that holds its heading error drifts u * t.
- `open_road_brake`: no car ahead at all; the 2-s speed change with the logged history and with
  an exactly constant-speed history. A good driver does not brake on an open road.

The 2-s speed change of a rollout is its speed over 1.5-2 s minus the current speed.
`run_probe` gives any of them as a JSON-ready dict and `format_probe` as a table, which is what
`motionlm probe gap|lane|brake --model CKPT --data DIR [--json OUT]` prints.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from motionlm import geometry, lanes
from motionlm.dataset import Dataset
from motionlm.features import FeatureConfig, Window, make_window, stack_windows
from motionlm.rollout import predict
from motionlm.scene import Scene

GAPS = (5.0, 10.0, 15.0, 25.0, 40.0)  # bumper gaps (m)
CLOSING = (0.0, 4.0, 8.0)  # closing speeds (m/s)
OFFSETS = (-1.0, -0.5, 0.0, 0.5, 1.0)  # lateral offsets from the lane centre (m, + = left)
DRIFTS = (0.0, 0.2, -0.2)  # lateral drift speeds (m/s)
OPEN_ROAD_M = 60.0  # m: no lead (motionlm.lanes) within this bumper gap: an open road
WINDOW_T0 = (60, 120, 180)  # window start steps of each probed scene (6 / 12 / 18 s at 10 Hz)


def held_out_scenes(num_scenes: int, share: float = 0.12, every: int = 3) -> list[int]:
    """Every `every`-th scene of the last `share` of a dataset (scenes 440-499 of 500)."""
    first = round(num_scenes * (1.0 - share))
    return list(range(first, num_scenes, every))


def open_road_windows(
    data: str | os.PathLike | Sequence[Scene],
    features: FeatureConfig,
    scenes: Sequence[int] | None = None,
) -> list[Window]:
    """Ego windows (t0 in WINDOW_T0, 4 s of future logged) with no agent ahead in its lane,
    from a dataset directory or a sequence of scenes (default: `held_out_scenes`)."""
    ds = Dataset(data) if isinstance(data, str | os.PathLike) else data
    wins = []
    for si in held_out_scenes(len(ds)) if scenes is None else scenes:
        sc = ds[si]
        for t0 in WINDOW_T0:
            if t0 + 40 >= sc.tracks.num_steps:
                continue
            w = make_window(sc, t0, sc.ego, features)
            lead = lanes.window_lanes(w, features.map_kinds)  # the model's own lead
            if lead["present"][0] and lead["gap"][0] < OPEN_ROAD_M:
                continue
            wins.append(w)
    return wins


def _speed(w: Window) -> float:
    return float(np.linalg.norm(w.agent_feat[0, -1, 4:6]))


def with_lead(w: Window, gap: float, closing: float, dt: float, slot: int = 1) -> Window:
    """`w` with agent slot `slot` replaced by a car straight ahead in the ego's lane at bumper
    gap `gap` (m), driving at the ego's speed minus `closing` over the whole history."""
    af, av = w.agent_feat.copy(), w.agent_valid.copy()
    H = af.shape[1]
    v = max(0.0, _speed(w) - closing)
    length, width = 5.0, 2.0
    x0 = geometry.centre_distance(gap, af[0, -1, 6], length)  # centre to centre
    for k in range(H):
        af[slot, k] = [x0 - v * (H - 1 - k) * dt, 0.0, 1.0, 0.0, v, 0.0, length, width]
    av[slot] = True
    sxy, sh, pxy, sv = (
        w.start_xy.copy(),
        w.start_heading.copy(),
        w.prev_xy.copy(),
        w.start_valid.copy(),
    )
    sxy[slot], sh[slot], pxy[slot], sv[slot] = [x0, 0.0], 0.0, [x0 - v * 0.5, 0.0], True
    return dataclasses.replace(
        w,
        agent_feat=af,
        agent_valid=av,
        start_xy=sxy,
        start_heading=sh,
        prev_xy=pxy,
        start_valid=sv,
    )


def shifted(w: Window, d: float, u: float, dt: float) -> Window:
    """`w` with the ego `d` m to the left (+y) of where it was and drifting `u` m/s sideways:
    everything else (agents, map, their futures) moves by -d in the ego frame."""
    af, mf = w.agent_feat.copy(), w.map_feat.copy()
    sxy, pxy, fut = w.start_xy.copy(), w.prev_xy.copy(), w.future_xy.copy()
    af[1:, :, 1] -= d
    sxy[1:, 1] -= d
    pxy[1:, 1] -= d
    mf[:, :, 1] -= d
    fut[1:, :, 1] -= d
    H = af.shape[1]
    v = _speed(w)
    h = float(np.arctan2(u, max(v, 1e-3)))
    c, s = np.cos(h), np.sin(h)
    for k in range(H):
        tk = (H - 1 - k) * dt
        af[0, k, :6] = [-v * c * tk, -v * s * tk, c, s, v * c, v * s]
    sh = w.start_heading.copy()
    sh[0] = h
    pxy[0] = [-v * c * 0.5, -v * s * 0.5]
    return dataclasses.replace(
        w, agent_feat=af, map_feat=mf, start_xy=sxy, prev_xy=pxy, start_heading=sh, future_xy=fut
    )


def constant_history(w: Window, dt: float) -> Window:
    """`w` with the ego's history replaced by exactly constant velocity up to its state at t0."""
    af = w.agent_feat.copy()
    H = af.shape[1]
    v = af[0, -1, 4:6]
    for k in range(H):
        af[0, k, 0:2] = af[0, -1, 0:2] - v * (H - 1 - k) * dt
        af[0, k, 2:4] = af[0, -1, 2:4]
        af[0, k, 4:6] = v
    return dataclasses.replace(w, agent_feat=af)


def idm_speed_change(v: float, gap: float, closing: float, seconds: float = 2.0) -> float:
    """Speed change over `seconds` of highway-env's IDM (a 3, b 5, T 1.5, s0 10, delta 4, acc
    >= -6) at speed v behind a lead at constant speed v - closing; target speed v."""
    a_max, b, T, s0, dt = 3.0, 5.0, 1.5, 10.0, 0.1
    vl = max(0.0, v - closing)
    s, ve, v_target = gap, v, max(v, 1e-3)
    for _ in range(round(seconds / dt)):
        s_star = s0 + max(0.0, ve * T + ve * (ve - vl) / (2 * np.sqrt(a_max * b)))
        acc = max(a_max * (1 - (ve / v_target) ** 4 - (s_star / max(s, 1e-3)) ** 2), -6.0)
        ve = max(0.0, ve + acc * dt)
        s += (vl - ve) * dt
    return ve - v


def _rollouts(pre: Any, w: Window, rollouts: int, top_p: float, seed: int) -> np.ndarray:
    """(R, T, 2) ego waypoints in the window frame."""
    g = torch.Generator().manual_seed(seed)
    pred = predict(pre.model, pre.tokenizer, stack_windows([w]), rollouts, g, top_p=top_p)
    return np.asarray(pred.xy[0][:, 0])


def speed_change_2s(pre: Any, w: Window, rollouts: int = 32, seed: int = 0) -> float:
    """Mean over `rollouts` (top-p 1) of the ego's speed over 1.5-2 s minus its speed at t0."""
    xy = _rollouts(pre, w, rollouts, 1.0, seed)
    return float((np.linalg.norm(xy[:, 3] - xy[:, 2], axis=-1) / 0.5).mean() - _speed(w))


def gap_probe(
    pre: Any,
    windows: Sequence[Window],
    gaps: Sequence[float] = GAPS,
    closing: Sequence[float] = CLOSING,
    rollouts: int = 32,
) -> dict[str, Any]:
    """{"no_lead": m/s, "cells": {(gap, closing): {"model": m/s, "idm": m/s}}, "windows": n}."""
    if not windows:
        raise ValueError("gap probe: no open-road ego windows in the data")
    dt = pre.features.dt
    cells = {}
    for c in closing:
        for g in gaps:
            model = np.mean(
                [speed_change_2s(pre, with_lead(w, g, c, dt), rollouts) for w in windows]
            )
            idm = np.mean([idm_speed_change(_speed(w), g, c) for w in windows])
            cells[(float(g), float(c))] = {"model": float(model), "idm": float(idm)}
    base = float(np.mean([speed_change_2s(pre, w, rollouts) for w in windows]))
    return {"no_lead": base, "cells": cells, "windows": len(windows)}


def lane_probe(
    pre: Any,
    windows: Sequence[Window],
    offsets: Sequence[float] = OFFSETS,
    drifts: Sequence[float] = DRIFTS,
    rollouts: int = 16,
) -> dict[tuple[float, float], list[float]]:
    """{(offset, drift): [lateral offset of the median rollout from the lane centre after 2,
    4 and 8 s, mean over windows]} (m, + = left)."""
    if not windows:
        raise ValueError("lane probe: no open-road ego windows in the data")
    dt = pre.features.dt
    out = {}
    for u in drifts:
        for d in offsets:
            res = []
            for w in windows:
                xy = _rollouts(pre, shifted(w, d, u, dt), rollouts, 0.95, 0)
                y = np.median(xy[:, :, 1], axis=0)  # (T,) in the window frame
                res.append([y[3] + d, y[7] + d, y[15] + d])  # back to the lane-centre frame
            out[(float(d), float(u))] = [float(v) for v in np.mean(res, axis=0)]
    return out


def open_road_brake(pre: Any, windows: Sequence[Window], rollouts: int = 32) -> dict[str, float]:
    """Mean 2-s speed change and share of windows braking > 1 m/s, with the logged history and
    with an exactly constant-speed one."""
    if not windows:
        raise ValueError("open-road probe: no open-road ego windows in the data")
    dt = pre.features.dt
    res = np.array(
        [
            [
                speed_change_2s(pre, w, rollouts),
                speed_change_2s(pre, constant_history(w, dt), rollouts),
            ]
            for w in windows
        ]
    )
    return {
        "logged_history": float(res[:, 0].mean()),
        "constant_history": float(res[:, 1].mean()),
        "brake_share_logged": float((res[:, 0] < -1).mean()),
        "brake_share_constant": float((res[:, 1] < -1).mean()),
        "windows": float(len(windows)),
    }


# ------------------------------------------------------------------ reports (motionlm probe)

PROBES = ("gap", "lane", "brake")
LANE_AFTER_S = (2.0, 4.0, 8.0)  # the lane probe's horizons, as lane_probe reads them


def run_probe(
    kind: str, pre: Any, windows: Sequence[Window], rollouts: int | None = None
) -> dict[str, Any]:
    """Probe `kind` (gap | lane | brake) on `windows` as a JSON-ready dict:
    {"probe", "windows", "mean_speed" (m/s at t0), "rollouts", and the probe's numbers}.
    `rollouts` None: each probe's own default."""
    if kind not in PROBES:
        raise ValueError(f"unknown probe {kind!r}, expected one of {PROBES}")
    kw = {} if rollouts is None else {"rollouts": int(rollouts)}
    out: dict[str, Any] = {
        "probe": kind,
        "windows": len(windows),
        "mean_speed": float(np.mean([_speed(w) for w in windows])) if windows else float("nan"),
    }
    if kind == "gap":
        r = gap_probe(pre, windows, **kw)
        cells = [
            {"gap": g, "closing": c, "model": v["model"], "idm": v["idm"]}
            for (g, c), v in r["cells"].items()
        ]
        out.update(no_lead=r["no_lead"], cells=cells)
    elif kind == "lane":
        r = lane_probe(pre, windows, **kw)
        cells = [
            {"offset": d, "drift": u, **{f"lateral_{s:g}s": y for s, y in zip(LANE_AFTER_S, ys)}}
            for (d, u), ys in r.items()
        ]
        out.update(cells=cells)
    else:
        r = open_road_brake(pre, windows, **kw)
        out.update({k: v for k, v in r.items() if k != "windows"})
    out["rollouts"] = kw.get("rollouts", _DEFAULT_ROLLOUTS[kind])
    return out


_DEFAULT_ROLLOUTS = {"gap": 32, "lane": 16, "brake": 32}


def format_probe(result: dict[str, Any]) -> str:
    """A plain-text table of a `run_probe` result."""
    kind = result["probe"]
    lines = [
        f"{kind} probe: {result['windows']} open-road ego windows, mean speed "
        f"{result['mean_speed']:.1f} m/s, {result['rollouts']} rollouts each"
    ]
    if kind == "gap":
        by = {(c["gap"], c["closing"]): c for c in result["cells"]}
        gaps = sorted({g for g, _ in by})
        lines += [
            "2-s speed change (m/s) with a slower car ahead in the lane: model (IDM)",
            f"  no car ahead: {result['no_lead']:+.2f}",
            "  closing \\ gap " + "".join(f"{g:>14g} m" for g in gaps),
        ]
        for c in sorted({c for _, c in by}):
            cells = [by[(g, c)] for g in gaps]
            row = "".join(f"{x['model']:>+8.2f} ({x['idm']:+5.1f})" for x in cells)
            lines.append(f"  {c:>6g} m/s    {row}")
    elif kind == "lane":
        keys = [f"lateral_{s:g}s" for s in LANE_AFTER_S]
        lines += [
            "lateral offset (m, + = left) of the median rollout from the lane centre",
            "   drift m/s  offset m" + "".join(f"{f'after {s:g} s':>11}" for s in LANE_AFTER_S),
        ]
        for c in result["cells"]:
            row = "".join(f"{c[k]:>+11.2f}" for k in keys)
            lines.append(f"  {c['drift']:>+10.1f}{c['offset']:>+10.1f}{row}")
    else:
        lines += [
            "2-s speed change (m/s) on an open road; share of windows braking > 1 m/s",
            "  history       mean   braking",
            f"  logged      {result['logged_history']:>+6.2f}{result['brake_share_logged']:>10.2f}",
            f"  constant    {result['constant_history']:>+6.2f}"
            f"{result['brake_share_constant']:>10.2f}",
        ]
    return "\n".join(lines)
