"""Map geometry of real logs resampled to the project's polylines (as `motionlm.sim.roadmap`).

    pieces = resample_pieces(xy)     # list of (<= POLYLINE_POINTS, 2) arrays, shared end points

A source polyline (any point spacing) is resampled by arc length every POINT_SPACING metres
(its last point kept), then cut into pieces of at most POLYLINE_POINTS points whose
consecutive pieces share an end point, so the lane graph can be rebuilt from end points.
A closed polygon (crosswalk, drivable area) is first closed (its first point appended).
"""

from __future__ import annotations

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
