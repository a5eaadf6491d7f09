"""Sim-agent realism metrics in the spirit of WOSAC (the Waymo Sim Agents challenge), local.

    sim = simulate_agents(pre, scene)                 # motionlm.agent.sim_agents
    res = scene_realism(scene, sim)                   # {"metametric": ..., "likelihood": {...}}

Per scored object, features of the logged trajectory and of each of the R rollouts:
kinematic (linear speed, linear acceleration, angular speed, angular acceleration: finite
differences at 10 Hz, the two logged steps before the first simulated one prepended, as the
official metric prepends the history), interactive (signed distance to the nearest object's
box, negative when boxes overlap; collision = that distance < 0; time to collision with the
object ahead) and map-based (signed distance of the box's most off-road corner to the road
edge, positive outside; off-road = that distance > 0).

Scoring: per object and feature, a histogram of the rollouts' values (all R x S steps pooled:
WOSAC's `independent_timesteps`), with the 2024 challenge's bins and ranges and additive
smoothing 0.1 (`WOSAC_2024`); the logged value of every step gets the log-probability of its
bin. Per feature, likelihood = exp(mean log-probability over the scored objects' valid steps)
(speed steps need the log valid at t and t-1, accelerations at t, t-1, t-2, as officially).
Collision and off-road are per object: "did it ever happen over the log's valid steps" in
the log, scored under a two-bin (Bernoulli) histogram of the R rollouts' indicators, then
exp(mean over objects). Meta-metric = sum of weight x likelihood with the 2024 weights
(0.05 per kinematic feature, 0.1 nearest-object distance, 0.25 collision, 0.1 time to
collision, 0.1 road-edge distance, 0.25 off-road; they sum to 1).

Differences from the official metric (waymo-open-dataset's sim_agents_metrics; the package
needs TensorFlow and is not installed here, so these numbers are not comparable with the
leaderboard):
- no z: speeds, accelerations and box distances are 2D (the official ones use 3D centres and
  upright 3D boxes; our Scene stores no elevation);
- boxes: each object's logged length and width at current_step, held (as officially), but the
  nearest-object distance is our exact 2D rectangle distance (penetration depth by the
  separating-axis overlap when boxes intersect), not the official polygon routine;
- time to collision: ours: the nearest object ahead whose centre is within half the summed
  widths laterally and whose heading is within 90 degrees, gap = longitudinal distance minus
  the half lengths, closing speed along the object's heading from finite-difference
  velocities, capped at 5 s (the histogram's top) when nothing closes; the official routine
  selects and measures the object ahead differently;
- road edge: the scene's "road_edge" polylines as our readers resample them (5 m spacing,
  10-point pieces; AV2: drivable-area boundaries), the sign from the nearest segment's side
  only (the official routine also resolves the sign at polyline vertices by convexity);
  scenes without road edges (highway-env) use "boundary_solid" lines;
- which objects: the SDC and the agents to predict (ROLE_SDC | ROLE_PREDICT: WOMD
  tracks_to_predict, AV2 scored tracks) valid at current_step, as the official
  `get_evaluation_sim_agent_ids`; every simulated object where the log marks none;
  interactions are measured against every simulated object;
- horizon: the rollouts' S steps (AV2 logs 60 after current_step, WOMD 80), and any number
  of rollouts R (WOSAC requires 32).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from motionlm.agent.sim_agents import SimRollouts, objects_to_score
from motionlm.eval.motion_metrics import box_corners
from motionlm.scene import MAP_KINDS, Scene, wrap_angle

MAX_TTC_S = 5.0
FAR = 1e3  # metres: "no object / no edge" (clipped into the histogram's top bin)


class RealismError(ValueError):
    """Rollouts and scene do not fit together (the message names the scene and the field)."""


@dataclass(frozen=True)
class FeatureSpec:
    """One feature's estimator: a histogram over [min_val, max_val] with num_bins bins (values
    outside are clipped into the end bins) or a Bernoulli (two bins), and its weight."""

    min_val: float
    max_val: float
    num_bins: int
    weight: float
    pseudocount: float = 0.1
    bernoulli: bool = False


# The 2024 challenge configuration (challenge_2024_config.textproto), our field names.
WOSAC_2024: dict[str, FeatureSpec] = {
    "linear_speed": FeatureSpec(0.0, 25.0, 10, 0.05),
    "linear_acceleration": FeatureSpec(-12.0, 12.0, 11, 0.05),
    "angular_speed": FeatureSpec(-0.628, 0.628, 11, 0.05),
    "angular_acceleration": FeatureSpec(-3.14, 3.14, 11, 0.05),
    "distance_to_nearest_object": FeatureSpec(-5.0, 40.0, 10, 0.1),
    "collision_indication": FeatureSpec(-0.5, 1.5, 2, 0.25, bernoulli=True),
    "time_to_collision": FeatureSpec(0.0, 5.0, 10, 0.1),
    "distance_to_road_edge": FeatureSpec(-20.0, 40.0, 10, 0.1),
    "offroad_indication": FeatureSpec(-0.5, 1.5, 2, 0.25, bernoulli=True),
}
FEATURES: tuple[str, ...] = tuple(WOSAC_2024)
TIME_SERIES: tuple[str, ...] = tuple(k for k, v in WOSAC_2024.items() if not v.bernoulli)


# ----------------------------------------------------------------------------- estimators


def histogram_log_likelihood(
    log_values: np.ndarray, sim_values: np.ndarray, spec: FeatureSpec
) -> np.ndarray:
    """(B, L) log-probabilities of each log value's bin under the smoothed histogram of the B
    rows of sim_values (B, M). NaN sim values are left out; a NaN log value gives NaN."""
    log_values = np.asarray(log_values, np.float64)
    sim_values = np.asarray(sim_values, np.float64)
    edges = np.linspace(spec.min_val, spec.max_val, spec.num_bins + 1)

    def bins(v: np.ndarray) -> np.ndarray:
        c = np.clip(v, spec.min_val, spec.max_val)
        return np.clip(np.searchsorted(edges, c, side="right") - 1, 0, spec.num_bins - 1)

    B = sim_values.shape[0]
    counts = np.zeros((B, spec.num_bins))
    ok = np.isfinite(sim_values)
    rows = np.broadcast_to(np.arange(B)[:, None], sim_values.shape)
    np.add.at(counts, (rows[ok], bins(np.where(ok, sim_values, 0.0))[ok]), 1.0)
    counts += spec.pseudocount
    logp = np.log(counts / counts.sum(axis=1, keepdims=True))  # (B, bins)
    ll = np.take_along_axis(logp, bins(np.nan_to_num(log_values)), axis=1)
    return np.asarray(np.where(np.isfinite(log_values), ll, np.nan))


# ------------------------------------------------------------------------------- features


def kinematic_features(x, y, heading, dt: float) -> dict[str, np.ndarray]:
    """Linear / angular speed and acceleration (..., T) by finite differences along the last
    axis; the first step (speeds) or two (accelerations) are NaN."""
    x, y, h = (np.asarray(a, np.float64) for a in (x, y, heading))
    nan = np.full((*x.shape[:-1], 1), np.nan)
    v = np.concatenate([nan, np.hypot(np.diff(x), np.diff(y)) / dt], -1)
    w = np.concatenate([nan, wrap_angle(np.diff(h)) / dt], -1)
    return {
        "linear_speed": v,
        "linear_acceleration": np.concatenate([nan, np.diff(v) / dt], -1),
        "angular_speed": w,
        "angular_acceleration": np.concatenate([nan, np.diff(w) / dt], -1),
    }


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def box_signed_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(...) signed distance between rectangles a, b (..., 4, 2 corners in order; broadcast):
    the gap between them when apart, minus the penetration depth (the smallest overlap of
    their projections on the four edge normals) when they intersect."""
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    a_next, b_next = np.roll(a, -1, axis=-2), np.roll(b, -1, axis=-2)
    # Corners of one against edges of the other: (..., 4 corners, 4 edges).
    d1 = _point_segment_distance(a[..., :, None, :], b[..., None, :, :], b_next[..., None, :, :])
    d2 = _point_segment_distance(b[..., :, None, :], a[..., None, :, :], a_next[..., None, :, :])
    gap = np.minimum(d1.min(axis=(-1, -2)), d2.min(axis=(-1, -2)))
    edges = np.concatenate(
        [a_next[..., :2, :] - a[..., :2, :], b_next[..., :2, :] - b[..., :2, :]], -2
    )
    axes = edges / np.maximum(np.linalg.norm(edges, axis=-1, keepdims=True), 1e-12)  # (..., 4, 2)
    pa = np.einsum("...kd,...cd->...kc", axes, a)  # (..., 4 axes, 4 corners)
    pb = np.einsum("...kd,...cd->...kc", axes, b)
    overlap = np.minimum(pa.max(-1), pb.max(-1)) - np.maximum(pa.min(-1), pb.min(-1))
    depth = overlap.min(-1)
    return np.where(depth > 0, -depth, gap)


def interaction_features(
    x: np.ndarray,  # (N, T)
    y: np.ndarray,
    heading: np.ndarray,
    valid: np.ndarray,  # (N, T) bool
    length: np.ndarray,  # (N,)
    width: np.ndarray,
    scored: np.ndarray,  # (E,) indices into N
    dt: float,
) -> dict[str, np.ndarray]:
    """Distance to the nearest object (E, T), collision per step (E, T), time to collision
    (E, T) of the scored objects against every other valid object (see module docstring)."""
    N, T = x.shape
    xy = np.stack([x, y], -1).astype(np.float64)
    corners = box_corners(xy, heading, length[:, None], width[:, None])  # (N, T, 4, 2)
    E = len(scored)
    dist = np.full((E, T), FAR)
    for i, e in enumerate(scored):
        others = np.array([j for j in range(N) if j != e], np.int64)
        if len(others) == 0:
            continue
        # Only pairs whose circumscribed circles come within the histogram's range matter.
        centre = np.linalg.norm(xy[others] - xy[e][None], axis=-1)  # (O, T)
        rad = 0.5 * np.hypot(length, width)
        near = valid[others] & valid[e][None] & (centre - rad[others, None] - rad[e] < 45.0)
        if near.any():
            oi, ti = np.nonzero(near)
            d = box_signed_distance(corners[e, ti], corners[others[oi], ti])
            best = np.full((len(others), T), FAR)
            best[oi, ti] = d
            dist[i] = best.min(axis=0)
    dist = np.where(valid[scored], dist, np.nan)

    vel = np.concatenate([np.zeros((N, 1, 2)), np.diff(xy, axis=1) / dt], axis=1)
    vel[:, 0] = vel[:, 1] if T > 1 else 0.0
    ttc = np.full((E, T), MAX_TTC_S)
    for i, e in enumerate(scored):
        c, s = np.cos(heading[e]), np.sin(heading[e])  # (T,)
        rel = xy - xy[e][None]  # (N, T, 2)
        lon = c * rel[..., 0] + s * rel[..., 1]
        lat = -s * rel[..., 0] + c * rel[..., 1]
        same_way = np.abs(wrap_angle(heading - heading[e][None])) < np.pi / 2
        ahead = valid & valid[e][None] & (lon > 0) & same_way
        ahead &= np.abs(lat) < 0.5 * (width[:, None] + width[e])
        ahead[e] = False
        gap = lon - 0.5 * (length[:, None] + length[e])
        gap = np.where(ahead, gap, np.inf)
        j = gap.argmin(axis=0)  # (T,) the nearest object ahead
        t = np.arange(T)
        g = gap[j, t]
        v_me = c * vel[e, :, 0] + s * vel[e, :, 1]
        v_it = c * vel[j, t, 0] + s * vel[j, t, 1]
        closing = v_me - v_it
        has = np.isfinite(g)
        val = np.where(g <= 0, 0.0, g / np.where(closing > 0, closing, 1.0))
        ttc[i] = np.where(has & (closing > 0), np.minimum(val, MAX_TTC_S), MAX_TTC_S)
        ttc[i] = np.where(has & (g <= 0), 0.0, ttc[i])
    ttc = np.where(valid[scored], ttc, np.nan)
    return {
        "distance_to_nearest_object": dist,
        "collision": np.nan_to_num(dist, nan=FAR) < 0,
        "time_to_collision": ttc,
    }


def road_edge_segments(scene: Scene) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """The scene's road edges: (K, 2) segment starts and ends, and the closed rings among
    them ((P_i, 2) each: drivable-area outlines, AV2). Maps without road edges use their
    boundary_solid lines."""
    road = scene.road
    sel = road.kind == MAP_KINDS.index("road_edge")
    if not sel.any():
        sel = road.kind == MAP_KINDS.index("boundary_solid")
    pts, ok = road.points[sel].astype(np.float64), road.valid[sel]
    fid = road.feature_id[sel]
    seg_ok = ok[:, 1:] & ok[:, :-1]
    rings = []
    for f in np.unique(fid[fid >= 0]):
        ring = np.concatenate([pts[r][ok[r]] for r in np.flatnonzero(fid == f)])
        if len(ring) >= 4 and np.linalg.norm(ring[0] - ring[-1]) <= 1.0:
            rings.append(ring)
    return pts[:, :-1][seg_ok], pts[:, 1:][seg_ok], rings


def inside_rings(p: np.ndarray, rings: list[np.ndarray]) -> np.ndarray:
    """(P,) bool: is each point (P, 2) inside at least one ring (even-odd rule)?"""
    out = np.zeros(len(p), bool)
    for ring in rings:
        a, b = ring[:-1], ring[1:]
        y, x = p[:, None, 1], p[:, None, 0]
        crosses = (a[None, :, 1] > y) != (b[None, :, 1] > y)
        t = (y - a[None, :, 1]) / np.where(crosses, b[None, :, 1] - a[None, :, 1], 1.0)
        xc = a[None, :, 0] + t * (b[None, :, 0] - a[None, :, 0])
        out |= (crosses & (x < xc)).sum(axis=1) % 2 == 1
    return out


def road_edge_distance(
    corners: np.ndarray,  # (..., 4, 2)
    seg_a: np.ndarray,  # (K, 2)
    seg_b: np.ndarray,
    rings: list[np.ndarray] | None = None,
) -> np.ndarray:
    """(...) signed distance of the most off-road corner to the nearest road-edge segment,
    positive off the road. The sign: inside / outside the drivable-area rings where the map's
    edges are all closed rings (AV2: adjacent areas share borders, so a segment's side says
    nothing there), else the nearest segment's side (right = off the road: WOMD draws its
    edges with the road on their left). -FAR where there are no edges."""
    shape = corners.shape[:-2]
    if len(seg_a) == 0:
        return np.full(shape, -FAR)
    p = corners.reshape(-1, 2).astype(np.float64)
    out = np.empty(len(p))
    for lo in range(0, len(p), 512):  # (chunk, K) distances at a time
        q = p[lo : lo + 512, None]
        d = _point_segment_distance(q, seg_a[None], seg_b[None])
        k = d.argmin(axis=1)
        ab = seg_b[k] - seg_a[k]
        ap = q[:, 0] - seg_a[k]
        cross = ap[:, 0] * ab[:, 1] - ap[:, 1] * ab[:, 0]  # > 0: right of the segment
        out[lo : lo + 512] = np.where(cross > 0, 1.0, -1.0) * d[np.arange(len(k)), k]
    if rings:
        out = np.where(inside_rings(p, rings), -1.0, 1.0) * np.abs(out)
    return out.reshape((*shape, 4)).max(-1)


# ---------------------------------------------------------------------------- scoring


def _trajectories(scene: Scene, sim: SimRollouts, idx: np.ndarray) -> dict[str, np.ndarray]:
    """(K = 1 + R, N, 2 + S) x, y, heading, valid: the log, then the rollouts, each with the
    two logged steps before the first simulated one prepended."""
    tr, cs, S, R = scene.tracks, sim.current_step, sim.num_steps, sim.num_rollouts
    hist = np.arange(cs - 1, cs + 1)
    fut = np.arange(cs + 1, cs + 1 + S)
    hs = np.clip(hist, 0, None)
    fs = np.clip(fut, 0, tr.num_steps - 1)
    h_ok = tr.valid[idx][:, hs] & (hist >= 0)
    log_xy = tr.xy[idx][:, np.concatenate([hs, fs])].astype(np.float64)
    log_h = tr.heading[idx][:, np.concatenate([hs, fs])].astype(np.float64)
    log_v = np.concatenate([h_ok, tr.valid[idx][:, fs] & (fut < tr.num_steps)], axis=1)
    hx = np.repeat(log_xy[None, :, :2], R, 0)
    hh = np.repeat(log_h[None, :, :2], R, 0)
    return {
        "x": np.concatenate([log_xy[None, ..., 0], np.concatenate([hx[..., 0], sim.x], 2)]),
        "y": np.concatenate([log_xy[None, ..., 1], np.concatenate([hx[..., 1], sim.y], 2)]),
        "heading": np.concatenate([log_h[None], np.concatenate([hh, sim.heading], 2)]),
        # Rollouts: their own validity (a model's: the whole horizon, as WOSAC assumes; the
        # log baseline's: the log's), history as logged.
        "valid": np.concatenate(
            [log_v[None], np.concatenate([np.repeat(h_ok[None], R, 0), sim.valid], 2)]
        ),
    }


def scene_features(scene: Scene, sim: SimRollouts, scored_only: bool = True) -> dict[str, Any]:
    """Per-sample features of the scored objects: {name: (1 + R, E, S)} (sample 0 = the log),
    plus "log_valid" (E, S), "object_id" (E,)."""
    tr = scene.tracks
    if sim.scenario_id != str(scene.scene_id):
        raise RealismError(
            f"rollouts of scenario {sim.scenario_id!r} do not belong to scene {scene.scene_id!r}"
        )
    if sim.current_step != scene.current_step:
        raise RealismError(
            f"scene {scene.scene_id!r}: rollouts start after step {sim.current_step}, the "
            f"scene's current_step is {scene.current_step}"
        )
    where = {int(t): i for i, t in enumerate(tr.track_id)}
    missing = [int(o) for o in sim.object_id if int(o) not in where]
    if missing:
        raise RealismError(f"scene {scene.scene_id!r}: object_id {missing[0]} is not in the log")
    idx = np.array([where[int(o)] for o in sim.object_id], np.int64)
    want = objects_to_score(scene, idx) if scored_only else idx
    pos = {int(a): i for i, a in enumerate(idx)}
    scored = np.array([pos[int(a)] for a in want], np.int64)
    traj = _trajectories(scene, sim, idx)
    K = traj["x"].shape[0]
    length = tr.length[idx].astype(np.float64)
    width = tr.width[idx].astype(np.float64)
    seg_a, seg_b, rings = road_edge_segments(scene)
    n_edges = int(np.sum(scene.road.kind == MAP_KINDS.index("road_edge")))
    area_rings = rings if rings and _all_closed(scene, rings, n_edges) else None
    out: dict[str, list[np.ndarray]] = {name: [] for name in (*FEATURES, "collision", "offroad")}
    for k in range(K):
        x, y, h, v = traj["x"][k], traj["y"][k], traj["heading"][k], traj["valid"][k]
        kin = kinematic_features(x[scored], y[scored], h[scored], sim.dt)
        for name, val in kin.items():
            out[name].append(val[:, 2:])
        inter = interaction_features(x, y, h, v, length, width, scored, sim.dt)
        out["distance_to_nearest_object"].append(inter["distance_to_nearest_object"][:, 2:])
        out["time_to_collision"].append(inter["time_to_collision"][:, 2:])
        out["collision"].append(inter["collision"][:, 2:])
        xy = np.stack([x[scored], y[scored]], -1)
        corners = box_corners(xy, h[scored], length[scored, None], width[scored, None])
        edge = road_edge_distance(corners[:, 2:], seg_a, seg_b, area_rings)
        out["distance_to_road_edge"].append(np.where(v[scored, 2:], edge, np.nan))
        out["offroad"].append(np.nan_to_num(edge, nan=-FAR) > 0)
    res = {k: np.stack(v) for k, v in out.items() if v}
    res["log_valid"] = traj["valid"][0][scored, 2:]
    res["object_id"] = np.asarray(sim.object_id)[scored]
    res["scene_index"] = idx[scored]
    return res


def _all_closed(scene: Scene, rings: list[np.ndarray], n_edges: int) -> bool:
    """Are all the scene's road-edge features closed rings?"""
    road = scene.road
    fid = road.feature_id[road.kind == MAP_KINDS.index("road_edge")]
    return n_edges > 0 and bool(np.all(fid >= 0)) and len(np.unique(fid)) == len(rings)


def _step_mask(valid: np.ndarray, lag: int) -> np.ndarray:
    """Valid at t and the `lag` steps before it, within the scored horizon (the first `lag`
    steps are never scored, as officially)."""
    m = valid.copy()
    for _ in range(lag):
        m = np.concatenate([np.zeros_like(m[:, :1]), m[:, 1:] & m[:, :-1]], axis=1)
    return m


def scene_realism(
    scene: Scene,
    sim: SimRollouts,
    config: dict[str, FeatureSpec] | None = None,
    scored_only: bool = True,
) -> dict[str, Any]:
    """Likelihood of the log under the rollouts, per feature, and the meta-metric (see module
    docstring). Returns {"scenario_id", "metametric", "likelihood": {feature: float},
    "num_objects", "num_rollouts", "num_steps", "ade", "min_ade"}."""
    config = WOSAC_2024 if config is None else config
    feats = scene_features(scene, sim, scored_only)
    valid = feats["log_valid"]  # (E, S)
    lags = {
        "linear_speed": 1,
        "angular_speed": 1,
        "linear_acceleration": 2,
        "angular_acceleration": 2,
    }
    lik: dict[str, float] = {}
    for name in TIME_SERIES:
        vals = feats[name]  # (1 + R, E, S)
        log, sims = vals[0], vals[1:]
        E = log.shape[0]
        pooled = np.transpose(sims, (1, 0, 2)).reshape(E, -1)
        ll = histogram_log_likelihood(log, pooled, config[name])
        mask = _step_mask(valid, lags.get(name, 0)) & np.isfinite(ll)
        lik[name] = float(np.exp(ll[mask].mean())) if mask.any() else float("nan")
    for name, key in (("collision_indication", "collision"), ("offroad_indication", "offroad")):
        ind = np.asarray(
            np.where(valid[None], feats[key], False).any(axis=2), np.float64
        )  # (1+R, E)
        ll = histogram_log_likelihood(ind[0][:, None], ind[1:].T, config[name])[:, 0]
        lik[name] = float(np.exp(ll.mean())) if len(ll) else float("nan")
    meta = float(sum(config[n].weight * lik[n] for n in FEATURES))
    # Displacement to the log (reported, not scored), 2D, over the log's valid steps.
    tr = scene.tracks
    idx = feats["scene_index"]
    cs, S = sim.current_step, sim.num_steps
    fut = np.clip(np.arange(cs + 1, cs + 1 + S), 0, tr.num_steps - 1)
    where = {int(t): i for i, t in enumerate(sim.object_id)}
    cols = np.array([where[int(o)] for o in feats["object_id"]])
    d = np.hypot(sim.x[:, cols] - tr.xy[idx][:, fut, 0], sim.y[:, cols] - tr.xy[idx][:, fut, 1])
    per = np.where(valid[None], d, 0).sum(-1) / np.maximum(valid.sum(-1), 1)  # (R, E)
    return {
        "scenario_id": sim.scenario_id,
        "metametric": meta,
        "likelihood": lik,
        "num_objects": len(idx),
        "num_rollouts": sim.num_rollouts,
        "num_steps": S,
        "ade": float(per.mean()),
        "min_ade": float(per.mean(axis=1).min()),
    }


def config_json(config: dict[str, FeatureSpec] | None = None) -> dict[str, Any]:
    """The estimator configuration as JSON-ready dicts (written beside the results)."""
    return {k: asdict(v) for k, v in (WOSAC_2024 if config is None else config).items()}


def mean_realism(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean over scenes of the meta-metric, each likelihood, ADE and minADE (as WOSAC
    averages its per-scenario metrics)."""
    if not rows:
        return {}
    out: dict[str, Any] = {"num_scenes": len(rows)}
    for key in ("metametric", "ade", "min_ade"):
        out[key] = float(np.nanmean([r[key] for r in rows]))
    out["likelihood"] = {n: float(np.nanmean([r["likelihood"][n] for r in rows])) for n in FEATURES}
    return out
