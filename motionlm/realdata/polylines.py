"""Map geometry of real logs resampled to the project's polylines (as `motionlm.sim.roadmap`).

    pieces = resample_pieces(xy)     # list of (<= POLYLINE_POINTS, 2) arrays, shared end points
    pts, valid, src = resample_batch(polys, closed)   # the same pieces of many polylines, padded

A source polyline (any point spacing) is resampled by arc length every POINT_SPACING metres
(its last point kept), then cut into pieces of at most POLYLINE_POINTS points whose
consecutive pieces share an end point, so the lane graph can be rebuilt from end points.
A closed polygon (crosswalk, drivable area) is first closed (its first point appended).
`resample_batch` does it for a whole map in one vectorised pass (both readers use it: a map
has hundreds of polylines, and one `resample_pieces` call each cost more than the rest of a
record's decoding).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

POINT_SPACING = 5.0  # metres between points (highway-env maps: motionlm.sim.roadmap)
POLYLINE_POINTS = 10  # points per stored polyline


def resample(xy: np.ndarray, spacing: float = POINT_SPACING) -> np.ndarray:
    """(S, 2) float64 points every `spacing` m of arc length along xy (K, 2), both ends kept.
    Repeated points are dropped first; a single point stays a single point."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if len(xy) == 0:
        return xy
    keep = np.ones(len(xy), bool)
    keep[1:] = np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-9
    xy = xy[keep]
    if len(xy) == 1:
        return xy
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(s[-1] / spacing - 1e-9)), 1)
    q = np.minimum(np.arange(n + 1) * spacing, s[-1])
    q[-1] = s[-1]
    return np.stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])], axis=1)


def cut(xy: np.ndarray, points: int = POLYLINE_POINTS) -> list[np.ndarray]:
    """Pieces of <= `points` points of xy (S, 2); consecutive pieces share an end point."""
    if points < 2:
        raise ValueError(f"cut: points must be >= 2, got {points}")
    if len(xy) <= points:
        return [xy] if len(xy) else []
    step = points - 1
    return [xy[a : min(a + points, len(xy))] for a in range(0, len(xy) - 1, step)]


def resample_pieces(
    xy: np.ndarray,
    closed: bool = False,
    spacing: float = POINT_SPACING,
    points: int = POLYLINE_POINTS,
) -> list[np.ndarray]:
    """`cut(resample(xy))`; `closed`: xy is a polygon (its first point is appended)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if closed and len(xy) > 2 and np.linalg.norm(xy[0] - xy[-1]) > 1e-9:
        xy = np.concatenate([xy, xy[:1]])
    return cut(resample(xy, spacing), points)


def resample_batch(
    polys: Sequence[np.ndarray],
    closed: Sequence[bool] | np.ndarray,
    spacing: float = POINT_SPACING,
    points: int = POLYLINE_POINTS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`resample_pieces(polys[i], closed[i])` of every polyline at once, padded.

    Returns points (M, points, 2) float32, valid (M, points) bool (a prefix of each row) and
    source (M,) int64, the index in `polys` of each piece: the pieces of polyline 0 first, in
    order, then those of polyline 1, ... (an empty polyline has none, a single point one piece
    of one point). Same pieces as `resample_pieces` to ~1e-9 m: each polyline's arc length is
    its own (a global cumulative sum minus its start), and one interpolation runs on all of
    them laid end to end, 1 m apart, so no resampled point mixes two polylines."""
    if points < 2:
        raise ValueError(f"resample_batch: points must be >= 2, got {points}")
    f_count = len(polys)
    if len(closed) != f_count:
        raise ValueError(f"resample_batch: {len(closed)} closed flags for {f_count} polylines")
    polys = [np.asarray(p, np.float64).reshape(-1, 2) for p in polys]  # the caller's stay
    for i in np.flatnonzero(np.asarray(closed, bool)).tolist():
        p = polys[i]
        if len(p) > 2 and np.hypot(*(p[0] - p[-1])) > 1e-9:
            polys[i] = np.concatenate([p, p[:1]])
    counts = np.array([len(p) for p in polys], np.int64)  # (F,) source points per polyline
    if f_count == 0 or counts.sum() == 0:
        return (
            np.zeros((0, points, 2), np.float32),
            np.zeros((0, points), bool),
            np.zeros(0, np.int64),
        )
    xy = np.concatenate(polys)  # (N, 2) all source points
    pid = np.repeat(np.arange(f_count), counts)  # (N,) polyline of each point
    start = np.cumsum(counts) - counts
    is_first = np.zeros(len(xy), bool)
    is_first[start[counts > 0]] = True
    step = np.zeros(len(xy))
    step[1:] = np.hypot(*np.diff(xy, axis=0).T)
    keep = is_first | (step > 1e-9)  # repeated points dropped, as `resample` does
    xy, pid, is_first = xy[keep], pid[keep], is_first[keep]
    kept = np.bincount(pid, minlength=f_count)  # (F,) points left per polyline
    seg = np.zeros(len(xy))
    seg[1:] = np.hypot(*np.diff(xy, axis=0).T)
    seg[is_first] = 0.0
    cum = np.cumsum(seg)
    kstart = np.cumsum(kept) - kept
    s = cum - cum[kstart[pid]]  # (N,) arc length inside each polyline
    length = np.zeros(f_count)
    has = kept > 0
    length[has] = s[(kstart + kept - 1)[has]]
    n = np.maximum(np.ceil(length / spacing - 1e-9).astype(np.int64), 1)
    samples = np.where(kept >= 2, n + 1, kept)  # (F,) resampled points per polyline
    opid = np.repeat(np.arange(f_count), samples)
    ostart = np.cumsum(samples) - samples
    j = np.arange(len(opid)) - ostart[opid]  # point number inside its polyline
    q = np.minimum(j * spacing, length[opid])
    q[(ostart + samples - 1)[samples > 0]] = length[samples > 0]  # the end kept exactly
    base = np.cumsum(length + 1.0) - (length + 1.0)  # polylines end to end, 1 m apart
    xs, qs = s + base[pid], q + base[opid]
    rs = np.stack([np.interp(qs, xs, xy[:, 0]), np.interp(qs, xs, xy[:, 1])], axis=1)
    # Cut into pieces of <= `points` points sharing end points (`cut`).
    stride = points - 1
    pieces = np.where(samples <= points, np.minimum(samples, 1), -(-(samples - 1) // stride))
    source = np.repeat(np.arange(f_count), pieces)  # (M,)
    k = np.arange(len(source)) - (np.cumsum(pieces) - pieces)[source]  # piece number
    first_pt = ostart[source] + k * stride
    size = np.minimum(points, samples[source] - k * stride)
    valid = np.arange(points)[None, :] < size[:, None]  # (M, points)
    idx = np.where(valid, first_pt[:, None] + np.arange(points)[None, :], 0)
    out = np.where(valid[..., None], rs[idx], 0.0).astype(np.float32)
    return out, valid, source.astype(np.int64)
