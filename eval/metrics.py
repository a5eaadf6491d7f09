"""Episode metrics for closed-loop evaluation: a registry of functions of an `EpisodeLog`.

Every metric is a plain function `EpisodeLog -> float`, registered once under its name
(registering a name twice raises). `compute_metrics` runs them on one episode;
`aggregate_metrics` turns per-episode rows into the keys of `metrics.json`.

    @register_metric("lane_changes", aggregate="mean")
    def lane_changes(log: EpisodeLog) -> float: ...

    row = compute_metrics(log)               # {"collision": 0.0, "progress_m": 412.3, ...}
    summary = aggregate_metrics([row, ...])  # {"episodes": 2, "collision_rate": 0.0, ...}

Definitions (ego only; 0.1 s steps; "active" steps are the valid steps before the ego is
first flagged crashed, because afterwards highway-env brakes the wreck itself and its
kinematics are not the policy's):

- collision: the ego is flagged crashed at any step (highway-env's SAT check). Rate.
- offroad: the ego's centre is off every lane at any valid step (`on_road`). Rate.
- progress_m: distance travelled along the road: each step's displacement projected on the
  direction of the nearest lane-centre segment, summed (on highway-v0 this is the x
  displacement). Without centre lines: projected on the ego's initial heading. Where the
  road gives the ego a route (EpisodeLog.route_path; the roundabout's, to its north exit):
  the furthest point of the route the ego reaches within ROUTE_REACH_M of it, in metres along
  the route from where it started, so laps of a roundabout's ring past the exit add nothing
  (`path_progress`). Mean.
- mean_speed: mean logged ego speed over valid steps (m/s). Mean.
- hard_brake: any active step with acceleration (logged speed difference / dt) below
  HARD_BRAKE_MPS2 = -4 m/s^2 (about 0.4 g, the usual telematics hard-braking threshold;
  highway-env's IDM brakes down to -5 m/s^2 when it must, -6 when the action range clips). Rate.
- mean_abs_jerk: mean |d acc / dt| over active steps, acc from logged speed differences
  (m/s^3). Mean.
- kinematic_infeasibility: Waymax's test on the logged trajectory: |acceleration| >
  10.4 m/s^2 or |curvature| > 0.3 1/m at any active step, acceleration from the position-
  derived speed, curvature = heading change / distance travelled (steps shorter than
  0.1 m are skipped: curvature is undefined at a standstill). Rate.
- ttc_violation: any active step where the time to collision with the lead vehicle is below
  TTC_THRESHOLD_S = 1.5 s. Lead vehicle as `motionlm.lanes` defines it (the one definition
  the model's lead features use too): the agent with the smallest bumper gap ahead along the
  ego's lane and its successors on the map (off every lane: within 2 m of its heading line);
  TTC = bumper gap / closing speed along the ego heading (`motionlm.geometry`). Rate.
- policy_ms_per_replan: mean wall time of one policy call that produced a new plan. Mean.
- red_light: the ego crossed the stop point of its lane on red (log replay,
  `motionlm.sim.replay`; 0 without traffic signals, e.g. highway-env). Rate.
- log_divergence_m: mean distance to the logged ego position at the same step (log replay;
  NaN for highway-env). Mean.

Only the policy's steps count: steps >= scene.current_step (a replayed log's history before
it is the log's, not the policy's; highway-env's current_step -1 keeps every step). On a log
replay (EpisodeLog.route_xy set) progress_m is the distance along the logged ego route (the
arc length of the ego's projection on the logged path, last policy step minus first), and
collision / offroad come from the replay's own box-overlap and drivable-area tests.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from motionlm import lanes
from motionlm.scene import MAP_KINDS, Scene, wrap_angle

HARD_BRAKE_MPS2 = -4.0
TTC_THRESHOLD_S = 1.5
MAX_ACC_MPS2 = 10.4  # Waymax kinematic infeasibility thresholds
MAX_CURVATURE = 0.3  # 1/m
MIN_STEP_M = 0.1  # curvature is skipped on shorter steps


class MetricError(ValueError):
    """A metric is registered twice, unknown, or given an unusable episode log."""


@dataclass(frozen=True)
class EpisodeLog:
    """What one closed-loop episode produced; the input of every metric."""

    scene: Scene  # the whole episode (SceneRecorder.scene()), ego at scene.ego
    controls: np.ndarray  # (T, 2) float: ego [acc m/s^2, steer rad] applied after step t
    replan_ms: np.ndarray  # (R,) float: wall ms of each policy call that made a new plan
    policy_ms: np.ndarray  # (T,) float: wall ms of every policy call (replans included)
    policy: str = ""
    seed: int = 0
    wall_s: float = 0.0  # wall time of the whole episode
    plans: tuple[dict, ...] = field(default=(), repr=False)  # policy.last_plan per replan
    # Log replay (`motionlm.sim.replay`, ReplayEnv.episode_extras()); None for highway-env:
    route_xy: np.ndarray | None = field(default=None, repr=False)  # (T, 2) the logged ego
    route_valid: np.ndarray | None = field(default=None, repr=False)  # (T,) bool
    red_light: np.ndarray | None = field(default=None, repr=False)  # (T,) bool events
    source_scene: str = ""  # the replayed scene's id
    # A road that gives the ego a destination (highway-env's roundabout: `episode_extras()`):
    route_path: np.ndarray | None = field(default=None, repr=False)  # (P, 2) its route's centre

    @property
    def num_steps(self) -> int:
        return self.scene.tracks.num_steps


MetricFn = Callable[[EpisodeLog], float]


@dataclass(frozen=True)
class MetricSpec:
    name: str
    fn: MetricFn
    aggregate: Literal["rate", "mean"]  # rate: fraction of episodes where value > 0
    key: str  # the aggregated key in metrics.json


METRICS: dict[str, MetricSpec] = {}


def register_metric(
    name: str, aggregate: Literal["rate", "mean"] = "mean", key: str | None = None
) -> Callable[[MetricFn], MetricFn]:
    """Decorator: register `fn(log) -> float` as metric `name` (a second `name` raises)."""
    if aggregate not in ("rate", "mean"):
        raise MetricError(f"metric {name!r}: aggregate must be 'rate' or 'mean', got {aggregate!r}")

    def deco(fn: MetricFn) -> MetricFn:
        if name in METRICS:
            raise MetricError(f"metric {name!r} is already registered")
        k = key or (f"{name}_rate" if aggregate == "rate" else name)
        METRICS[name] = MetricSpec(name=name, fn=fn, aggregate=aggregate, key=k)
        return fn

    return deco


def compute_metrics(log: EpisodeLog, names: list[str] | None = None) -> dict[str, float]:
    """{metric name: value} for one episode, for all registered metrics or `names`."""
    names = list(METRICS) if names is None else names
    unknown = [n for n in names if n not in METRICS]
    if unknown:
        raise MetricError(f"unknown metric(s) {unknown}; registered: {sorted(METRICS)}")
    return {n: float(METRICS[n].fn(log)) for n in names}


def aggregate_metrics(rows: list[dict[str, Any]]) -> dict[str, float | int]:
    """Per-episode rows -> {"episodes": N, "<name>_rate" | "<name>": value, ...}.

    Rates are the fraction of episodes whose value is > 0; means ignore NaN (e.g. a policy
    that never replans has no policy_ms_per_replan).
    """
    out: dict[str, float | int] = {"episodes": len(rows)}
    for spec in METRICS.values():
        vals = np.array([r[spec.name] for r in rows if spec.name in r], np.float64)
        if vals.size == 0:
            continue
        if spec.aggregate == "rate":
            out[spec.key] = float(np.mean(vals > 0))
        else:
            finite = vals[np.isfinite(vals)]
            out[spec.key] = float(finite.mean()) if finite.size else math.nan
    return out


# ---------------------------------------------------------------- ego arrays


@dataclass(frozen=True)
class _Ego:
    xy: np.ndarray  # (T, 2) float64
    heading: np.ndarray  # (T,)
    speed: np.ndarray  # (T,)
    valid: np.ndarray  # (T,) bool
    active: np.ndarray  # (T,) bool: valid and not crashed yet
    dt: float


def policy_steps(log: EpisodeLog) -> np.ndarray:
    """(T,) bool: the steps the policy drove, >= scene.current_step (every step for
    highway-env, whose current_step is -1; a replayed log's history before it is not
    scored)."""
    T = log.scene.tracks.num_steps
    return np.arange(T) >= max(int(log.scene.current_step), 0)


def _ego(log: EpisodeLog) -> _Ego:
    s = log.scene
    tr, e = s.tracks, s.ego
    valid = tr.valid[e].astype(bool) & policy_steps(log)
    return _Ego(
        xy=tr.xy[e].astype(np.float64),
        heading=tr.heading[e].astype(np.float64),
        speed=tr.speed[e].astype(np.float64),
        valid=valid,
        active=valid & ~np.maximum.accumulate(tr.crashed[e] & valid),
        dt=float(s.dt),
    )


def ego_acceleration(log: EpisodeLog) -> tuple[np.ndarray, np.ndarray]:
    """(T-1,) acceleration from logged speed differences and its (T-1,) active mask."""
    g = _ego(log)
    return np.diff(g.speed) / g.dt, g.active[1:] & g.active[:-1]


def ego_jerk(log: EpisodeLog) -> tuple[np.ndarray, np.ndarray]:
    """(T-2,) jerk from logged speed (second differences) and its (T-2,) active mask."""
    acc, ok = ego_acceleration(log)
    return np.diff(acc) / log.scene.dt, ok[1:] & ok[:-1]


def lead_ttc(log: EpisodeLog) -> np.ndarray:
    """(T,) time to collision with the lead vehicle in the ego's lane (`motionlm.lanes`: the
    nearest agent ahead along the ego's lane, as the model sees it); inf where none closes."""
    s = log.scene
    g = _ego(log)
    steps = np.flatnonzero(g.valid & s.tracks.valid[s.ego])
    return lanes.scene_lead(s, s.ego, steps)["ttc"]


# ---------------------------------------------------------------- registered metrics


@register_metric("collision", aggregate="rate")
def collision(log: EpisodeLog) -> float:
    tr, e = log.scene.tracks, log.scene.ego
    return float(np.any(tr.crashed[e] & tr.valid[e] & policy_steps(log)))


@register_metric("offroad", aggregate="rate")
def offroad(log: EpisodeLog) -> float:
    tr, e = log.scene.tracks, log.scene.ego
    return float(np.any(~tr.on_road[e] & tr.valid[e] & policy_steps(log)))


@register_metric("failure", aggregate="rate")
def failure(log: EpisodeLog) -> float:
    """The episode crashed or left the road at some step: failure_rate = 1 - the share of
    clean episodes (the two rates alone hide a policy that trades one for the other)."""
    return max(collision(log), offroad(log))


@register_metric("progress_m")
def progress_m(log: EpisodeLog) -> float:
    g = _ego(log)
    if log.route_xy is not None:
        return route_progress(log)
    if log.route_path is not None:
        return path_progress(log)
    ok = g.valid[1:] & g.valid[:-1]
    disp = np.diff(g.xy, axis=0)[ok]  # (S, 2)
    if disp.size == 0:
        return 0.0
    start = g.xy[:-1][ok]  # (S, 2)
    road = log.scene.road
    centre = road.kind == MAP_KINDS.index("centre")
    a, b = road.points[centre, :-1].astype(np.float64), road.points[centre, 1:].astype(np.float64)
    seg_ok = road.valid[centre, :-1] & road.valid[centre, 1:]
    a, b = a[seg_ok], b[seg_ok]  # (G, 2) lane-centre segments
    seg = b - a
    seg_len = np.linalg.norm(seg, axis=-1)
    keep = seg_len > 1e-6
    a, seg, seg_len = a[keep], seg[keep], seg_len[keep]
    if len(a) == 0:
        h0 = g.heading[np.argmax(g.valid)]
        return float(disp @ np.array([math.cos(h0), math.sin(h0)]))
    u = seg / seg_len[:, None]  # (G, 2)
    rel = start[:, None] - a[None]  # (S, G, 2)
    s = np.clip((rel * u[None]).sum(-1), 0.0, seg_len[None])  # (S, G)
    dist = np.linalg.norm(rel - s[..., None] * u[None], axis=-1)
    nearest = np.argmin(dist, axis=1)  # (S,)
    return float((disp * u[nearest]).sum())


@register_metric("mean_speed")
def mean_speed(log: EpisodeLog) -> float:
    g = _ego(log)
    return float(g.speed[g.valid].mean()) if g.valid.any() else 0.0


@register_metric("hard_brake", aggregate="rate")
def hard_brake(log: EpisodeLog) -> float:
    acc, ok = ego_acceleration(log)
    return float(np.any(ok & (acc < HARD_BRAKE_MPS2)))


@register_metric("mean_abs_jerk")
def mean_abs_jerk(log: EpisodeLog) -> float:
    jerk, ok = ego_jerk(log)
    return float(np.abs(jerk[ok]).mean()) if ok.any() else 0.0


@register_metric("kinematic_infeasibility", aggregate="rate")
def kinematic_infeasibility(log: EpisodeLog) -> float:
    g = _ego(log)
    step = np.linalg.norm(np.diff(g.xy, axis=0), axis=-1)  # (T-1,) metres per step
    ok = g.active[1:] & g.active[:-1]
    speed = step / g.dt  # position-derived speed over step t -> t+1
    acc = np.diff(speed) / g.dt  # (T-2,)
    acc_bad = ok[1:] & ok[:-1] & (np.abs(acc) > MAX_ACC_MPS2)
    dh = wrap_angle(np.diff(g.heading))  # (T-1,)
    moving = ok & (step > MIN_STEP_M)
    curv = np.abs(dh[moving]) / step[moving]
    return float(acc_bad.any() or np.any(curv > MAX_CURVATURE))


@register_metric("ttc_violation", aggregate="rate")
def ttc_violation(log: EpisodeLog) -> float:
    g = _ego(log)
    return float(np.any(g.active & (lead_ttc(log) < TTC_THRESHOLD_S)))


@register_metric("red_light", aggregate="rate")
def red_light(log: EpisodeLog) -> float:
    """The ego crossed a stop point on red (log replay's event; 0 without signals)."""
    if log.red_light is None:
        return 0.0
    r = np.asarray(log.red_light, bool)
    return float(np.any(r & policy_steps(log)[: len(r)]))


@register_metric("log_divergence_m")
def log_divergence_m(log: EpisodeLog) -> float:
    """Mean distance (m) between the ego and its logged position at the same step, over the
    policy's steps where both are valid (Waymax's log divergence). NaN without a log."""
    if log.route_xy is None:
        return math.nan
    g = _ego(log)
    rv = np.asarray(log.route_valid, bool)
    n = min(len(rv), len(g.valid))
    ok = g.valid[:n] & rv[:n]
    if not ok.any():
        return math.nan
    return float(np.linalg.norm(g.xy[:n][ok] - np.asarray(log.route_xy)[:n][ok], axis=-1).mean())


def _along_path(path: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Each of `points` (S, 2) projected on the polyline `path` (P, 2): (arc length along
    the path at the nearest point (S,), distance to it (S,)); None for a path without a
    segment longer than 1 um."""
    path = np.asarray(path, np.float64)
    seg = np.diff(path, axis=0)  # (G, 2)
    seg_len = np.linalg.norm(seg, axis=-1)
    keep = seg_len > 1e-6
    if not keep.any():
        return None
    a, seg, seg_len = path[:-1][keep], seg[keep], seg_len[keep]
    s0 = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])
    rel = np.asarray(points, np.float64)[:, None] - a[None]  # (S, G, 2)
    t = np.clip((rel * seg[None]).sum(-1) / seg_len**2, 0.0, 1.0)  # (S, G)
    d = np.linalg.norm(rel - t[..., None] * seg[None], axis=-1)
    k = np.argmin(d, axis=1)  # (S,) nearest segment of each point
    rows = np.arange(len(k))
    return s0[k] + t[rows, k] * seg_len[k], d[rows, k]


def route_progress(log: EpisodeLog) -> float:
    """Metres along the logged ego route (log replay's progress_m): the arc length of the
    ego's last valid position projected on the logged path from current_step on, minus that
    of its first policy step. 0 when the log does not move."""
    g = _ego(log)
    rv = np.asarray(log.route_valid, bool) & policy_steps(log)[: len(log.route_valid)]
    route = np.asarray(log.route_xy, np.float64)[rv]
    steps = np.flatnonzero(g.valid)
    if len(route) < 2 or steps.size == 0:
        return 0.0
    along = _along_path(route, g.xy[[steps[0], steps[-1]]])
    return 0.0 if along is None else float(along[0][1] - along[0][0])


ROUTE_REACH_M = 6.0  # 1.5 lane widths: a two-lane ring's route is on one lane, the ego on either


def path_progress(log: EpisodeLog) -> float:
    """Metres along EpisodeLog.route_path: the largest arc length, at the ego's nearest point
    of the path, over the valid steps where the ego is within ROUTE_REACH_M of it, minus that
    of its first valid step (0 if it never comes near the path)."""
    g = _ego(log)
    steps = np.flatnonzero(g.valid & policy_steps(log))
    if len(log.route_path) < 2 or steps.size == 0:
        return 0.0
    along = _along_path(log.route_path, g.xy[steps])
    if along is None:
        return 0.0
    arc, dist = along
    near = dist <= ROUTE_REACH_M
    return float(arc[near].max() - arc[0]) if near.any() else 0.0


@register_metric("policy_ms_per_replan")
def policy_ms_per_replan(log: EpisodeLog) -> float:
    r = np.asarray(log.replan_ms, np.float64)
    return float(r.mean()) if r.size else math.nan


def metric_series(log: EpisodeLog) -> dict[str, np.ndarray]:
    """(T,) per-step series for plots and rerun: speed, acceleration, jerk, lead TTC (capped
    at 10 s), progress along x. NaN where undefined."""
    g = _ego(log)
    T = len(g.speed)
    acc, ok = ego_acceleration(log)
    jerk, jok = ego_jerk(log)
    acc_s = np.full(T, np.nan)
    acc_s[1:] = np.where(ok, acc, np.nan)
    jerk_s = np.full(T, np.nan)
    jerk_s[2:] = np.where(jok, jerk, np.nan)
    ttc = np.minimum(lead_ttc(log), 10.0)
    pms = np.full(T, np.nan)
    n = min(T, len(log.policy_ms))
    pms[:n] = np.asarray(log.policy_ms, np.float64)[:n]
    return {
        "speed": np.where(g.valid, g.speed, np.nan),
        "acceleration": acc_s,
        "jerk": jerk_s,
        "lead_ttc": np.where(g.valid, ttc, np.nan),
        "policy_ms": pms,
    }
