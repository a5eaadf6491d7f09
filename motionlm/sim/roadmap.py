"""The road network of a highway-env env as `RoadMap` polylines (centre lines + boundaries).

    rm = road_map(env, x_range=(0.0, 400.0))     # RoadMap(points (M, P, 2), valid, kind, ...)

Every lane gives its centre line (kind "centre") and the boundaries whose `line_types` entry
is drawn: CONTINUOUS / CONTINUOUS_LINE -> "boundary_solid", STRIPED -> "boundary_striped",
NONE -> skipped (highway-env marks a boundary shared by two lanes on one side only, so this
also removes the duplicates). Lines are sampled along the lane's s at `spacing` metres and cut
into polylines of at most `points` points (consecutive pieces share an end point). Straight
lanes are sampled in closed form; curved ones (roundabout circles, merge sine lanes) through
`lane.position(s, r)`. `x_range` crops to points with x inside it (the 10 km highway lanes).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from highway_env.road.lane import LineType, StraightLane

from motionlm.scene import MAP_KINDS, RoadMap

_KIND = {
    LineType.CONTINUOUS: MAP_KINDS.index("boundary_solid"),
    LineType.CONTINUOUS_LINE: MAP_KINDS.index("boundary_solid"),
    LineType.STRIPED: MAP_KINDS.index("boundary_striped"),
}
_CENTRE = MAP_KINDS.index("centre")


def _lane_samples(lane: Any, spacing: float) -> np.ndarray:
    n = max(int(np.ceil(lane.length / spacing)), 1)
    return np.minimum(np.arange(n + 1) * spacing, lane.length)  # (S,)


def _line_xy(lane: Any, s: np.ndarray, r: float) -> np.ndarray:
    """(S, 2) points of the line at lateral offset r."""
    if type(lane) is StraightLane:
        return (
            lane.start[None] + s[:, None] * lane.direction[None] + r * lane.direction_lateral[None]
        )
    return np.array([lane.position(float(si), r) for si in s], dtype=np.float64).reshape(-1, 2)


def _split(xy: np.ndarray, keep: np.ndarray, points: int) -> list[np.ndarray]:
    """Cut the kept runs of a sampled line into pieces of <= points points (shared ends)."""
    out: list[np.ndarray] = []
    if not keep.any():
        return out
    k = keep.astype(np.int8)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], k, [0]])))
    for a, b in zip(edges[0::2], edges[1::2]):  # runs [a, b)
        n = b - a
        if n < 2:
            continue
        step = points - 1
        starts = np.arange(a, b - 1, step)
        out.extend(xy[s0 : min(s0 + points, b)] for s0 in starts)
    return out


Line = tuple[np.ndarray, int, float]  # (S, 2) sampled points, kind, speed limit


def road_lines(env: Any, spacing: float = 5.0) -> list[Line]:
    """Every drawn line of `env`'s road network sampled at `spacing` metres along its lane:
    what `road_map` crops and cuts. Computing them is most of `road_map`'s cost (the 10 km
    highway lanes), so callers that crop one static road many times keep them."""
    lines: list[Line] = []
    for lane in env.unwrapped.road.network.lanes_list():
        s = _lane_samples(lane, spacing)
        half = 0.5 * float(lane.width_at(0.0))
        offsets = [(0.0, _CENTRE)]
        for side, r in ((0, -half), (1, half)):
            lt = lane.line_types[side] if lane.line_types is not None else LineType.NONE
            if lt in _KIND:
                offsets.append((r, _KIND[lt]))
        limit = float(lane.speed_limit or 0.0)
        lines.extend((_line_xy(lane, s, r), kind, limit) for r, kind in offsets)
    return lines


def road_map(
    env: Any,
    x_range: tuple[float, float] | None = None,
    spacing: float = 5.0,
    points: int = 10,
    lines: list[Line] | None = None,
) -> RoadMap:
    """RoadMap of `env.unwrapped.road.network` (see module docstring). `lines`: the network's
    `road_lines(env, spacing)`, if the caller kept them (the same result, faster)."""
    if points < 2:
        raise ValueError(f"road_map: points must be >= 2, got {points}")
    pieces: list[np.ndarray] = []
    kinds: list[int] = []
    limits: list[float] = []
    for xy, kind, limit in road_lines(env, spacing) if lines is None else lines:
        keep = (
            np.ones(len(xy), bool)
            if x_range is None
            else (xy[:, 0] >= x_range[0]) & (xy[:, 0] <= x_range[1])
        )
        got = _split(xy, keep, points)
        pieces.extend(got)
        kinds.extend([kind] * len(got))
        limits.extend([limit] * len(got))
    M = len(pieces)
    pts = np.zeros((M, points, 2), np.float32)  # (M, P, 2)
    valid = np.zeros((M, points), bool)  # (M, P)
    for m, p in enumerate(pieces):
        pts[m, : len(p)] = p
        valid[m, : len(p)] = True
    return RoadMap(
        points=pts,
        valid=valid,
        kind=np.asarray(kinds, np.int8).reshape(M),
        speed_limit=np.asarray(limits, np.float32).reshape(M),
    )
