"""Scene -> model inputs: one `Window` per (scene, current step t0, centre agent).

This is the single place where a scene becomes what the model sees, used by training
(windows from logged scenes), closed-loop evaluation (a live scene of recent history) and the
exported runtime. Only numpy here, so the runtime needs neither torch nor highway-env.

Frame choice: everything is expressed in the *centre agent's* frame at t0 (origin at its
position, x along its heading). The centre agent is the ego in closed loop and any actor in
pre-training. One shared frame per scene (rather than one per modeled agent, as MotionLM's
encoder does) lets the joint decoder compare agents directly and costs one encoder pass per
scene instead of A; the tokenizer still encodes each agent's motion in its own frame.

Shapes: N context agents (the first A are the modeled, jointly decoded agents, slot 0 is the
centre agent), H = history_steps + 1 (the current step last), M polylines, P points,
T = future_tokens.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from motionlm.scene import AGENT_TYPES, DRIVER_LABELS, GOOD_DRIVERS, MAP_KINDS, Scene, wrap_angle

BASE_AGENT_FEATURES = 8  # x, y, cos h, sin h, vx, vy, length, width
MAP_KIND_ENCODINGS: tuple[str, ...] = ("one_hot", "v1", "all")
START_DELTAS: tuple[str, ...] = ("past", "velocity")
HIGHWAY_KINDS: tuple[str, ...] = MAP_KINDS[:3]  # centre, boundary_solid, boundary_striped


def map_kind_columns(encoding: str) -> tuple[str, ...]:
    """The map kinds that get a one-hot column under a `FeatureConfig.map_kinds` encoding:
    "one_hot" / "v1" the three highway-env kinds (a road edge is drawn as a solid line, the
    kinds real maps add are not seen), "all" every kind of `motionlm.scene.MAP_KINDS`."""
    return MAP_KINDS if encoding == "all" else HIGHWAY_KINDS


def map_feature_width(encoding: str) -> int:
    """Per-point map feature width: x, y, dir_x, dir_y, kind one-hot, speed_limit / 30."""
    return 4 + len(map_kind_columns(encoding)) + 1


MIN_MAP_POINTS = 3  # windows hold at least this many points per polyline (invalid padding):
# the exported encoder's lane graph (motionlm.lanes) is traced for P >= 3 segments' worth


def agent_feature_width(agent_types: bool) -> int:
    """Per-step agent feature width: the 8 kinematic columns, then (with
    `FeatureConfig.agent_types`) a one-hot of the agent's type (motionlm.scene.AGENT_TYPES)."""
    return BASE_AGENT_FEATURES + (len(AGENT_TYPES) if agent_types else 0)


# The widths under the default FeatureConfig (what ModelConfig defaults to).
MAP_FEATURES = map_feature_width("all")
AGENT_FEATURES = agent_feature_width(True)


@dataclass(frozen=True)
class FeatureConfig:
    """How windows are cut from scenes. Saved with every checkpoint."""

    dt: float = 0.1  # seconds between scene steps (collected data is 10 Hz)
    token_dt: float = 0.5  # seconds per motion token (MotionLM: 2 Hz)
    history_steps: int = 10  # past scene steps before t0 seen by the encoder (1 s)
    future_tokens: int = 16  # tokens per agent (8 s at 2 Hz, as MotionLM)
    num_modeled: int = 4  # A: agents decoded jointly; slot 0 is the centre agent
    num_context: int = 16  # N >= A: agents the encoder sees (modeled ones first)
    num_polylines: int = 32  # M: map polylines nearest the centre agent (+-70 m of highway)
    agent_radius: float = 120.0  # metres: farther agents are not context
    map_kinds: str = "all"
    """How a polyline's kind reaches the encoder: "all" (a one-hot over every kind of
    motionlm.scene.MAP_KINDS: lane centres, solid / striped lines, road edges, crosswalks, stop
    signs, bike lanes), "one_hot" (over the three highway-env kinds only: centre, solid,
    striped; a road edge is drawn as a solid line and the other kinds real maps add are not
    selected: checkpoints from before real maps were supported use it) or "v1": the encoding of checkpoints written before this key existed, in
    which an indexing slip set every kind present among the window's polylines on every
    polyline (such a model cannot tell a lane centre from a road edge). Checkpoints without
    the key load as "v1", so they keep seeing what they were trained on."""
    agent_types: bool = True
    """Append a one-hot of each agent's type (car, truck, other, pedestrian, cyclist) to its
    per-step features, so the encoder can tell a pedestrian from a car. Checkpoints without
    the key load with False (their 8 kinematic columns only)."""
    start_delta: str = "past"
    """The tokenizer start delta of every agent (`Window.prev_xy`): "past" = its position one
    token step before t0 (MotionLM's Verlet start; checkpoints without the key load so), or
    "velocity" = start_xy - token_dt * its velocity at t0, so a zero-change token keeps the
    current velocity. In closed loop the ego's last 0.5 s is its own tracking of the previous
    plan; "past" then lags a car that just braked (see `with_velocity_start`)."""

    @property
    def steps_per_token(self) -> int:
        k = round(self.token_dt / self.dt)
        if k < 1 or abs(k * self.dt - self.token_dt) > 1e-6:
            raise ValueError(f"token_dt={self.token_dt} must be a multiple of dt={self.dt}")
        return k

    @property
    def future_steps(self) -> int:
        """Scene steps covered by the future (t0 excluded)."""
        return self.future_tokens * self.steps_per_token

    def __post_init__(self) -> None:
        if self.num_context < self.num_modeled:
            raise ValueError(
                f"FeatureConfig: num_context={self.num_context} < num_modeled={self.num_modeled}"
            )
        if (
            min(self.num_modeled, self.future_tokens, self.num_polylines) < 1
            or self.history_steps < 0
        ):
            raise ValueError("FeatureConfig: counts must be positive")
        if self.map_kinds not in MAP_KIND_ENCODINGS:
            raise ValueError(
                f"FeatureConfig: map_kinds={self.map_kinds!r}, expected one of {MAP_KIND_ENCODINGS}"
            )
        if self.start_delta not in START_DELTAS:
            raise ValueError(
                f"FeatureConfig: start_delta={self.start_delta!r}, expected one of {START_DELTAS}"
            )
        _ = self.steps_per_token


@dataclass(frozen=True)
class Window:
    """Model inputs and targets for one scene at one step, in the centre agent's frame."""

    agent_feat: np.ndarray  # (N, H, AGENT_FEATURES) float32
    agent_valid: np.ndarray  # (N, H) bool
    map_feat: np.ndarray  # (M, P, MAP_FEATURES) float32
    map_valid: np.ndarray  # (M, P) bool
    agent_index: np.ndarray  # (N,) int64, index into scene.tracks, -1 for padding
    start_xy: np.ndarray  # (N, 2) float32, position at t0
    start_heading: np.ndarray  # (N,) float32, heading at t0
    prev_xy: (
        np.ndarray
    )  # (N, 2) float32, position one token step before t0 (extrapolated if unseen)
    start_valid: np.ndarray  # (N,) bool, agent valid at t0
    future_xy: np.ndarray  # (A, T, 2) float32, positions at t0 + k * token_dt, k = 1..T
    future_heading: np.ndarray  # (A, T) float32
    future_valid: np.ndarray  # (A, T) bool
    origin: np.ndarray  # (3,) float64: world x, y, heading of the window frame


def to_frame(xy: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """World (..., 2) -> frame of `origin` = (x, y, heading)."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    d = xy - origin[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def from_frame(xy: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Frame of `origin` (..., 2) -> world."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    return np.stack(
        [c * xy[..., 0] - s * xy[..., 1] + origin[0], s * xy[..., 0] + c * xy[..., 1] + origin[1]],
        axis=-1,
    )


def select_agents(
    scene: Scene, t0: int, centre: int, cfg: FeatureConfig, priority: Sequence[int] = ()
) -> np.ndarray:
    """(N,) indices of the centre agent, its A-1 nearest neighbours, then context; -1 pads.

    priority: scene agent indices placed right after the centre, in this order, before the
    nearest ones (e.g. a real log's agents to predict, so that they are modeled); like every
    agent they must be valid at t0 and within `agent_radius`, otherwise they are skipped."""
    tr = scene.tracks
    here = tr.valid[:, t0]
    d = np.linalg.norm(tr.xy[:, t0] - tr.xy[centre, t0], axis=-1)
    d = np.where(here & (d <= cfg.agent_radius), d, np.inf)
    d[centre] = -1.0
    order = np.argsort(d, kind="stable")
    order = order[np.isfinite(d[order])]
    if len(priority):
        first = [centre]
        for p in priority:
            p = int(p)
            if 0 <= p < len(d) and np.isfinite(d[p]) and p not in first:
                first.append(p)
        order = np.concatenate([first, order[~np.isin(order, first)]]).astype(np.int64)
    order = order[: cfg.num_context]
    out = np.full(cfg.num_context, -1, dtype=np.int64)
    out[: len(order)] = order
    return out


def map_features(
    scene: Scene, origin: np.ndarray, num_polylines: int, kinds: str = "one_hot"
) -> tuple[np.ndarray, np.ndarray]:
    """The `num_polylines` polylines nearest the origin, as (M, P, F) features and (M, P) mask."""
    road = scene.road
    P0 = road.points.shape[1] if road.points.ndim == 3 else 1
    P = max(P0, MIN_MAP_POINTS)  # padded with invalid points: see MIN_MAP_POINTS
    cols = map_kind_columns(kinds)
    feat = np.zeros((num_polylines, P, map_feature_width(kinds)), np.float32)
    valid = np.zeros((num_polylines, P), bool)
    if road.num_polylines == 0:
        return feat, valid
    # Column of each stored kind (-1: not seen under this encoding).
    col = np.array(
        [
            cols.index(k) if k in cols else cols.index("boundary_solid") if k == "road_edge" else -1
            for k in MAP_KINDS
        ]
    )
    pts = to_frame(road.points.astype(np.float64), origin)  # (M0, P0, 2)
    rvalid = road.valid
    if P > P0:
        pts = np.concatenate([pts, np.zeros((len(pts), P - P0, 2))], axis=1)
        rvalid = np.concatenate([rvalid, np.zeros((len(rvalid), P - P0), bool)], axis=1)
    seen = col[road.kind.astype(np.int64)] >= 0  # (M0,)
    dist = np.where(rvalid & seen[:, None], np.linalg.norm(pts, axis=-1), np.inf).min(axis=1)
    order = np.argsort(dist, kind="stable")[:num_polylines]
    order = order[np.isfinite(dist[order])]
    sel, sel_valid = pts[order], rvalid[order]
    nxt = np.concatenate([sel[:, 1:] - sel[:, :-1], sel[:, -1:] - sel[:, -2:-1]], axis=1)
    last = np.maximum(sel_valid.sum(axis=1) - 1, 0)
    # The last valid point has no successor: reuse the segment before it.
    idx = np.arange(len(order))
    if P > 1:
        nxt[idx, last] = sel[idx, last] - sel[idx, np.maximum(last - 1, 0)]
    norm = np.linalg.norm(nxt, axis=-1, keepdims=True)
    direction = np.where(norm > 1e-6, nxt / np.maximum(norm, 1e-6), 0.0)
    m = len(order)
    feat[:m, :, 0:2] = sel
    feat[:m, :, 2:4] = direction
    kind = col[road.kind[order].astype(np.int64)]  # (m,) columns
    if kinds == "v1":  # legacy (see FeatureConfig.map_kinds): every selected kind on every row
        feat[:m, :, 4 + kind] = 1.0
    else:
        feat[:m, :, 4 : 4 + len(cols)] = np.eye(len(cols), dtype=np.float32)[kind][:, None]
    feat[:m, :, 4 + len(cols)] = road.speed_limit[order, None] / 30.0
    valid[:m] = sel_valid
    feat[~valid] = 0.0
    return feat, valid


def make_window(
    scene: Scene, t0: int, centre: int, cfg: FeatureConfig, priority: Sequence[int] = ()
) -> Window:
    """Cut one window. Future steps past the scene's end are masked, not an error.

    priority: agents modeled first after the centre (`select_agents`); () = nearest first."""
    tr = scene.tracks
    if abs(scene.dt - cfg.dt) > 1e-6:
        raise ValueError(
            f"scene {scene.scene_id!r}: dt={scene.dt} does not match the feature config dt={cfg.dt}"
        )
    if not (0 <= t0 < tr.num_steps) or not tr.valid[centre, t0]:
        raise ValueError(
            f"scene {scene.scene_id!r}: centre agent {centre} is not valid at step {t0}"
        )
    H, k, T, A = cfg.history_steps + 1, cfg.steps_per_token, cfg.future_tokens, cfg.num_modeled
    origin = np.array([*tr.xy[centre, t0].astype(np.float64), float(tr.heading[centre, t0])])
    idx = select_agents(scene, t0, centre, cfg, priority)
    present = idx >= 0
    safe = np.where(present, idx, 0)

    # History: steps t0-H+1 .. t0 (clamped at 0 and masked there).
    hist_t = np.arange(t0 - H + 1, t0 + 1)
    hist_ok = hist_t >= 0
    ht = np.clip(hist_t, 0, None)
    xy = to_frame(tr.xy[safe][:, ht].astype(np.float64), origin)  # (N, H, 2)
    hd = tr.heading[safe][:, ht].astype(np.float64) - origin[2]
    sp = tr.speed[safe][:, ht].astype(np.float64)
    hval = tr.valid[safe][:, ht] & hist_ok[None] & present[:, None]
    feat = np.zeros((cfg.num_context, H, agent_feature_width(cfg.agent_types)), np.float32)
    feat[..., 0:2] = xy
    feat[..., 2] = np.cos(hd)
    feat[..., 3] = np.sin(hd)
    feat[..., 4] = sp * np.cos(hd)
    feat[..., 5] = sp * np.sin(hd)
    feat[..., 6] = tr.length[safe][:, None]
    feat[..., 7] = tr.width[safe][:, None]
    if cfg.agent_types:
        types = np.clip(tr.agent_type[safe].astype(np.int64), 0, len(AGENT_TYPES) - 1)
        feat[..., BASE_AGENT_FEATURES:] = np.eye(len(AGENT_TYPES), dtype=np.float32)[types][:, None]
    feat[~hval] = 0.0

    # Tokenizer start state: current pose and the position one token step earlier.
    start_xy = xy[:, -1]
    start_h = wrap_angle(hd[:, -1])
    start_valid = hval[:, -1]
    tp = t0 - k
    if tp >= 0:
        prev = to_frame(tr.xy[safe, tp].astype(np.float64), origin)
        prev_ok = tr.valid[safe, tp]
    else:
        prev, prev_ok = np.zeros_like(start_xy), np.zeros(len(idx), bool)
    back = start_xy - cfg.token_dt * np.stack(
        [sp[:, -1] * np.cos(hd[:, -1]), sp[:, -1] * np.sin(hd[:, -1])], -1
    )
    prev_xy = back if cfg.start_delta == "velocity" else np.where(prev_ok[:, None], prev, back)

    # Future at the token rate for the modeled agents.
    fut_t = t0 + k * np.arange(1, T + 1)
    fut_ok = fut_t < tr.num_steps
    ft = np.clip(fut_t, 0, tr.num_steps - 1)
    m = safe[:A]
    fxy = to_frame(tr.xy[m][:, ft].astype(np.float64), origin)
    fh = wrap_angle(tr.heading[m][:, ft].astype(np.float64) - origin[2])
    fval = tr.valid[m][:, ft] & fut_ok[None] & present[:A, None]
    # An agent that disappears stays masked afterwards (no resurrection mid-future).
    fval = np.cumprod(fval, axis=1).astype(bool) & start_valid[:A, None]

    mfeat, mvalid = map_features(scene, origin, cfg.num_polylines, cfg.map_kinds)
    return Window(
        agent_feat=feat,
        agent_valid=hval,
        map_feat=mfeat,
        map_valid=mvalid,
        agent_index=idx,
        start_xy=start_xy.astype(np.float32) * start_valid[:, None],
        start_heading=(start_h * start_valid).astype(np.float32),
        prev_xy=(prev_xy * start_valid[:, None]).astype(np.float32),
        start_valid=start_valid,
        future_xy=(fxy * fval[..., None]).astype(np.float32),
        future_heading=(fh * fval).astype(np.float32),
        future_valid=fval,
        origin=origin,
    )


def with_velocity_start(w: Window, token_dt: float) -> Window:
    """The window with each agent's tokenizer start delta taken from its velocity at t0.

    `prev_xy` becomes start_xy - token_dt * v(t0) (v from the history's last frame, window
    frame) instead of the position one token step earlier. Only the decoding of tokens to
    waypoints reads prev_xy (the model does not), so this changes what a Verlet plan's
    zero-change token means: "keep the current velocity" instead of "keep the last 0.5 s's
    mean velocity", which lags an agent that just braked or accelerated (see
    motionlm.agent.policy's `plan_start`).
    """
    vel = w.agent_feat[:, -1, 4:6].astype(np.float32)  # (N, 2) m/s, window frame
    prev = (w.start_xy - np.float32(token_dt) * vel) * w.start_valid[:, None]
    return replace(w, prev_xy=prev.astype(np.float32))


WINDOW_FIELDS: tuple[str, ...] = tuple(Window.__dataclass_fields__)


def stack_windows(windows: list[Window]) -> dict[str, np.ndarray]:
    """Stack windows along a new leading batch axis B. Map P is padded to the largest."""
    if not windows:
        raise ValueError("stack_windows: no windows")
    if len(windows) == 1:  # the closed-loop case: a copy with a batch axis (np.stack's
        w = windows[0]  # argument checks and np.pad cost 18x more than the data)
        return {name: getattr(w, name)[None].copy() for name in WINDOW_FIELDS}
    P = max(w.map_feat.shape[1] for w in windows)
    out: dict[str, np.ndarray] = {}
    for name in WINDOW_FIELDS:
        arrs = [getattr(w, name) for w in windows]
        if name in ("map_feat", "map_valid"):
            arrs = [
                a
                if a.shape[1] == P
                else np.pad(a, [(0, 0), (0, P - a.shape[1])] + [(0, 0)] * (a.ndim - 2))
                for a in arrs
            ]
        out[name] = np.stack(arrs)
    return out


def closing_windows(
    ds: Any,  # motionlm.dataset.Dataset or anything with len() and ds[i] -> Scene
    cfg: FeatureConfig,
    max_windows: int = 48,
    gap_m: tuple[float, float] = (8.0, 35.0),
    min_closing_m_s: float = 4.0,
    horizon_s: float = 2.0,
    stride_steps: int = 5,
    good_labels: tuple[str, ...] = GOOD_DRIVERS,
    max_scenes: int = 200,
) -> list[Window]:
    """Logged windows where a good driver closes on the car ahead in its lane: bumper gap in
    `gap_m`, closing speed > `min_closing_m_s`, the next `horizon_s` logged and no crash.
    These are the states where the data shows braking (good drivers 8-35 m behind a car they
    close on at > 4 m/s slow by ~4 m/s within 2 s). At most `max_scenes` scenes are read (a
    dataset without such states is not read whole).

    Lead, gap and closing speed are `motionlm.lanes`' (the model's own lead: along the
    driver's lane on the scene's map)."""
    from motionlm.lanes import scene_lead  # torch: training / export tools only

    good = np.array([DRIVER_LABELS.index(g) for g in good_labels])
    fut = round(horizon_s / cfg.dt)
    out: list[Window] = []
    for i in range(min(len(ds), max_scenes)):
        sc = ds[i]
        tr = sc.tracks
        steps = np.arange(cfg.history_steps, tr.num_steps - fut, stride_steps)
        if steps.size == 0:
            continue
        cand = tr.valid[:, steps] & tr.valid[:, steps + fut] & ~tr.crashed[:, steps + fut]
        cand &= np.isin(tr.driver, good)[:, None]  # (A, S) the drivers asked about
        hits: list[tuple[int, int]] = []  # (t, agent), in time order as before
        for who in np.flatnonzero(cand.any(axis=1)):
            ts = steps[cand[who]]
            lead = scene_lead(sc, int(who), ts)
            ok = lead["present"][ts] & (gap_m[0] < lead["gap"][ts]) & (lead["gap"][ts] < gap_m[1])
            ok &= lead["closing"][ts] > min_closing_m_s
            hits.extend((int(t), int(who)) for t in ts[ok])
        for t0, centre in sorted(hits):
            out.append(make_window(sc, t0, centre, cfg))
            if len(out) >= max_windows:
                return out
    return out
    return out
