"""Collision check of sampled ego plans (the `checked` plan choice of motionlm.agent.policy).

A motion model proposes R joint futures per replan; the policy usually follows the most likely
mode of the ego's futures. With `plan_choice="checked"` it first drops the rollouts whose ego
future overlaps another car within `horizon_s`:

* the other modeled agents (window slots 1..A-1) move as the same rollout predicts them (the
  joint future the ego's plan was sampled with),
* every other car of the window's context moves at constant velocity from its last state,
  in its lane's frame where the check is given the scene's lanes (`forecast_others`,
  `follow_lanes`): the motion's component along the lane runs along the lane's centre line
  and the rest across it, so a car on a roundabout's ring is predicted round the ring, not off
  it along its tangent; on a straight lane this is the straight motion itself,

and, among the rest, the rollouts whose ego leaves the lanes (its centre farther than
`lane_half_width_m` from every lane-centre polyline of the scene's road; highway-env lanes are
4 m wide and count as off-road outside them). It takes the most likely mode of the rollouts
that remain (if every rollout overlaps, those whose first overlap comes latest; if every
collision-free one leaves the road, the collision-free ones). Cars are three discs along their
length (radius half the width plus `margin_m`), oriented by their direction of motion.

A fallback (`brake_plans`, the policy's `check_brake`): where every proposal overlaps, the ego
may instead brake at a fixed deceleration along its lane, into the centre of that lane or of
the lane to either side. The plans follow the lane's centre line (`lane_path`), so on a curve
(a roundabout's entry or ring) they stay in the lane where a straight plan along the lane's
tangent would leave the road; on a straight lane the two are the same. Those that stay on the
road are checked against each rollout's prediction of the other cars (but not the ego's
followers, `followers`, left to react to it as highway-env's drivers brake for the car ahead:
checked as driving on, a follower rear-ends every braking plan and the fallback never yields);
the one whose first overlap, in the worst rollout, comes latest is followed when that is later
than the best proposal's. From just off the road, a plan back into a lane centre counts as on
the road once its move is done (`BRAKE_SHIFT_S`). Where proposals are free but every free one
leaves the road, it tries keeping their pace (`free_pace`, the median distance they travel)
along its lane back into the lane's centre, then holding its speed, then the braking plans,
and follows the first that is free and on the road. Where the road gives the ego a route
(the policy's `route`: the roundabout's navigation route to its exit, never a model input)
and the ego is on it, the fallback plans run along the route (`route_path`) rather than the
lane's own line, which on a ring carries on round past the exit.
`CheckConfig.braking_others` (the policy's `check_braking_others`) also checks every plan
against the other cars braking on at the deceleration their history shows (in their lanes'
frames too).

This is a planner built on the model's proposals, not the model: evaluation reports name the
plan choice, and the model's own numbers are the `mode` / `greedy` rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

# Window agent features (motionlm.features.AGENT_FEATURES): x, y, cos h, sin h, vx, vy, L, W.
_X, _Y, _COS, _SIN, _VX, _VY, _LEN, _WID = range(8)


@dataclass(frozen=True)
class CheckConfig:
    horizon_s: float = 3.0  # overlaps later than this are not counted
    margin_m: float = 0.3  # added to every disc radius
    lane_half_width_m: float | None = 2.0  # None: no road check
    # Also check every other car braking on at the deceleration its history shows (the speed
    # change over its last `accel_frames` frames, 0 where it is not slowing; it stops, not
    # reverses), beside the rollout's prediction of it: a motion model trained on calm
    # traffic predicts a hard-braking lead to ease off (see docs/results.md). False: off.
    braking_others: bool = False
    accel_frames: int = 2
    # Move the other cars in their lanes' frames where the check is given the lanes
    # (`forecast_others`): round a curve with their lane rather than off it along the tangent.
    along_lanes: bool = True

    def __post_init__(self) -> None:
        if not self.horizon_s > 0 or self.margin_m < 0:
            raise ValueError(f"CheckConfig: horizon_s > 0 and margin_m >= 0, got {self}")
        if self.lane_half_width_m is not None and not self.lane_half_width_m > 0:
            raise ValueError(f"CheckConfig: lane_half_width_m must be > 0, got {self}")
        if self.accel_frames < 1:
            raise ValueError(f"CheckConfig: accel_frames must be >= 1, got {self}")


def _headings(xy: np.ndarray, start_xy: np.ndarray, start_heading: np.ndarray) -> np.ndarray:
    """(..., T, 2) positions after (..., 2) start -> (..., T) direction of motion of each step
    (the start heading where a car moves less than 5 cm in a step)."""
    prev = np.concatenate([start_xy[..., None, :], xy[..., :-1, :]], axis=-2)
    d = xy - prev
    moving = np.hypot(d[..., 0], d[..., 1]) > 0.05
    return np.where(moving, np.arctan2(d[..., 1], d[..., 0]), start_heading[..., None])


def _discs(xy: np.ndarray, heading: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Centres of 3 discs per car: (..., T, 2) + (..., T) + (...) -> (..., T, 3, 2)."""
    off = (np.array([-1.0, 0.0, 1.0]) * (length[..., None] / 3.0))[..., None, :]  # (..., 1, 3)
    u = np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # (..., T, 2)
    return xy[..., None, :] + off[..., None] * u[..., None, :]


def checked_steps(T: int, token_dt: float, cfg: CheckConfig) -> int:
    """Future steps the check looks at: those within cfg.horizon_s (at least 1, at most T)."""
    return max(1, min(T, round(cfg.horizon_s / token_dt)))


def braking_decel(
    agent_feat: np.ndarray,  # (N, H, F)
    agent_valid: np.ndarray,  # (N, H) bool
    hist_dt: float,
    frames: int = 2,
) -> np.ndarray:
    """(N,) m/s^2 >= 0: each car's deceleration over its last `frames` history frames (its
    speed drop per second; 0 where it is not slowing, has no earlier valid frame, or the
    history is one frame long)."""
    H = agent_feat.shape[1]
    k = min(int(frames), H - 1)
    if k < 1:
        return np.zeros(len(agent_feat))
    speed = np.hypot(agent_feat[:, :, _VX], agent_feat[:, :, _VY]).astype(np.float64)
    ok = agent_valid[:, -1] & agent_valid[:, -1 - k]
    drop = (speed[:, -1 - k] - speed[:, -1]) / (k * hist_dt)
    return np.where(ok, np.maximum(drop, 0.0), 0.0)


def _braking_distance(v: np.ndarray, a: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Distance covered by t from speed v slowing at a >= 0 until it stops (v, a broadcast
    against t)."""
    stop = np.where(a > 0, v / np.maximum(a, 1e-9), np.inf)
    tt = np.minimum(t, stop)
    return v * tt - 0.5 * a * tt**2


def braking_xy(last: np.ndarray, decel: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, T, 2): cars from their last state (N, F) along their heading, slowing at `decel`
    (N,) m/s^2 until they stop, at times t (T,) (constant velocity where decel is 0)."""
    v = np.hypot(last[:, _VX], last[:, _VY]).astype(np.float64)[:, None]  # (N, 1)
    s = _braking_distance(v, np.asarray(decel, np.float64)[:, None], t[None, :])  # (N, T)
    u = np.stack([last[:, _COS], last[:, _SIN]], -1).astype(np.float64)
    u /= np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-9)
    return last[:, None, _X : _Y + 1].astype(np.float64) + s[..., None] * u[:, None, :]


@dataclass(frozen=True)
class OthersForecast:
    """The check's futures of the cars a rollout does not predict, window frame, at the
    checked steps, one row per (car, motion): the context cars (window slots A..N-1) at
    constant velocity, with cfg.braking_others every other car (slots 1..N-1) braking on
    (`braking_decel`), and with the lanes the same motions in the cars' lanes' frames where
    those differ. A car appears once per motion; the check counts an overlap with any."""

    cars: np.ndarray  # (K,) int window slots
    xy: np.ndarray  # (K, Tc, 2)
    heading: np.ndarray  # (K, Tc)


LANE_FRAME_DIFF_M = 0.5  # a lane-frame motion this far from the straight one is checked too


def forecast_others(
    agent_feat: np.ndarray,  # (N, H, F) window agent features (slots 0..A-1 = modeled)
    agent_valid: np.ndarray,  # (N, H) bool
    num_modeled: int,  # A
    num_steps: int,  # Tc, the checked steps
    token_dt: float,
    cfg: CheckConfig | None = None,
    hist_dt: float = 0.1,
    lanes: tuple[np.ndarray, np.ndarray] | None = None,
    reach_m: float = np.inf,
) -> OthersForecast:
    """The other cars' futures the check uses beside a rollout's (see OthersForecast). With
    `lanes` (lane-centre segment starts and ends, same frame) and cfg.along_lanes, each
    straight motion is also moved into the car's lane frame (`follow_lanes`) and checked
    beside it where the two part by more than LANE_FRAME_DIFF_M: on a ring the straight motion
    runs off along the tangent and the lane-frame one round the ring; on a merge ramp the
    straight one heads into the main road, where the car is going, and the lane-frame one
    along the ramp. On straight lanes they are the same, and only the straight one is checked.
    Only cars that could come within `reach_m` of the ego's start (its plans' farthest reach)
    plus their own travel are put on lanes."""
    cfg = cfg or CheckConfig()
    A, Tc = int(num_modeled), int(num_steps)
    last_raw = agent_feat[:, -1]  # (N, F), as stored (float32): the straight motions from it
    last = last_raw.astype(np.float64)
    N = len(last)
    start_h = np.arctan2(last_raw[:, _SIN], last_raw[:, _COS]).astype(np.float64)
    t = token_dt * np.arange(1, Tc + 1)  # (Tc,)
    cars = [np.arange(A, N)]
    xy = [last[A:, None, _X : _Y + 1] + t[None, :, None] * last[A:, None, _VX : _VY + 1]]
    if cfg.braking_others:
        dec = braking_decel(agent_feat, agent_valid, hist_dt, cfg.accel_frames)[1:]
        cars.append(np.arange(1, N))
        xy.append(braking_xy(last_raw[1:], dec, t))  # (N-1, Tc, 2)
    heading = [np.broadcast_to(start_h[c, None], (len(c), Tc)) for c in cars]
    if lanes is not None and cfg.along_lanes and len(lanes[0]) > 0:
        travel = 1.5 * np.hypot(last[:, _VX], last[:, _VY]) * t[-1]  # lane frame: <= 1.5 x
        gap = np.hypot(*(last[:, _X : _Y + 1] - last[0, _X : _Y + 1]).T) - last[:, _LEN]
        near = agent_valid[:, -1] & (gap <= reach_m + travel + 10.0)  # 10 m: the cars' extents
        for c, straight in list(zip(cars, xy, strict=True)):
            k = np.flatnonzero(near[c])
            if len(k) == 0:
                continue
            p = last[c[k], _X : _Y + 1]
            lane_xy, lane_h, on = follow_lanes(p, start_h[c[k]], straight[k] - p[:, None], *lanes)
            apart = np.linalg.norm(lane_xy - straight[k], axis=-1).max(axis=1) > LANE_FRAME_DIFF_M
            m = on & apart
            cars.append(c[k][m])
            xy.append(lane_xy[m])
            heading.append(lane_h[m])
    return OthersForecast(
        np.concatenate(cars).astype(np.int64), np.concatenate(xy), np.concatenate(heading)
    )


def followers(agent_feat: np.ndarray, agent_valid: np.ndarray) -> np.ndarray:
    """(N,) bool: the cars following the ego (window slot 0): behind its centre along its
    heading, within FOLLOWER_ASIDE_M of that line, heading within 45 degrees of it."""
    last = agent_feat[:, -1].astype(np.float64)
    u = np.array([last[0, _COS], last[0, _SIN]])
    u /= max(float(np.linalg.norm(u)), 1e-9)
    d = last[:, _X : _Y + 1] - last[0, _X : _Y + 1]
    along, aside = d @ u, d @ np.array([-u[1], u[0]])
    h = last[:, _COS : _SIN + 1]
    same_way = h @ u > np.cos(np.pi / 4) * np.linalg.norm(h, axis=-1)
    out = agent_valid[:, -1] & (along < 0) & (np.abs(aside) < FOLLOWER_ASIDE_M) & same_way
    out[0] = False
    return out


FOLLOWER_ASIDE_M = 3.0  # a follower's centre this close to the line behind the ego


def first_overlap_step(
    rollout_xy: np.ndarray,  # (R, A, T, 2) window frame, slot 0 = ego
    agent_feat: np.ndarray,  # (N, H, F) window agent features (slots 0..A-1 = modeled)
    agent_valid: np.ndarray,  # (N, H) bool
    token_dt: float,
    cfg: CheckConfig | None = None,
    hist_dt: float = 0.1,
    forecast: OthersForecast | None = None,
    ignore: np.ndarray | None = None,
) -> np.ndarray:
    """(R,) int: index of the first future step at which the rollout's ego overlaps another car
    (modeled agents as the rollout predicts them, the rest at constant velocity; with
    cfg.braking_others also every other car braking on as its history shows, `braking_decel`
    over frames `hist_dt` s apart: `forecast_others`, straight along the cars' motion unless a
    `forecast` made with the lanes is given); T_check (the number of checked steps) where it
    does not within cfg.horizon_s. Cars marked in `ignore` (N,) bool are not checked."""
    cfg = cfg or CheckConfig()
    R, A, T, _ = rollout_xy.shape
    Tc = checked_steps(T, token_dt, cfg)
    if forecast is None:
        forecast = forecast_others(agent_feat, agent_valid, A, Tc, token_dt, cfg, hist_dt)
    last = agent_feat[:, -1]  # (N, F)
    here = agent_valid[:, -1] if ignore is None else agent_valid[:, -1] & ~ignore
    length = np.where(here, last[:, _LEN], 0.0).astype(np.float64)
    radius = np.where(here, 0.5 * last[:, _WID], 0.0).astype(np.float64) + cfg.margin_m
    start_h = np.arctan2(last[:, _SIN], last[:, _COS]).astype(np.float64)
    xy = rollout_xy[:, :, :Tc].astype(np.float64)  # (R, A, Tc, 2)
    start_xy = np.broadcast_to(last[:A, _X : _Y + 1].astype(np.float64), (R, A, 2))
    mod_h = _headings(xy, start_xy, np.broadcast_to(start_h[:A], (R, A)))
    mod = _discs(xy, mod_h, np.broadcast_to(length[:A], (R, A)))  # (R, A, Tc, 3, 2)
    ego, mod = mod[:, 0], mod[:, 1:]  # (R, Tc, 3, 2), (R, A-1, Tc, 3, 2)
    fc = _discs(forecast.xy, forecast.heading, length[forecast.cars])  # (K, Tc, 3, 2)
    others = np.concatenate([mod, np.broadcast_to(fc[None], (R, *fc.shape))], axis=1)
    ok = np.broadcast_to(np.concatenate([here[1:A], here[forecast.cars]]), (R, others.shape[1]))
    reach = radius[0] + np.concatenate([radius[1:A], radius[forecast.cars]])  # (N',)
    # (R, N', Tc, 3, 3) pairwise disc distances -> overlap per (R, N', Tc)
    d = np.linalg.norm(ego[:, None, :, :, None, :] - others[:, :, :, None, :, :], axis=-1)
    hit = (d < reach[None, :, None, None, None]).any(axis=(-1, -2)) & ok[:, :, None]
    hit_t = hit.any(axis=1)  # (R, Tc)
    return np.where(hit_t.any(axis=1), hit_t.argmax(axis=1), Tc)


def lane_centre_segments(road: Any, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A scene's lane-centre polylines as (G, 2) segment starts and ends in the frame of
    `origin` = (x, y, heading) (read from the scene's own road, not the window's features, so
    the check does not depend on how a checkpoint encodes map kinds)."""
    from motionlm.features import to_frame
    from motionlm.scene import MAP_KINDS

    centre = np.asarray(road.kind) == MAP_KINDS.index("centre")
    pts = np.asarray(road.points, np.float64)[centre]  # (Mc, P, 2)
    ok = (np.asarray(road.valid)[centre, :-1] & np.asarray(road.valid)[centre, 1:]).reshape(-1)
    a = to_frame(pts[:, :-1].reshape(-1, 2)[ok], origin)
    b = to_frame(pts[:, 1:].reshape(-1, 2)[ok], origin)
    return a, b


def leaves_road(
    ego_xy: np.ndarray,  # (R, T, 2)
    seg_a: np.ndarray,  # (G, 2) lane-centre segment starts, same frame
    seg_b: np.ndarray,  # (G, 2) ends
    token_dt: float,
    cfg: CheckConfig | None = None,
) -> np.ndarray:
    """(R,) bool: the ego's centre is farther than cfg.lane_half_width_m from every lane-centre
    segment at some checked step (False everywhere without segments or with the check off)."""
    cfg = cfg or CheckConfig()
    R, T, _ = ego_xy.shape
    if cfg.lane_half_width_m is None or len(seg_a) == 0:
        return np.zeros(R, bool)
    Tc = checked_steps(T, token_dt, cfg)
    p = ego_xy[:, :Tc].astype(np.float64)  # (R, Tc, 2)
    a, b = np.asarray(seg_a, np.float64), np.asarray(seg_b, np.float64)
    near = np.linalg.norm(a - p[:, :1].mean(axis=0), axis=-1) < 300.0  # skip far segments
    a, b = a[near], b[near]
    if len(a) == 0:
        return np.ones(R, bool)  # no lane within 300 m: everything is off the road
    seg = b - a  # (G, 2)
    len2 = np.maximum((seg**2).sum(-1), 1e-9)
    q = p[:, :, None, :]  # (R, Tc, 1, 2)
    u = np.clip(((q - a) * seg).sum(-1) / len2, 0.0, 1.0)  # (R, Tc, G)
    d = np.linalg.norm(q - (a + u[..., None] * seg), axis=-1).min(axis=-1)  # (R, Tc)
    return (d > cfg.lane_half_width_m).any(axis=1)


# The braking fallback's targets: the centre of the ego's lane, or of the lane one LANE_WIDTH_M
# to either side (highway-env's lanes are 4 m wide).
LANE_WIDTH_M = 4.0
BRAKE_LANES: tuple[int, ...] = (0, 1, -1)  # own lane first: it wins ties; +1 = to the left
BRAKE_SHIFT_S = 2.0  # seconds over which the sideways move is made


def lane_axis(
    p: np.ndarray, heading: float, seg_a: np.ndarray, seg_b: np.ndarray
) -> tuple[np.ndarray, float] | None:
    """The lane direction at point p (2,) and p's signed offset from that lane's centre (+: to
    the left of the direction): from the nearest lane-centre segment, oriented along `heading`.
    None without segments."""
    if len(seg_a) == 0:
        return None
    a, b = np.asarray(seg_a, np.float64), np.asarray(seg_b, np.float64)
    seg = b - a
    len2 = np.maximum((seg**2).sum(-1), 1e-9)
    u = np.clip(((p - a) * seg).sum(-1) / len2, 0.0, 1.0)
    near = a + u[:, None] * seg
    j = int(np.argmin(np.linalg.norm(p - near, axis=-1)))
    d = seg[j] / np.sqrt(len2[j])
    if d @ np.array([np.cos(heading), np.sin(heading)]) < 0:
        d = -d
    n = np.array([-d[1], d[0]])
    return d, float((p - near[j]) @ n)


def _shift_weight(tk: np.ndarray) -> np.ndarray:
    """(T,) the share of a sideways move done at times tk: a smoothstep over BRAKE_SHIFT_S."""
    r = np.clip(tk / BRAKE_SHIFT_S, 0.0, 1.0)
    return r * r * (3.0 - 2.0 * r)


def brake_plan(
    ego_last: np.ndarray,
    T: int,
    token_dt: float,
    decel: float,
    shift_m: float = 0.0,
    direction: np.ndarray | None = None,
) -> np.ndarray:
    """(T, 2) the ego braking at `decel` m/s^2 (0: holding its speed) until it stops, from
    its last window state `ego_last` (F,) (x, y, cos h, sin h, vx, vy, ...), at token times
    token_dt * (1..T): the same frame and clock as a sampled plan. It moves along `direction`
    (2,) (a lane's, see `lane_axis`; None: the ego's heading) and `shift_m` sideways (+: to the
    left of it) on a smoothstep over BRAKE_SHIFT_S."""
    if not decel >= 0:
        raise ValueError(f"brake_plan: decel must be >= 0, got {decel}")
    v0 = float(np.hypot(ego_last[_VX], ego_last[_VY]))
    tk = token_dt * np.arange(1, T + 1)
    s = _braking_distance(np.asarray(v0), np.asarray(float(decel)), tk)  # (T,) along the direction
    side = float(shift_m) * _shift_weight(tk)  # (T,)
    if direction is None:
        h = np.arctan2(ego_last[_SIN], ego_last[_COS])
        u = np.array([np.cos(h), np.sin(h)])
    else:
        u = np.asarray(direction, np.float64) / max(float(np.linalg.norm(direction)), 1e-9)
    n = np.array([-u[1], u[0]])  # left of the direction
    return np.asarray(ego_last[_X : _Y + 1], np.float64) + s[:, None] * u + side[:, None] * n


def brake_plans(
    ego_last: np.ndarray,
    T: int,
    token_dt: float,
    decel: float,
    seg_a: np.ndarray,
    seg_b: np.ndarray,
    lanes: tuple[int, ...] = BRAKE_LANES,
    route: np.ndarray | None = None,
) -> list[np.ndarray]:
    """The fallback's candidates, (T, 2) each, one per entry of `lanes` (0: own, +1: the next
    to the left, -1: to the right): braking at `decel` (0: holding the speed) along the lane
    (or the `route`, see `lane_plans`) into the centre of that lane, LANE_WIDTH_M apart
    (without a map: along the heading, straight and 4 m to either side)."""
    v0 = float(np.hypot(ego_last[_VX], ego_last[_VY]))
    tk = token_dt * np.arange(1, T + 1)
    s = _braking_distance(np.asarray(v0), np.asarray(float(decel)), tk)  # (T,) arc length
    return lane_plans(ego_last, s, token_dt, seg_a, seg_b, lanes, route)


def lane_plans(
    ego_last: np.ndarray,
    s: np.ndarray,  # (T,) distance travelled at token times token_dt * (1..T), non-decreasing
    token_dt: float,
    seg_a: np.ndarray,
    seg_b: np.ndarray,
    lanes: tuple[int, ...] = BRAKE_LANES,
    route: np.ndarray | None = None,
) -> list[np.ndarray]:
    """(T, 2) plans, one per entry of `lanes`, that travel `s` along the lane's centre line
    (`lane_path`) from the ego's last window state and move from its offset into the centre of
    that lane (0: own, +1: the next to the left) on a smoothstep over BRAKE_SHIFT_S; without a
    map, straight along the heading and 4 m to either side. With a `route` (P, 2) (the centre
    line of the ego's way to its destination, same frame) that passes within ROUTE_REACH_M,
    the plans run along the route instead, so at a fork (a roundabout's exit) they take the
    route's branch where the lane's own line would carry on."""
    p = np.asarray(ego_last[_X : _Y + 1], np.float64)
    h = float(np.arctan2(ego_last[_SIN], ego_last[_COS]))
    s = np.asarray(s, np.float64)
    tk = token_dt * np.arange(1, len(s) + 1)
    w = _shift_weight(tk)  # (T,) from the ego's offset to the target's
    along = None if route is None else route_path(p, h, route, s)
    if along is not None:
        centre, normal, off = along
        return [centre + (off + (k * LANE_WIDTH_M - off) * w)[:, None] * normal for k in lanes]
    axis = lane_axis(p, h, seg_a, seg_b)
    if axis is None:  # no map: straight along the heading
        u = np.array([np.cos(h), np.sin(h)])
        n = np.array([-u[1], u[0]])
        return [p + s[:, None] * u + (k * LANE_WIDTH_M * w)[:, None] * n for k in lanes]
    d, off = axis
    centre, normal = lane_path(p - off * np.array([-d[1], d[0]]), d, seg_a, seg_b, s)
    return [centre + (off + (k * LANE_WIDTH_M - off) * w)[:, None] * normal for k in lanes]


def free_pace(ego_xy: np.ndarray, ego_last: np.ndarray) -> np.ndarray:
    """(T,) the distance the ego travels by each token time in the median of the plans
    `ego_xy` (R, T, 2) (their path lengths from the ego's last window state `ego_last` (F,),
    step by step): the pace the model proposes, for a plan that keeps it along the lane."""
    xy = np.asarray(ego_xy, np.float64)
    start = np.broadcast_to(np.asarray(ego_last[_X : _Y + 1], np.float64), (len(xy), 1, 2))
    steps = np.linalg.norm(np.diff(np.concatenate([start, xy], axis=1), axis=1), axis=-1)
    return np.median(np.cumsum(steps, axis=1), axis=0)


ROUTE_REACH_M = 6.0  # a route this far from the ego is followed (a two-lane ring: either lane)


def route_path(
    p: np.ndarray, heading: float, route: np.ndarray, s: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Points (T, 2) at arc lengths `s` along the polyline `route` (P, 2) from p's nearest
    point on it, the unit normals (T, 2) to the left there, and p's signed offset from the
    route (+: left); None where the route is farther than ROUTE_REACH_M or runs against
    `heading` there (the ego has left it, or drives the other way)."""
    r = np.asarray(route, np.float64)
    seg = np.diff(r, axis=0)
    seg_len = np.linalg.norm(seg, axis=-1)
    keep = seg_len > 1e-6
    if keep.sum() == 0:
        return None
    a, seg, seg_len = r[:-1][keep], seg[keep], seg_len[keep]
    t = np.clip(((p - a) * seg).sum(-1) / seg_len**2, 0.0, 1.0)
    d = np.linalg.norm(a + t[:, None] * seg - p, axis=-1)
    j = int(np.argmin(d))
    u = seg / seg_len[:, None]
    if d[j] > ROUTE_REACH_M or u[j] @ np.array([np.cos(heading), np.sin(heading)]) < 0.0:
        return None
    arc = np.concatenate([[0.0], np.cumsum(seg_len)])  # (G+1,) at the segment starts
    s0 = arc[j] + t[j] * seg_len[j]
    q = s0 + np.asarray(s, np.float64)
    k = np.clip(np.searchsorted(arc, q, side="right") - 1, 0, len(seg) - 1)  # (T,) segments
    frac = (q - arc[k]) / seg_len[k]  # past the route's end: on along its last segment
    centre = a[k] + frac[:, None] * seg[k]
    normal = np.stack([-u[k, 1], u[k, 0]], axis=-1)
    n_j = np.array([-u[j, 1], u[j, 0]])
    return centre, normal, float((p - (a[j] + t[j] * seg[j])) @ n_j)


LANE_STEP_M = 0.5  # lane_path's marching step along the centre line


def lane_path(
    start: np.ndarray,  # (2,) a point on a lane centre
    direction: np.ndarray,  # (2,) unit, the lane's direction of travel there
    seg_a: np.ndarray,  # (G, 2) lane-centre segment starts
    seg_b: np.ndarray,  # (G, 2) ends
    s: np.ndarray,  # (T,) arc lengths >= 0 to sample
) -> tuple[np.ndarray, np.ndarray]:
    """Points (T, 2) at arc lengths `s` along the lane centre from `start`, and the unit
    normals (T, 2) to the left of the direction there: `lane_paths` for one start."""
    xy, normal = lane_paths(
        np.asarray(start, np.float64)[None],
        np.asarray(direction, np.float64)[None],
        seg_a,
        seg_b,
        np.asarray(s, np.float64)[None],
    )
    return xy[0], normal[0]


def lane_paths(
    start: np.ndarray,  # (M, 2) points on lane centres
    direction: np.ndarray,  # (M, 2) unit, each lane's direction of travel there
    seg_a: np.ndarray,  # (G, 2) lane-centre segment starts
    seg_b: np.ndarray,  # (G, 2) ends
    s: np.ndarray,  # (M, T) arc lengths >= 0 to sample
) -> tuple[np.ndarray, np.ndarray]:
    """Points (M, T, 2) at arc lengths `s` along the lane centres from `start`, and the unit
    normals (M, T, 2) to the left of the direction there. Each path marches LANE_STEP_M at a
    time along the nearest lane-centre segment that points within 45 degrees of its current
    direction (so it turns with a curve and carries on into the lane a joint leads to), and
    goes on straight where no such segment is within half a lane width (the map ends)."""
    a, b = np.asarray(seg_a, np.float64), np.asarray(seg_b, np.float64)
    seg = b - a
    len2 = np.maximum((seg**2).sum(-1), 1e-9)
    unit = seg / np.sqrt(len2)[:, None]
    left_g = np.stack([-unit[:, 1], unit[:, 0]], axis=-1)  # (G, 2)
    s = np.asarray(s, np.float64)
    M = len(s)
    n_steps = int(np.ceil(float(s.max(initial=0.0)) / LANE_STEP_M)) + 1
    pts = np.empty((M, n_steps + 1, 2))
    dirs = np.empty((M, n_steps + 1, 2))
    c = np.array(start, np.float64).reshape(M, 2)
    u = np.array(direction, np.float64).reshape(M, 2)
    pts[:, 0], dirs[:, 0] = c, u
    rows = np.arange(M)
    for i in range(1, n_steps + 1):
        q = c + LANE_STEP_M * u  # (M, 2)
        if len(a):
            along = u[:, None, 0] * unit[None, :, 0] + u[:, None, 1] * unit[None, :, 1]  # (M, G)
            qa = q[:, None, :] - a[None]  # (M, G, 2)
            w = np.clip((qa * seg[None]).sum(-1) / len2, 0.0, 1.0)
            dist = np.linalg.norm(qa - w[..., None] * seg[None], axis=-1)
            dist = np.where(np.abs(along) > np.cos(np.pi / 4), dist, np.inf)
            j = np.argmin(dist, axis=1)  # (M,)
            ok = dist[rows, j] < LANE_WIDTH_M / 2
            # back onto the segment's line (its extension past a lane that ends: straight on)
            back = (qa[rows, j] * left_g[j]).sum(-1)[:, None] * left_g[j]
            q = np.where(ok[:, None], q - back, q)
            u = np.where(ok[:, None], unit[j] * np.sign(along[rows, j])[:, None], u)
        c = q
        pts[:, i], dirs[:, i] = c, u
    step = np.linalg.norm(np.diff(pts, axis=1), axis=-1)  # (M, n_steps)
    arc = np.concatenate([np.zeros((M, 1)), np.cumsum(step, axis=1)], axis=1)
    out = np.empty((M, s.shape[1], 2))
    normal = np.empty((M, s.shape[1], 2))
    for m in range(M):
        out[m, :, 0] = np.interp(s[m], arc[m], pts[m, :, 0])
        out[m, :, 1] = np.interp(s[m], arc[m], pts[m, :, 1])
        k = np.clip(np.searchsorted(arc[m], s[m], side="right") - 1, 0, n_steps)
        normal[m] = np.stack([-dirs[m, k, 1], dirs[m, k, 0]], axis=-1)
    return out, normal


def _tangent(
    a: np.ndarray, b: np.ndarray, unit: np.ndarray, j: np.ndarray, w: np.ndarray
) -> np.ndarray:
    """(M, 2) unit tangents of the polylines at fraction w (M,) along segments j (M,): the
    segment's direction blended towards its neighbour's in the half nearer the joint (a
    chord's direction is a curve's tangent only at its middle; 5-m chords of a 24-m ring are
    12 degrees apart, enough to send a car 3 m sideways in 3 s)."""
    # the neighbours: a segment ending where j starts / starting where j ends (a lane's next
    # point, or the next lane's first at a joint), running the same way within 45 degrees
    same_way = unit[j] @ unit.T > np.cos(np.pi / 4)  # (M, G)
    to_prev = np.where(same_way, np.linalg.norm(b[None] - a[j][:, None], axis=-1), np.inf)
    to_next = np.where(same_way, np.linalg.norm(a[None] - b[j][:, None], axis=-1), np.inf)
    prev, nxt = to_prev.argmin(axis=1), to_next.argmin(axis=1)
    rows = np.arange(len(j))
    has_prev, has_next = to_prev[rows, prev] < 1e-3, to_next[rows, nxt] < 1e-3
    k = np.where(w < 0.5, prev, nxt)
    share = np.where(w < 0.5, (0.5 - w) * has_prev, (w - 0.5) * has_next)  # 0 .. 0.5
    t = (1.0 - share)[:, None] * unit[j] + share[:, None] * unit[k]
    return t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-9)


def follow_lanes(
    p: np.ndarray,  # (M, 2) cars' positions
    heading: np.ndarray,  # (M,) their headings
    disp: np.ndarray,  # (M, T, 2) straight-line displacements from p (a motion model's)
    seg_a: np.ndarray,  # (G, 2) lane-centre segment starts
    seg_b: np.ndarray,  # (G, 2) ends
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The same motions in each car's lane frame: positions (M, T, 2), headings (M, T) and
    (M,) bool, whether the car was put on a lane. A car on a lane (a lane-centre segment
    within LANE_WIDTH_M whose direction is within 45 degrees of its heading) moves the
    displacement's component along the lane's direction along the lane's centre line
    (`lane_paths`) and the sideways component across it, from its own offset, keeping its
    heading relative to the lane: on a straight lane that is the straight motion itself, on a
    curve (a roundabout's ring) the car turns with its lane where the straight motion runs off
    it. Cars on no lane, or moving backwards along theirs, keep the straight motion."""
    p = np.asarray(p, np.float64)
    heading = np.asarray(heading, np.float64)
    disp = np.asarray(disp, np.float64)
    xy = p[:, None, :] + disp
    h = np.broadcast_to(heading[:, None], disp.shape[:2]).copy()
    on = np.zeros(len(p), bool)
    a, b = np.asarray(seg_a, np.float64), np.asarray(seg_b, np.float64)
    if len(a) == 0 or len(p) == 0:
        return xy, h, on
    seg = b - a
    len2 = np.maximum((seg**2).sum(-1), 1e-9)
    unit = seg / np.sqrt(len2)[:, None]
    hu = np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # (M, 2)
    along = hu @ unit.T  # (M, G)
    pa = p[:, None, :] - a[None]
    w = np.clip((pa * seg[None]).sum(-1) / len2, 0.0, 1.0)
    near = a[None] + w[..., None] * seg[None]  # (M, G, 2)
    dist = np.linalg.norm(p[:, None, :] - near, axis=-1)
    dist = np.where(np.abs(along) > np.cos(np.pi / 4), dist, np.inf)
    j = np.argmin(dist, axis=1)
    rows = np.arange(len(p))
    d = _tangent(a, b, unit, j, w[rows, j]) * np.sign(along[rows, j])[:, None]  # (M, 2)
    n = np.stack([-d[:, 1], d[:, 0]], axis=-1)
    long = (disp * d[:, None, :]).sum(-1)  # (M, T)
    lat = (disp * n[:, None, :]).sum(-1)
    on = (dist[rows, j] < LANE_WIDTH_M) & (long >= -1e-9).all(axis=1)
    if not on.any():
        return xy, h, on
    idx = np.flatnonzero(on)
    off = ((p[idx] - near[idx, j[idx]]) * n[idx]).sum(-1)  # (K,)
    centre, normal = lane_paths(
        near[idx, j[idx]], d[idx], a, b, np.maximum.accumulate(np.maximum(long[idx], 0.0), axis=1)
    )
    xy[idx] = centre + (off[:, None] + lat[idx])[..., None] * normal
    lane_h = np.arctan2(-normal[..., 0], normal[..., 1])  # the direction is the normal's right
    rel = heading[idx] - np.arctan2(d[idx, 1], d[idx, 0])
    h[idx] = lane_h + rel[:, None]
    return xy, h, on


def brake_first_overlap(
    rollout_xy: np.ndarray,  # (R, A, T, 2) window frame, slot 0 = ego
    brake_xy: np.ndarray,  # (T, 2) the braking plan, same frame
    agent_feat: np.ndarray,  # (N, H, F)
    agent_valid: np.ndarray,  # (N, H) bool
    token_dt: float,
    cfg: CheckConfig | None = None,
    hist_dt: float = 0.1,
    forecast: OthersForecast | None = None,
    ignore: np.ndarray | None = None,
) -> int:
    """The braking plan's first overlap step in the worst case over the rollouts' predictions
    of the other modeled agents (the unmodeled ones as `forecast` has them, as for proposals)."""
    xy = np.array(rollout_xy, np.float64, copy=True)
    xy[:, 0] = brake_xy
    return int(
        first_overlap_step(
            xy, agent_feat, agent_valid, token_dt, cfg, hist_dt, forecast, ignore
        ).min()
    )


def safe_rollouts(
    first_overlap: np.ndarray, checked_steps: int, off_road: np.ndarray | None = None
) -> np.ndarray:
    """(R,) bool: the rollouts without an overlap that stay on the road; if none stays on the
    road, those without an overlap; if every rollout overlaps, the latest-overlapping ones."""
    free = first_overlap >= checked_steps
    if not free.any():
        return first_overlap == first_overlap.max()
    if off_road is not None and (free & ~off_road).any():
        return free & ~off_road
    return free
