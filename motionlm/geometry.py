"""The car ahead in my lane: the one definition of how an agent sees the others around it.

Every question of the kind "who is ahead of me in my lane, how far, how fast am I closing on
it" is answered here, in the agent's heading frame:

- frame: origin at my centre, `lon` along my heading (+ ahead), `lat` to its left (+ left);
- in my lane: |lat| < LANE_HALF_WIDTH (2 m, half of highway-env's 4 m lane: scenes store no
  lane ids, so a lane is a band around my heading line);
- ahead: lon > 0 (its centre ahead of mine);
- bumper gap: lon - (my length + its length) / 2, the free distance between two aligned cars;
- lead: among the valid others ahead in my lane, the one with the smallest bumper gap
  (NO_LEAD = -1 when there is none);
- closing speed: (my velocity - its velocity) along my heading, + when I approach it;
- time to collision: max(gap, 0) / closing when closing faster than CLOSING_EPS, else inf
  (also for a gap <= 0: in the 2 m band a car overlapping my bumper line is often beside me,
  cutting in, and one that pulls away is no collision course);
- inverse TTC (what the model is fed): max(closing, 0) / max(gap, INV_TTC_MIN_GAP), clipped to
  [0, INV_TTC_MAX]: bounded, and 0 both for no lead and for a gap that opens.

Users: `motionlm.model.lead_features` (the model's lead features), `motionlm.eval.metrics`
(`lead_ttc` of episode logs, the ttc_violation rate), `motionlm.train.dagger.gates` (the HG-DAgger
TTC gate on a live highway-env), `motionlm.eval.open_loop` (`lead_in_lane`, `moved_lead`),
`motionlm.eval.probes` (open-road windows, the synthetic lead) and
`motionlm.features.closing_windows`.

Two array backends. This module is the numpy one, the reference. The model computes the
same features in torch (`motionlm.model.lead_features`) because they run inside the model and
its torch.export / ONNX graphs, where numpy cannot run; it reads its constants from here, and
tests/test_geometry.py checks on random scenes that both give the same lead, gap, closing
speed and inverse TTC. A change to the definition is a change to both and to what trained
checkpoints were fed, so it needs a new model config key, not an edit in place.

Shapes: functions about "me and the others" take my quantities with a leading shape S (one
entry per query: an agent, a time step, both) and the others' with S + (N,) (N candidate
agents, the last axis); numpy broadcasting applies, so S may be () for one query. The frame's
heading is an argument: a caller that knows the lane direction passes it instead of the
agent's heading (`closing_windows`: +x, highway-v0's straight road).

Limits: the heading frame stands in for the lane frame, which holds on highway-env's straight
multi-lane roads. On curved roads, in junctions and roundabouts, a car in my lane on a curve
leaves the |lat| < 2 m band and a car crossing ahead enters it; there (and on real maps) the
definition has to follow lane polylines: arc length along my lane's centre line and the
lane the other agent is matched to. That is not implemented. Where the simulator knows the
lanes (the live gate), its own lane neighbour picks the lead and only the gap and TTC come
from here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

Array = Any  # a numpy array, a torch tensor or a float: the operator-only functions take all

LANE_HALF_WIDTH = 2.0  # m: |lateral offset| below which another agent is in my lane
NO_LEAD = -1  # the lead index when no agent is ahead in my lane
CLOSING_EPS = 1e-6  # m/s: slower closing than this never collides (TTC inf)
INV_TTC_MIN_GAP = 1.0  # m: the gap the inverse TTC divides by is at least this
INV_TTC_MAX = 3.0  # 1/s: the inverse TTC is clipped here (a third of a second to contact)


def velocity(speed: Array, heading: Array) -> np.ndarray:
    """(..., 2) velocity vector of a speed (...) along a heading (...) (radians)."""
    speed, heading = np.asarray(speed), np.asarray(heading)
    return np.stack([speed * np.cos(heading), speed * np.sin(heading)], axis=-1)


def in_frame(heading: Array, vec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lon, lat), each S + (N,): vectors vec S + (N, 2) in the frame of heading S (along it,
    to its left)."""
    h = np.asarray(heading)[..., None]  # S + (1,)
    c, s = np.cos(h), np.sin(h)
    return c * vec[..., 0] + s * vec[..., 1], -s * vec[..., 0] + c * vec[..., 1]


def relative_position(
    xy: np.ndarray, heading: Array, other_xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(lon, lat), each S + (N,): where the others' centres other_xy S + (N, 2) are in my
    heading frame (my centre xy S + (2,), my heading S)."""
    return in_frame(heading, np.asarray(other_xy) - np.asarray(xy)[..., None, :])


def closing_speed(heading: Array, vel: np.ndarray, other_vel: np.ndarray) -> np.ndarray:
    """S + (N,) m/s: my velocity vel S + (2,) minus each other's other_vel S + (N, 2), along my
    heading S; positive when I approach it."""
    lon, _ = in_frame(heading, np.asarray(vel)[..., None, :] - np.asarray(other_vel))
    return lon


# The elementwise relations below use Python operators only (no numpy calls), so they take
# numpy arrays, torch tensors and floats alike: motionlm.model.lead_features calls them on
# tensors inside the exported graph.


def in_lane(lat: Array) -> Array:
    """Bool, lat's shape: the lateral offset lat (m) is inside my lane."""
    return abs(lat) < LANE_HALF_WIDTH


def ahead_in_lane(lon: Array, lat: Array, ok: Array) -> Array:
    """Bool S + (N,): the other is a candidate lead (ok: bool, valid and not me)."""
    return ok & (lon > 0) & in_lane(lat)


def bumper_gap(lon: Array, length: Array, other_length: Array) -> Array:
    """Metres between my front and its rear bumper at a centre distance lon (elementwise)."""
    return lon - 0.5 * (length + other_length)


def centre_distance(gap: Array, length: Array, other_length: Array) -> Array:
    """The centre distance at which the bumper gap is `gap` (inverse of `bumper_gap`)."""
    return gap + 0.5 * (length + other_length)


def lead_index(lon: np.ndarray, lat: np.ndarray, gap: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """S int64: the index along the last axis of the candidate lead with the smallest bumper
    gap (the first of equal ones), NO_LEAD where there is none. All inputs S + (N,)."""
    cand = ahead_in_lane(lon, lat, np.asarray(ok, bool))
    if cand.shape[-1] == 0:
        return np.full(cand.shape[:-1], NO_LEAD, np.int64)
    idx = np.argmin(np.where(cand, gap, np.inf), axis=-1)
    return np.where(cand.any(axis=-1), idx, NO_LEAD).astype(np.int64)


def time_to_collision(gap: Array, closing: Array) -> np.ndarray:
    """Seconds until the bumper gap (m) closes at the closing speed (m/s), elementwise: 0 for
    a gap <= 0 that still closes, inf when the gap opens or holds (or is inf: no lead)."""
    gap = np.asarray(gap, np.float64)
    closing = np.asarray(closing, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(closing > CLOSING_EPS, np.maximum(gap, 0.0) / closing, np.inf)


def inverse_ttc(gap: Array, closing: Array) -> np.ndarray:
    """1/s, elementwise: the bounded inverse TTC the model is fed (see the module docstring)."""
    g = np.maximum(np.asarray(gap), INV_TTC_MIN_GAP)
    return np.clip(np.maximum(np.asarray(closing), 0.0) / g, 0.0, INV_TTC_MAX)


@dataclass(frozen=True)
class Lead:
    """The lead of each query (shape S): the nearest agent ahead in its lane."""

    index: np.ndarray  # S int64: index along the others' axis, NO_LEAD (-1) where none
    lon: np.ndarray  # S float: its centre ahead of mine (m); inf where none
    lat: np.ndarray  # S: its lateral offset (m, + left); 0 where none
    gap: np.ndarray  # S: bumper gap (m); inf where none
    closing: np.ndarray  # S: closing speed (m/s, + = I approach); 0 where none

    @property
    def present(self) -> np.ndarray:
        """S bool: there is a lead."""
        return self.index != NO_LEAD

    @property
    def ttc(self) -> np.ndarray:
        """S float64: time to collision with the lead (inf where none)."""
        return time_to_collision(self.gap, self.closing)

    @property
    def inverse_ttc(self) -> np.ndarray:
        """S: the model's inverse TTC of the lead (0 where none)."""
        return np.where(self.present, inverse_ttc(self.gap, self.closing), 0.0)


def find_lead(
    xy: np.ndarray,
    heading: Array,
    length: Array,
    other_xy: np.ndarray,
    other_length: np.ndarray,
    ok: np.ndarray,
    vel: np.ndarray | None = None,
    other_vel: np.ndarray | None = None,
) -> Lead:
    """The lead of each query. Me: centre xy S + (2,), heading S, length S, velocity vel
    S + (2,); the others: other_xy S + (N, 2), other_length S + (N,), ok S + (N,) bool (valid
    and not me), other_vel S + (N, 2). Without velocities the closing speed is 0."""
    lon, lat = relative_position(xy, heading, other_xy)
    gap = bumper_gap(lon, np.asarray(length)[..., None], np.asarray(other_length))
    idx = lead_index(lon, lat, gap, ok)
    if vel is None or other_vel is None:
        closing = np.zeros_like(lon)
    else:
        closing = closing_speed(heading, vel, other_vel)
    has = idx != NO_LEAD
    safe = np.where(has, idx, 0)[..., None]

    def pick(a: np.ndarray, none: float) -> np.ndarray:
        a = np.broadcast_to(a, lon.shape)
        if a.shape[-1] == 0:
            return np.full(idx.shape, none, a.dtype)
        return np.where(has, np.take_along_axis(a, safe, axis=-1)[..., 0], none)

    return Lead(
        index=idx,
        lon=pick(lon, np.inf),
        lat=pick(lat, 0.0),
        gap=pick(gap, np.inf),
        closing=pick(closing, 0.0),
    )


# ------------------------------------------------------------------ oriented boxes (numpy)
# The one oriented-box overlap test of the project: open-loop overlap rates
# (`motionlm.eval.motion_metrics`), the good-driving selector (`motionlm.selection`) and the
# log-replay simulator's collisions (`motionlm.sim.replay`) all call these.


def box_corners(xy: np.ndarray, heading: Array, length: Array, width: Array) -> np.ndarray:
    """(..., 4, 2) corners, in order around the box, of rectangles centred at xy (..., 2)."""
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    lx = np.array([0.5, 0.5, -0.5, -0.5]) * np.asarray(length)[..., None]
    ly = np.array([0.5, -0.5, -0.5, 0.5]) * np.asarray(width)[..., None]
    x = np.asarray(xy)[..., None, 0] + c * lx - s * ly
    y = np.asarray(xy)[..., None, 1] + s * lx + c * ly
    return np.stack([x, y], -1)


def boxes_overlap(a: np.ndarray, b: np.ndarray, touching: bool = True) -> np.ndarray:
    """(...) bool: do rectangles a and b (..., 4, 2 corners in order; broadcast) intersect?

    Separating-axis test: two convex polygons are disjoint iff their projections on one of
    their edge normals do not overlap; a rectangle's edge normals are its edge directions, so
    two edges per box suffice. `touching`: whether boxes that only touch (projections that
    meet at one value) count as overlapping. Pairs whose circumscribed circles are apart are
    answered without the test (most pairs of a scene)."""
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    ca, cb = a.mean(-2), b.mean(-2)  # (..., 2) centres
    ra = np.linalg.norm(a - ca[..., None, :], axis=-1).max(-1)
    rb = np.linalg.norm(b - cb[..., None, :], axis=-1).max(-1)
    near = np.linalg.norm(ca - cb, axis=-1) <= ra + rb
    out = np.zeros(near.shape, bool)
    if near.any():
        out[near] = _separating_axes_overlap(a[near], b[near], touching)
    return out


def _separating_axes_overlap(a: np.ndarray, b: np.ndarray, touching: bool = True) -> np.ndarray:
    """(P,) bool for P pairs of rectangles a, b (P, 4, 2)."""
    axes = np.concatenate([a[:, 1:3] - a[:, 0:2], b[:, 1:3] - b[:, 0:2]], 1)  # (P, 4, 2)
    pa = axes[:, :, None, 0] * a[:, None, :, 0] + axes[:, :, None, 1] * a[:, None, :, 1]
    pb = axes[:, :, None, 0] * b[:, None, :, 0] + axes[:, :, None, 1] * b[:, None, :, 1]
    if touching:
        sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))  # (P, 4 axes)
    else:
        sep = (pa.max(-1) <= pb.min(-1)) | (pb.max(-1) <= pa.min(-1))
    return ~sep.any(-1)
