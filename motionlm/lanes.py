"""The car ahead in my lane, on any map: lane matching, lane successors, the lead along lanes.

This is the one implementation of "who is ahead of me in my lane" for maps with lane centre
lines (real logs and highway-env alike). It runs in torch because the model computes it inside
its exported graph (`motionlm.model`, `ModelConfig.lane_geometry="graph"`); the evaluators,
probes and training-data filters call the same functions on numpy windows through
`window_lanes` (one window or a stack), so the model and every metric see the same lead.

Definitions (all in one window's frame, metres, radians):

- lane points: the polylines of kind "centre" (the map's lane centre lines, cut into pieces
  that share end points); their point order is the driving direction.
- my lane: the lane-centre *segment* nearest my centre among those within LANE_MATCH_RADIUS
  whose direction is within LANE_MAX_HEADING_ERROR of my heading (a compatible direction: not
  the oncoming lane, not a crossing lane in a junction). No such segment: I am not on a lane.
- my arc position: distance along that polyline from its first point to my projection.
- successors: polyline j follows i when i's last point is within SUCCESSOR_TOLERANCE of j's
  first point and their directions there differ by less than SUCCESSOR_MAX_TURN; paths follow
  up to SUCCESSOR_DEPTH successors (pieces of 45 m: 135 m and more ahead).
- the lead: among the other valid agents that are on a lane, the one with the smallest bumper
  gap along my lane: its arc position ahead of mine on my polyline, or on a polyline my path
  reaches (the remaining length of mine, the lengths of the polylines between, its arc
  position), minus half of both lengths. An agent on a lane beside mine, or on a lane that
  merely crosses my path, is not my lead.
- an agent not on a lane (no map, off the road, a pedestrian on the sidewalk) falls back to
  `motionlm.geometry`'s band: the nearest agent ahead within +-2 m of its heading line.
- the road edges: polylines of kind "road_edge" when the window has any, else the solid lines
  ("boundary_solid": highway-env draws only its roads' outer lines solid and stores no
  edges). Left / right distance: the nearest edge segment point on each side within
  +-LANE_EDGE_REACH m along my heading.

Closing speed, TTC and inverse TTC are `motionlm.geometry`'s (my velocity minus its velocity
along my heading). Shapes: B windows, N agents (the first A are the queries), M polylines,
P points per polyline (S = P - 1 segments).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from motionlm import geometry

LANE_MATCH_RADIUS = 2.0  # m: farther from every lane centre = not on a lane
LANE_MAX_HEADING_ERROR = math.pi / 4  # rad: a lane more than 45 degrees off is not mine
SUCCESSOR_TOLERANCE = 1.0  # m between one piece's last and the next piece's first point
SUCCESSOR_MAX_TURN = math.pi / 3  # rad between their directions at the joint
SUCCESSOR_DEPTH = 3  # polylines followed beyond my own
LANE_EDGE_REACH = 10.0  # m ahead / behind within which road-edge points count
LANE_EDGE_NONE = 20.0  # m: the edge distance reported when no edge point is near
_BIG = 1.0e6  # "unreachable" distance (finite: ONNX and bf16 friendly)


@dataclass(frozen=True)
class LaneMatch:
    """Where each agent is on the lane graph (one entry per agent)."""

    on_lane: Tensor  # (B, N) bool
    poly: Tensor  # (B, N) long, polyline index (0 where not on a lane)
    arc: Tensor  # (B, N) metres along that polyline from its first point
    offset: Tensor  # (B, N) signed lateral offset from the lane centre (+ = left of it)
    lane_heading: Tensor  # (B, N) the lane's direction at the matched point (rad)


@dataclass(frozen=True)
class LaneLead:
    """The lead of each query agent (the first A agents)."""

    present: Tensor  # (B, A) bool
    index: Tensor  # (B, A) long, agent index of the lead (any index where none)
    gap: Tensor  # (B, A) bumper gap, metres (_BIG where none)
    closing: Tensor  # (B, A) m/s, + when I approach it (0 where none)
    lateral: Tensor  # (B, A) its lateral offset in my heading frame, metres (0 where none)
    along_lane: Tensor  # (B, A) bool: found along my lane (False: band fallback or none)


def _at_least_one_segment(
    map_xy: Tensor, map_valid: Tensor, keep: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """A map with no polyline or fewer than 2 points per polyline gets one invalid 2-point
    polyline, so that every reduction below has something to reduce over."""
    B, M, P = map_valid.shape
    if M > 0 and P > 1:
        return map_xy, map_valid, keep
    xy = map_xy.new_zeros(B, M + 1, max(P, 2), 2)
    xy[:, :M, :P] = map_xy
    valid = map_valid.new_zeros(B, M + 1, max(P, 2))
    valid[:, :M, :P] = map_valid
    return xy, valid, torch.cat([keep, keep.new_zeros(B, 1)], dim=1)


def _segments(map_xy: Tensor, map_valid: Tensor, keep: Tensor) -> tuple[Tensor, ...]:
    """Segments of the kept polylines: start (B, M, S, 2), delta, unit direction, length
    (B, M, S), ok (B, M, S) bool, arc at the segment start (B, M, S), polyline length (B, M)."""
    a, b = map_xy[:, :, :-1], map_xy[:, :, 1:]
    ok = map_valid[:, :, :-1] & map_valid[:, :, 1:] & keep[:, :, None]
    d = b - a
    seg_len = torch.sqrt((d * d).sum(-1) + 1e-12)
    u = d / seg_len[..., None]
    okf = ok.to(seg_len.dtype)
    lens = seg_len * okf
    s0 = torch.cumsum(lens, dim=-1) - lens
    return a, d, u, seg_len, ok, s0, lens.sum(-1)


def _project(pos: Tensor, a: Tensor, d: Tensor, seg_len: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Each point pos (B, Q, 2) onto every segment: the segment parameter t (B, Q, M, S) in
    [0, 1], the vector from the nearest segment point to pos (B, Q, M, S, 2), its length."""
    rel = pos[:, :, None, None, :] - a[:, None]  # (B, Q, M, S, 2)
    t = ((rel * d[:, None]).sum(-1) / (seg_len[:, None] ** 2)).clamp(0.0, 1.0)
    diff = rel - t[..., None] * d[:, None]
    dist = torch.sqrt((diff * diff).sum(-1) + 1e-12)
    return t, diff, dist


def match_lanes(
    pos: Tensor,  # (B, N, 2)
    heading: Tensor,  # (B, N)
    ok: Tensor,  # (B, N) bool
    map_xy: Tensor,  # (B, M, P, 2)
    map_valid: Tensor,  # (B, M, P) bool
    is_lane: Tensor,  # (B, M) bool
) -> LaneMatch:
    """The lane segment each agent is on (see the module docstring)."""
    map_xy, map_valid, is_lane = _at_least_one_segment(map_xy, map_valid, is_lane)
    a, d, u, seg_len, seg_ok, s0, _ = _segments(map_xy, map_valid, is_lane)
    B, M, S = seg_len.shape
    t, diff, dist = _project(pos, a, d, seg_len)
    c, s = torch.cos(heading)[..., None, None], torch.sin(heading)[..., None, None]
    cos_err = c * u[:, None, ..., 0] + s * u[:, None, ..., 1]  # (B, N, M, S)
    cand = (
        seg_ok[:, None]
        & (cos_err > math.cos(LANE_MAX_HEADING_ERROR))
        & (dist < LANE_MATCH_RADIUS)
        & ok[..., None, None]
    )
    score = torch.where(cand, dist, torch.full_like(dist, _BIG)).reshape(B, pos.shape[1], M * S)
    best, idx = score.min(dim=-1)  # (B, N)
    on = best < _BIG * 0.5
    poly = torch.div(idx, S, rounding_mode="floor")
    flat = idx[..., None]

    def pick(x: Tensor) -> Tensor:  # (B, N, M, S) -> (B, N) at the best segment
        return torch.gather(x.reshape(B, pos.shape[1], M * S), 2, flat).squeeze(2)

    t_b = pick(t)
    seg = lambda x: pick(x[:, None].expand(B, pos.shape[1], M, S))  # noqa: E731
    arc = seg(s0) + t_b * seg(seg_len)
    ux, uy = seg(u[..., 0]), seg(u[..., 1])
    dx, dy = pick(diff[..., 0]), pick(diff[..., 1])
    offset = ux * dy - uy * dx  # cross(lane dir, me - nearest point)
    zero = torch.zeros_like(arc)
    return LaneMatch(
        on_lane=on,
        poly=poly * on.to(poly.dtype),
        arc=torch.where(on, arc, zero),
        offset=torch.where(on, offset, zero),
        lane_heading=torch.where(on, torch.atan2(uy, ux), zero),
    )


def successor_distances(map_xy: Tensor, map_valid: Tensor, is_lane: Tensor) -> Tensor:
    """(B, M, M): metres from the end of polyline i to the start of polyline j along up to
    SUCCESSOR_DEPTH successors (0 when j directly follows i, _BIG when j is not reached)."""
    M0 = map_xy.shape[1]
    map_xy, map_valid, is_lane = _at_least_one_segment(map_xy, map_valid, is_lane)
    _, _, u, seg_len, seg_ok, _, length = _segments(map_xy, map_valid, is_lane)
    B, M, _ = seg_len.shape
    P = map_xy.shape[2]
    n_seg = seg_ok.sum(-1)  # (B, M) valid segments
    steps = torch.arange(P - 1, device=map_xy.device)
    # First / last valid segment (a valid prefix in windows; any mask is handled).
    okf = seg_ok.to(map_xy.dtype)  # float scores: argmax over ints is not in every runtime
    first_seg = (okf * (P - 1 - steps).to(map_xy.dtype)).argmax(-1)
    last_seg = (okf * (steps + 1).to(map_xy.dtype)).argmax(-1)
    first = torch.gather(map_xy, 2, first_seg[..., None, None].expand(B, M, 1, 2)).squeeze(2)
    last = torch.gather(map_xy, 2, (last_seg + 1)[..., None, None].expand(B, M, 1, 2)).squeeze(2)
    u_first = torch.gather(u, 2, first_seg[..., None, None].expand(B, M, 1, 2)).squeeze(2)
    u_last = torch.gather(u, 2, last_seg[..., None, None].expand(B, M, 1, 2)).squeeze(2)
    gap = last[:, :, None] - first[:, None]  # (B, M, M, 2)
    close = torch.sqrt((gap * gap).sum(-1) + 1e-12) < SUCCESSOR_TOLERANCE
    turn_ok = (u_last[:, :, None] * u_first[:, None]).sum(-1) > math.cos(SUCCESSOR_MAX_TURN)
    lane = (n_seg > 0) & is_lane
    eye = torch.eye(M, dtype=torch.bool, device=map_xy.device)[None]
    succ = close & turn_ok & lane[:, :, None] & lane[:, None, :] & ~eye
    d1 = torch.where(succ, torch.zeros_like(gap[..., 0]), torch.full_like(gap[..., 0], _BIG))
    dist = d1
    for _ in range(SUCCESSOR_DEPTH - 1):  # one more polyline in between per pass
        via = dist[:, :, :, None] + length[:, None, :, None] + d1[:, None, :, :]  # (B,M,K,M)
        dist = torch.minimum(dist, via.amin(dim=2)).clamp(max=_BIG)
    return dist[:, :M0, :M0]


def lane_lead(
    pos: Tensor,  # (B, N, 2)
    heading: Tensor,  # (B, N)
    length: Tensor,  # (B, N) metres
    vel: Tensor,  # (B, N, 2)
    ok: Tensor,  # (B, N) bool: valid at the current step
    map_xy: Tensor,  # (B, M, P, 2)
    map_valid: Tensor,  # (B, M, P) bool
    is_lane: Tensor,  # (B, M) bool
    num_queries: int,
) -> tuple[LaneLead, LaneMatch]:
    """The lead of each of the first `num_queries` agents (module docstring), and every
    agent's lane match."""
    A = num_queries
    B, N = ok.shape
    map_xy, map_valid, is_lane = _at_least_one_segment(map_xy, map_valid, is_lane)
    m = match_lanes(pos, heading, ok, map_xy, map_valid, is_lane)
    _, _, _, _, _, _, poly_len = _segments(map_xy, map_valid, is_lane)
    dsucc = successor_distances(map_xy, map_valid, is_lane)  # (B, M, M)
    pa, pn = m.poly[:, :A], m.poly  # (B, A), (B, N)
    # D[m_a, m_n] for each (a, n): rows of my polyline, columns of theirs.
    rows = torch.gather(dsucc, 1, pa[..., None].expand(B, A, dsucc.shape[2]))  # (B, A, M)
    via_d = torch.gather(rows, 2, pn[:, None, :].expand(B, A, N))  # (B, A, N)
    my_len = torch.gather(poly_len, 1, pa)  # (B, A)
    arc_a, arc_n = m.arc[:, :A, None], m.arc[:, None, :]
    same = pa[..., None] == pn[:, None, :]
    ahead_same = torch.where(arc_n - arc_a > 0, arc_n - arc_a, torch.full_like(arc_n - arc_a, _BIG))
    via = (my_len[..., None] - arc_a) + via_d + arc_n
    path = torch.where(same, ahead_same, via).clamp(max=_BIG)
    not_me = (
        torch.arange(N, device=ok.device)[None, :] != torch.arange(A, device=ok.device)[:, None]
    )
    other_ok = ok[:, None, :] & not_me[None]  # (B, A, N)
    cand = other_ok & m.on_lane[:, None, :] & m.on_lane[:, :A, None] & (path < _BIG * 0.5)
    half = 0.5 * (length[:, :A, None] + length[:, None, :])
    lane_gap = torch.where(cand, path - half, torch.full_like(path, _BIG))

    # Band fallback for queries that are not on a lane (geometry's definition).
    c, s = torch.cos(heading[:, :A])[..., None], torch.sin(heading[:, :A])[..., None]
    dx = pos[:, None, :, 0] - pos[:, :A, None, 0]
    dy = pos[:, None, :, 1] - pos[:, :A, None, 1]
    lon, lat = c * dx + s * dy, -s * dx + c * dy  # (B, A, N)
    band = geometry.ahead_in_lane(lon, lat, other_ok)
    band_gap = torch.where(
        band, geometry.bumper_gap(lon, length[:, :A, None], length[:, None, :]), lane_gap * 0 + _BIG
    )
    use_lane = m.on_lane[:, :A, None]
    gaps = torch.where(use_lane, lane_gap, band_gap)
    gmin, idx = gaps.min(dim=2)  # (B, A)
    present = gmin < _BIG * 0.5
    dvx = vel[:, :A, None, 0] - vel[:, None, :, 0]
    dvy = vel[:, :A, None, 1] - vel[:, None, :, 1]
    closing_all = c * dvx + s * dvy  # (B, A, N) my velocity minus its, along my heading
    g = idx[..., None]
    closing = torch.gather(closing_all, 2, g).squeeze(2)
    lateral = torch.gather(lat, 2, g).squeeze(2)
    zero = torch.zeros_like(gmin)
    lead = LaneLead(
        present=present,
        index=idx,
        gap=torch.where(present, gmin, zero + _BIG),
        closing=torch.where(present, closing, zero),
        lateral=torch.where(present, lateral, zero),
        along_lane=present & m.on_lane[:, :A],
    )
    return lead, m


def edge_distances(
    pos: Tensor,  # (B, A, 2)
    heading: Tensor,  # (B, A)
    map_xy: Tensor,  # (B, M, P, 2)
    map_valid: Tensor,  # (B, M, P) bool
    is_edge: Tensor,  # (B, M) bool
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Distance to the nearest road-edge point on my left / right within +-LANE_EDGE_REACH m
    along my heading (LANE_EDGE_NONE where none), and whether one was found: (B, A) each."""
    map_xy, map_valid, is_edge = _at_least_one_segment(map_xy, map_valid, is_edge)
    a, d, _, seg_len, seg_ok, _, _ = _segments(map_xy, map_valid, is_edge)
    _, diff, dist = _project(pos, a, d, seg_len)  # diff = me - nearest point
    c, s = torch.cos(heading)[..., None, None], torch.sin(heading)[..., None, None]
    lon = -(c * diff[..., 0] + s * diff[..., 1])  # the point ahead (+) of me
    lat = -(-s * diff[..., 0] + c * diff[..., 1])  # the point left (+) of me
    near = seg_ok[:, None] & (lon.abs() < LANE_EDGE_REACH)
    B, Aq = pos.shape[:2]
    none = torch.full_like(dist, LANE_EDGE_NONE)
    left_c, right_c = near & (lat > 0), near & (lat <= 0)
    MS = dist.shape[2] * dist.shape[3]
    left = torch.where(left_c, dist, none).reshape(B, Aq, MS).amin(-1).clamp(max=LANE_EDGE_NONE)
    right = torch.where(right_c, dist, none).reshape(B, Aq, MS).amin(-1).clamp(max=LANE_EDGE_NONE)
    has_l = left_c.reshape(B, Aq, MS).any(-1)
    has_r = right_c.reshape(B, Aq, MS).any(-1)
    return left, right, has_l, has_r


# --------------------------------------------------------------------------- windows


def kind_masks(
    map_feat: Tensor, map_valid: Tensor, map_kinds: str | None = None
) -> tuple[Tensor, Tensor]:
    """(is_lane, is_edge), (B, M) bool each, from the one-hot kind columns of window map
    features (`motionlm.features.map_features` under FeatureConfig.map_kinds; None: the
    encoding the feature width implies)."""
    from motionlm.features import map_feature_width, map_kind_columns

    if map_kinds is None:
        map_kinds = "all" if map_feat.shape[-1] == map_feature_width("all") else "one_hot"
    cols = map_kind_columns(map_kinds)
    present = map_valid.any(-1)
    onehot = map_feat[..., 4 : 4 + len(cols)] * map_valid[..., None].to(map_feat.dtype)
    kind = onehot.amax(dim=2) > 0.5  # (B, M, K): the kind of its valid points
    is_lane = kind[..., cols.index("centre")] & present
    solid = kind[..., cols.index("boundary_solid")] & present
    if "road_edge" in cols:
        edge = kind[..., cols.index("road_edge")] & present
        has_edge = edge.any(dim=1, keepdim=True)
        is_edge = (edge & has_edge) | (solid & ~has_edge)
    else:
        is_edge = solid
    return is_lane, is_edge


@dataclass(frozen=True)
class WindowLanes:
    """`window_lane_lead`'s result: the lead, every agent's lane match, and what it used."""

    lead: LaneLead
    match: LaneMatch
    heading: Tensor  # (B, N) every agent's heading at t0 (window frame)
    is_edge: Tensor  # (B, M) bool: the polylines taken as road edges


def window_lane_lead(
    agent_feat: Tensor,  # (B, N, H, F) window agent features (x, y, cos, sin, vx, vy, L, W...)
    agent_valid: Tensor,  # (B, N, H) bool
    start_valid: Tensor,  # (B, N) bool
    map_feat: Tensor,  # (B, M, P, F_map)
    map_valid: Tensor,  # (B, M, P) bool
    num_queries: int,
    map_kinds: str | None = None,
) -> WindowLanes:
    """`lane_lead` on windows (the model's inputs): agents at t0, lanes and edges from the
    one-hot map kinds. The model and `window_lanes` both call this."""
    cur = agent_feat[:, :, -1].float()  # (B, N, F) at t0
    ok = start_valid.bool() & agent_valid[:, :, -1].bool()
    heading = torch.atan2(cur[..., 3], cur[..., 2])
    mf = map_feat.float()
    mv = map_valid.bool()
    is_lane, is_edge = kind_masks(mf, mv, map_kinds)
    lead, m = lane_lead(
        cur[..., 0:2],
        heading,
        cur[..., 6],
        cur[..., 4:6],
        ok,
        mf[..., 0:2],
        mv,
        is_lane,
        num_queries,
    )
    return WindowLanes(lead, m, heading, is_edge)


def window_lanes(batch: Any, map_kinds: str | None = None, num_queries: int = 1) -> dict[str, Any]:
    """Lead and lane state of the first `num_queries` agents of windows, as numpy: `batch` is
    one `motionlm.features.Window` or `stack_windows` output (numpy or torch arrays). Returns
    {present, index, gap, closing, lateral, along_lane, on_lane, offset, heading_error}
    (B, A) arrays (no leading B for a single Window)."""
    single = not isinstance(batch, dict)
    if single:
        batch = {
            k: getattr(batch, k)[None]
            for k in ("agent_feat", "agent_valid", "map_feat", "map_valid", "start_valid")
        }

    def t(x: Any) -> Tensor:
        return x if isinstance(x, Tensor) else torch.from_numpy(np.ascontiguousarray(x))

    with torch.no_grad():
        wl = window_lane_lead(
            t(batch["agent_feat"]),
            t(batch["agent_valid"]),
            t(batch["start_valid"]),
            t(batch["map_feat"]),
            t(batch["map_valid"]),
            num_queries,
            map_kinds,
        )
    lead, m, heading = wl.lead, wl.match, wl.heading
    A = num_queries
    err = torch.atan2(
        torch.sin(heading[:, :A] - m.lane_heading[:, :A]),
        torch.cos(heading[:, :A] - m.lane_heading[:, :A]),
    )
    out = {
        "present": lead.present,
        "index": torch.where(lead.present, lead.index, torch.full_like(lead.index, -1)),
        "gap": torch.where(lead.present, lead.gap, torch.full_like(lead.gap, float("inf"))),
        "closing": lead.closing,
        "lateral": lead.lateral,
        "along_lane": lead.along_lane,
        "on_lane": m.on_lane[:, :A],
        "offset": m.offset[:, :A],
        "heading_error": torch.where(m.on_lane[:, :A], err, torch.zeros_like(err)),
    }
    res = {k: v.numpy() for k, v in out.items()}
    return {k: v[0] for k, v in res.items()} if single else res


def scene_lead(scene: Any, agent: int, steps: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The lead of one agent of a Scene at each step (the agent's own window at that step, so
    exactly what the model is fed): {present (T,) bool, gap (T,) m (inf where none), closing
    (T,) m/s, ttc (T,) s (inf where none or opening), index (T,) agent index in the scene or
    -1}. Steps where the agent is not valid (or not in `steps`) hold "no lead"."""
    from motionlm.features import FeatureConfig, make_window, stack_windows

    tr = scene.tracks
    T = tr.num_steps
    cfg = FeatureConfig(
        dt=float(scene.dt),
        token_dt=float(scene.dt),
        history_steps=0,
        future_tokens=1,
        num_modeled=1,
        num_context=16,
        num_polylines=32,
    )
    ts = np.flatnonzero(tr.valid[agent]) if steps is None else np.asarray(steps, np.int64)
    ts = ts[tr.valid[agent, ts]]
    out = {
        "present": np.zeros(T, bool),
        "gap": np.full(T, np.inf),
        "closing": np.zeros(T),
        "ttc": np.full(T, np.inf),
        "index": np.full(T, -1, np.int64),
    }
    if ts.size == 0:
        return out
    wins = [make_window(scene, int(t), agent, cfg) for t in ts]
    for lo in range(0, len(wins), 256):
        part = wins[lo : lo + 256]
        r = window_lanes(stack_windows(part), cfg.map_kinds, 1)
        t = ts[lo : lo + len(part)]
        slot = r["index"][:, 0]
        has = r["present"][:, 0]
        out["present"][t] = has
        out["gap"][t] = np.where(has, r["gap"][:, 0], np.inf)
        out["closing"][t] = r["closing"][:, 0]
        out["ttc"][t] = np.where(
            has, geometry.time_to_collision(r["gap"][:, 0], r["closing"][:, 0]), np.inf
        )
        idx = np.array([w.agent_index[s] if s >= 0 else -1 for w, s in zip(part, slot)])
        out["index"][t] = np.where(has, idx, -1)
    return out
