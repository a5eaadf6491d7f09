"""`resample_batch` (the map resampling both real-data readers use) against `resample_pieces`.

One vectorised pass over a whole map must give the pieces that one `resample_pieces` call per
polyline gives, in order: on the AV2 fixture's real lane lines and on edge cases (empty,
single and repeated points, far-from-origin coordinates as in WOMD's frames, open polygons).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from motionlm.realdata.polylines import POLYLINE_POINTS, resample_batch, resample_pieces
from tests.realdata_paths import AV2_DIR, AV2_ID


def _pts(points: list[dict]) -> np.ndarray:
    return np.array([[p["x"], p["y"]] for p in points], np.float64)


def _check(polys: list[np.ndarray], closed: list[bool]) -> None:
    pts, valid, src = resample_batch(polys, closed)
    want = [(i, p) for i, (x, c) in enumerate(zip(polys, closed)) for p in resample_pieces(x, c)]
    assert pts.shape == (len(want), POLYLINE_POINTS, 2) and pts.dtype == np.float32
    assert valid.shape == pts.shape[:2] and src.dtype == np.int64
    assert src.tolist() == [i for i, _ in want]
    assert not (valid[:, 1:] & ~valid[:, :-1]).any()  # a prefix of each row
    assert (pts[~valid] == 0).all()
    for m, (_, p) in enumerate(want):
        assert valid[m].sum() == len(p)
        np.testing.assert_allclose(pts[m, : len(p)], p, rtol=1e-6, atol=1e-4)


def test_resample_batch_equals_resample_pieces_on_a_real_map():
    raw = json.loads((AV2_DIR / f"log_map_archive_{AV2_ID}.json").read_text())
    lanes = raw["lane_segments"].values()
    lines = [_pts(v["centerline"]) for v in lanes] + [_pts(v["left_lane_boundary"]) for v in lanes]
    rings = [_pts(v["area_boundary"]) for v in raw["drivable_areas"].values()]
    assert len(lines) == 2 * 71 and len(rings) == 2
    _check(lines + rings, [False] * len(lines) + [True] * len(rings))


def test_resample_batch_equals_resample_pieces_on_edge_cases():
    rng = np.random.default_rng(0)
    polys = [np.zeros((0, 2)), np.ones((3, 2)), np.array([[0.0, 0.0], [45.0, 0.0]])]
    polys += [
        np.cumsum(rng.normal(size=(int(rng.integers(1, 60)), 2)) * 4, axis=0) for _ in range(50)
    ]
    # far from the origin (WOMD frames are kilometres off), with short and long walks
    polys += [np.cumsum(rng.normal(0, 3, (k, 2)), axis=0) + 5000 for k in (0, 1, 2, 7, 40, 3)]
    polys.append(np.array([[1.0, 1.0], [1.0, 1.0], [4.0, 5.0]]))  # repeated point
    polys.append(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]))  # open polygon, closed
    polys.append(np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 0.0]]))  # ring already closed
    closed = [i % 3 == 0 for i in range(len(polys) - 3)] + [False, True, True]
    _check(polys, closed)
    # a lone point is one piece of one point; only empty input gives no pieces
    pts, valid, src = resample_batch([np.array([[3.0, 4.0]])], [False])
    assert src.tolist() == [0] and valid[0].sum() == 1 and pts[0, 0].tolist() == [3.0, 4.0]
    assert resample_batch([], [])[0].shape == (0, POLYLINE_POINTS, 2)
    with pytest.raises(ValueError, match="points must be >= 2"):
        resample_batch(polys, closed, points=1)
    with pytest.raises(ValueError, match="2 closed flags for 3 polylines"):
        resample_batch(polys[:3], [False, False])
