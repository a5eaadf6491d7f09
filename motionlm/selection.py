"""Which agents of a scene drive well: the fine-tuning selector, with or without driver labels.

Fine-tuning imitates good driving only. Simulated scenes say who drove well (a driver label,
crash and off-road flags); real logs (WOMD, AV2) label every agent "logged", so there good
driving is judged from the log itself by rules.

    cfg = GoodDrivingConfig()                      # mode "auto", vehicles, Waymax-style limits
    good = select_good(scene, cfg)                 # (A,) bool
    report = rule_report(scene, cfg)               # {rule: (A,) bool}, what `data info` counts

Modes (`GoodDrivingConfig.mode`):
- "label": the driver label is one of `good_labels` (default `motionlm.scene.GOOD_DRIVERS`) and
  the agent never crashes or leaves the road (`motionlm.scene.good_agents`, the behaviour of
  every run before this config existed);
- "rules": every rule of `rule_report` holds;
- "auto" (default): "label" for a scene with any driver label other than "logged" (simulated
  and DAgger scenes), else "rules". Highway-env scenes therefore select exactly as "label".

Rules (each (A,) bool, True = passes), evaluated over all valid steps of the scene:
- type: the agent type is one of `types` (default car, truck: `VEHICLE_TYPES`);
- role: `roles` empty (default) or the agent carries one of the ROLE_* flags named;
- length: its longest run of consecutive valid steps spans at least `min_valid_s` seconds;
- acceleration / jerk: |change of speed| per second and its change per second, from the
  logged positions sampled `kinematics_dt` apart, stay within `max_accel` / `max_jerk`;
- yaw_rate / curvature: |heading change| per second, and that over the speed, stay within
  `max_yaw_rate` / `max_curvature` while it moves at `min_turn_speed` m/s or more (a standing
  box's heading jitter says nothing about steering);
- overlap: its box (the log's length, width, heading) never overlaps another valid agent's box
  at a step where both are valid (oriented boxes, separating axis test);
- lane: at every valid step its centre is within `max_lane_offset_m` of a lane centre line
  (map kind "centre", distance to the polyline's segments); on a map without any lane centre
  `no_lanes` decides: "fail" (default: nothing to check the driving against, so not selected)
  or "skip" (the rule passes).
The overlap and lane rules are computed only for agents that pass type and role (the others
are False there): they cost the most and the others are never selected.

Thresholds and where they come from:
- max_accel 6 m/s^2: between nuPlan's comfort limits (longitudinal -4.05 / +2.40 m/s^2) and
  Waymax's kinematic infeasibility (|acceleration| > 10.4 m/s^2, waymax.metrics.comfort
  KinematicsInfeasibilityMetric); 6 m/s^2 is also where highway-env clips its vehicles'
  accelerations, so the simulated experts stay within it. A 10 m/s^2 stop is not good driving.
- max_jerk 10 m/s^3: above nuPlan's comfort jerk (8.37 m/s^3, longitudinal 4.13), chosen so that
  an ordinary firm braking onset passes at the 0.5 s sampling; a chosen value, to be measured.
- max_curvature 0.3 1/m: Waymax's steering limit (max_steering=0.3, a 3.3 m turning radius).
- max_yaw_rate 1.0 rad/s: nuPlan's comfort yaw rate is 0.95 rad/s; chosen just above it.
- kinematics_dt 0.5 s: the token step. Differentiating logged positions three times at 0.1 s
  turns centimetres of box noise into tens of m/s^3; at 0.5 s it is ~1 m/s^3, and the 0.5 s
  motion is what the tokenizer sees.
- max_lane_offset_m 2.5: a lane is about 3.5 m wide (half 1.75 m); 2.5 m leaves room for a lane
  change in progress and for lane centres drawn through junctions.
- min_valid_s 3.0: shorter tracks give little to imitate (a fine-tuning window also needs
  min_future_tokens of future).
- roles () (any): the rules are the quality filter; ["sdc"] keeps only the logging vehicle
  (WOMD's sdc, AV2's AV), whose pose comes from localisation rather than detection, at about
  one agent per scene. Simulated scenes carry no roles, so a non-empty default would select
  nothing there.

Only numpy here (core).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from motionlm.config import ConfigError
from motionlm.geometry import box_corners, boxes_overlap
from motionlm.scene import (
    AGENT_TYPES,
    DRIVER_LABELS,
    GOOD_DRIVERS,
    MAP_KINDS,
    ROLE_NAMES,
    VEHICLE_TYPES,
    Scene,
    good_agents,
    wrap_angle,
)

MODES: tuple[str, ...] = ("label", "rules", "auto")
RULES: tuple[str, ...] = (
    "type",
    "role",
    "length",
    "acceleration",
    "jerk",
    "yaw_rate",
    "curvature",
    "overlap",
    "lane",
)
LOGGED = DRIVER_LABELS.index("logged")
CENTRE = MAP_KINDS.index("centre")

# How `count_windows` (and `motionlm data info`) cut fine-tuning windows: the defaults of
# `motionlm finetune` (TrainConfig.finetune_defaults: window_start_step 0, window_stride 10,
# min_future_tokens 8 at token_dt 0.5 s). tests/test_selection.py checks they agree.
WINDOW_FIRST_T0 = 0
WINDOW_STRIDE_STEPS = 10
WINDOW_MIN_FUTURE_S = 4.0


@dataclass(frozen=True)
class GoodDrivingConfig:
    """How fine-tuning picks its good drivers (a TrainConfig key, saved in the run's
    config.json). See the module docstring for the rules and the source of every default."""

    mode: Literal["label", "rules", "auto"] = "auto"
    types: tuple[str, ...] = VEHICLE_TYPES
    """Agent types the rules accept (motionlm.scene.AGENT_TYPES)."""
    roles: tuple[str, ...] = ()
    """ROLE flags (motionlm.scene.ROLE_NAMES) of which an agent needs one; empty = any."""
    min_valid_s: float = 3.0
    kinematics_dt: float = 0.5
    """Seconds between the position samples the speed, acceleration and jerk come from."""
    max_accel: float = 6.0  # m/s^2, |change of speed|
    max_jerk: float = 10.0  # m/s^3
    max_yaw_rate: float = 1.0  # rad/s
    max_curvature: float = 0.3  # 1/m
    min_turn_speed: float = 2.0  # m/s: yaw rate and curvature are checked at this speed or more
    max_lane_offset_m: float = 2.5
    no_lanes: Literal["fail", "skip"] = "fail"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(
                f"config key 'good_driving.mode': {self.mode!r} is not one of {MODES}"
            )
        if self.no_lanes not in ("fail", "skip"):
            raise ConfigError(
                f"config key 'good_driving.no_lanes': {self.no_lanes!r} is not 'fail' or 'skip'"
            )
        for name, known in (("types", AGENT_TYPES), ("roles", tuple(ROLE_NAMES))):
            bad = [x for x in getattr(self, name) if x not in known]
            if bad:
                raise ConfigError(
                    f"config key 'good_driving.{name}': unknown {name[:-1]} {bad[0]!r}; "
                    f"known: {', '.join(known)}"
                )
        if not self.types:
            raise ConfigError("config key 'good_driving.types' must name at least one type")
        for name in (
            "kinematics_dt",
            "max_accel",
            "max_jerk",
            "max_yaw_rate",
            "max_curvature",
            "max_lane_offset_m",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(
                    f"config key 'good_driving.{name}' must be > 0, got {getattr(self, name)}"
                )
        for name in ("min_valid_s", "min_turn_speed"):
            if getattr(self, name) < 0:
                raise ConfigError(
                    f"config key 'good_driving.{name}' must be >= 0, got {getattr(self, name)}"
                )


def selects_by_label(cfg: GoodDrivingConfig, drivers: dict[str, int] | None) -> bool:
    """Whether every scene of a dataset selects by label under `cfg`, from the dataset's
    per-label agent counts (info.json "drivers"): mode "label", or "auto" with no "logged"
    driver counted. False when unknown (None): then each scene decides."""
    if cfg.mode != "auto":
        return cfg.mode == "label"
    return isinstance(drivers, dict) and int(drivers.get("logged", 0)) == 0


def scene_mode(scene: Scene, cfg: GoodDrivingConfig) -> str:
    """ "label" or "rules": what `cfg.mode` means for this scene ("auto": "label" when any
    agent has a driver label other than "logged")."""
    if cfg.mode != "auto":
        return cfg.mode
    return "label" if bool(np.any(scene.tracks.driver != LOGGED)) else "rules"


def select_good(
    scene: Scene, cfg: GoodDrivingConfig, good_labels: tuple[str, ...] = GOOD_DRIVERS
) -> np.ndarray:
    """(A,) bool: the scene's good drivers under `cfg` (labels for mode "label")."""
    if scene_mode(scene, cfg) == "label":
        return good_agents(scene, good_labels)
    return good_agents_by_rules(scene, cfg)


def good_agents_by_rules(scene: Scene, cfg: GoodDrivingConfig) -> np.ndarray:
    """(A,) bool: agents that pass every rule of `rule_report`."""
    rep = _rules(scene, cfg, lazy=True)
    out = np.ones(scene.tracks.num_agents, bool)
    for r in RULES:
        out &= rep[r]
    return out


def rule_report(scene: Scene, cfg: GoodDrivingConfig) -> dict[str, np.ndarray]:
    """{rule: (A,) bool} for every rule of RULES (True = passes). overlap and lane are only
    computed for agents passing type and role (False for the others)."""
    return _rules(scene, cfg, lazy=False)


def _rules(scene: Scene, cfg: GoodDrivingConfig, lazy: bool) -> dict[str, np.ndarray]:
    """`rule_report`; `lazy`: overlap and lane only for agents that pass every other rule
    (all that selection needs: the lane rule costs the most)."""
    tr = scene.tracks
    A = tr.num_agents
    dt = float(scene.dt)
    out: dict[str, np.ndarray] = {}
    out["type"] = np.isin(tr.agent_type, [AGENT_TYPES.index(t) for t in cfg.types])
    if cfg.roles:
        mask = 0
        for r in cfg.roles:
            mask |= ROLE_NAMES[r]
        out["role"] = (tr.role.astype(np.int64) & mask) != 0
    else:
        out["role"] = np.ones(A, bool)
    out["length"] = (longest_run(tr.valid) - 1) * dt >= cfg.min_valid_s - 1e-9
    out.update(kinematic_rules(tr.xy, tr.heading, tr.valid, dt, cfg))
    cand = out["type"] & out["role"]
    if lazy:
        for r in ("length", "acceleration", "jerk", "yaw_rate", "curvature"):
            cand = cand & out[r]
    out["overlap"] = cand & ~box_overlaps(tr.xy, tr.heading, tr.length, tr.width, tr.valid, cand)
    out["lane"] = cand & on_lane_centres(scene, cfg, cand)
    return out


# ----------------------------------------------------------------------------- the rules


def longest_run(valid: np.ndarray) -> np.ndarray:
    """(A,) int: the longest run of consecutive True steps per row of (A, T) `valid`."""
    A, T = valid.shape
    if T == 0:
        return np.zeros(A, np.int64)
    v = valid.astype(np.int64)
    # Steps since the last False: cumsum minus its value at the last False.
    c = np.cumsum(v, axis=1)
    reset = np.maximum.accumulate(np.where(v == 0, c, 0), axis=1)
    return (c - reset).max(axis=1)


def kinematic_rules(
    xy: np.ndarray,  # (A, T, 2)
    heading: np.ndarray,  # (A, T)
    valid: np.ndarray,  # (A, T)
    dt: float,
    cfg: GoodDrivingConfig,
) -> dict[str, np.ndarray]:
    """{acceleration, jerk, yaw_rate, curvature: (A,) bool} from positions and headings
    sampled h = round(kinematics_dt / dt) steps apart (forward differences at lag h: speed
    |xy[t+h] - xy[t]| / tau, acceleration its difference over tau, jerk that of acceleration);
    a sample counts only where every step it reads is valid."""
    A, T = valid.shape
    h = max(1, round(cfg.kinematics_dt / dt))
    tau = h * dt
    xy = xy.astype(np.float64)
    if T <= h:
        return {k: np.ones(A, bool) for k in ("acceleration", "jerk", "yaw_rate", "curvature")}
    v = np.linalg.norm(xy[:, h:] - xy[:, :-h], axis=-1) / tau  # (A, T-h)
    ok_v = valid[:, h:] & valid[:, :-h]
    a = (v[:, h:] - v[:, :-h]) / tau  # (A, T-2h)
    ok_a = ok_v[:, h:] & ok_v[:, :-h]
    j = (a[:, h:] - a[:, :-h]) / tau  # (A, T-3h)
    ok_j = ok_a[:, h:] & ok_a[:, :-h]
    w = wrap_angle(heading[:, h:].astype(np.float64) - heading[:, :-h]) / tau  # (A, T-h)
    moving = ok_v & (v >= cfg.min_turn_speed)
    curv = np.abs(w) / np.maximum(v, 1e-6)

    def never(x: np.ndarray, ok: np.ndarray, limit: float) -> np.ndarray:
        return ~(ok & (np.abs(x) > limit)).any(axis=1)

    return {
        "acceleration": never(a, ok_a, cfg.max_accel),
        "jerk": never(j, ok_j, cfg.max_jerk),
        "yaw_rate": never(w, moving, cfg.max_yaw_rate),
        "curvature": never(curv, moving, cfg.max_curvature),
    }


def box_overlaps(
    xy: np.ndarray,  # (A, T, 2)
    heading: np.ndarray,  # (A, T)
    length: np.ndarray,  # (A,)
    width: np.ndarray,  # (A,)
    valid: np.ndarray,  # (A, T)
    which: np.ndarray | None = None,  # (A,) bool: agents to test (None: all)
) -> np.ndarray:
    """(A,) bool: agents (of `which`) whose oriented box overlaps another valid agent's box at
    some step where both are valid. Touching is not overlapping. A bounding-circle test first,
    then the separating axis test (the two boxes' four edge directions) on the close pairs."""
    A = valid.shape[0]
    out = np.zeros(A, bool)
    idx = np.arange(A) if which is None else np.nonzero(which)[0]
    if idx.size == 0 or A < 2:
        return out
    xy = xy.astype(np.float64)
    half = np.stack([length, width], -1).astype(np.float64) / 2  # (A, 2)
    radius = np.linalg.norm(half, axis=-1)  # (A,)
    # Pairs whose whole tracks come close (bounding boxes of the valid positions), then steps.
    v3 = valid[..., None]
    lo = np.where(v3, xy, np.inf).min(axis=1)  # (A, 2); inf / -inf: never valid (no pair)
    hi = np.where(v3, xy, -np.inf).max(axis=1)
    reach = radius[idx, None] + radius[None, :]  # (C, A)
    near = np.all(
        (lo[idx, None] <= hi[None] + reach[..., None])
        & (lo[None] <= hi[idx, None] + reach[..., None]),
        axis=-1,
    )
    near[np.arange(idx.size), idx] = False  # not with itself
    pc, pb = np.nonzero(near)
    if pc.size == 0:
        return out
    d = xy[pb] - xy[idx[pc]]  # (n_pairs, T, 2)
    close = valid[idx[pc]] & valid[pb] & (np.linalg.norm(d, axis=-1) < reach[pc, pb][:, None])
    k, t = np.nonzero(close)
    if k.size == 0:
        return out
    a, b = idx[pc[k]], pb[k]
    ca = box_corners(xy[a, t], heading[a, t].astype(np.float64), 2 * half[a, 0], 2 * half[a, 1])
    cb = box_corners(xy[b, t], heading[b, t].astype(np.float64), 2 * half[b, 0], 2 * half[b, 1])
    hit = boxes_overlap(ca, cb, touching=False)  # (n,) motionlm.geometry's one test
    np.logical_or.at(out, a, hit)
    return out


def lane_segments(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """(S, 2) start and end points of every segment of the map's lane centre lines."""
    road = scene.road
    rows = np.nonzero(road.kind == CENTRE)[0]
    if rows.size == 0 or road.points.shape[1] < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pts = road.points[rows].astype(np.float64)  # (m, P, 2)
    ok = road.valid[rows][:, 1:] & road.valid[rows][:, :-1]  # (m, P-1), valid is a prefix
    return pts[:, :-1][ok], pts[:, 1:][ok]


def on_lane_centres(
    scene: Scene, cfg: GoodDrivingConfig, which: np.ndarray | None = None
) -> np.ndarray:
    """(A,) bool: agents (of `which`) within `max_lane_offset_m` of a lane centre segment at
    every valid step. A map without lane centres gives `cfg.no_lanes` ("skip": True)."""
    tr = scene.tracks
    A = tr.num_agents
    out = np.zeros(A, bool)
    idx = np.arange(A) if which is None else np.nonzero(which)[0]
    p0, p1 = lane_segments(scene)
    if p0.shape[0] == 0:
        out[idx] = cfg.no_lanes == "skip"
        return out
    r = cfg.max_lane_offset_m
    lo, hi = np.minimum(p0, p1) - r, np.maximum(p0, p1) + r  # (S, 2) segment boxes + r
    seg = p1 - p0
    seg_len2 = np.maximum((seg**2).sum(-1), 1e-12)
    chunk = 10  # steps whose bounding box picks the segments they are measured against
    for a in idx:
        pts = tr.xy[a][tr.valid[a]].astype(np.float64)  # (n, 2)
        good = pts.shape[0] > 0
        if not good:
            continue
        track = np.all((lo <= pts.max(0)) & (hi >= pts.min(0)), axis=1)  # near the whole track
        tlo, thi, tq0, tsg, tl2 = lo[track], hi[track], p0[track], seg[track], seg_len2[track]
        for k in range(0, pts.shape[0], chunk):
            p = pts[k : k + chunk]
            near = np.all((tlo <= p.max(0)) & (thi >= p.min(0)), axis=1)  # near these steps
            if not near.any():
                good = False
                break
            q0, sg, l2 = tq0[near], tsg[near], tl2[near]
            u = np.clip(((p[:, None] - q0) * sg).sum(-1) / l2, 0.0, 1.0)  # (n', S')
            dist2 = ((p[:, None] - q0 - u[..., None] * sg) ** 2).sum(-1)
            if not (dist2.min(axis=1) <= r * r).all():
                good = False
                break
        out[a] = good
    return out


# ----------------------------------------------------------------------------- counting


def dataset_selection(
    ds: Any,  # motionlm.dataset.Dataset: len, ds[i] -> Scene, ds.info
    cfg: GoodDrivingConfig | None = None,
    good_labels: tuple[str, ...] = GOOD_DRIVERS,
    label_masks: Callable[[int], tuple[np.ndarray, np.ndarray]] | None = None,
) -> dict[str, Any]:
    """How many agents and fine-tuning windows (`count_windows`) qualify under `cfg` (default
    `GoodDrivingConfig()`), what `motionlm data info` reports:

        {"mode", "scenes_label", "scenes_rules", "agents", "windows",
         "by_rule": {rule: {"agents", "windows"}}}   # by_rule over the scenes judged by rules

    `label_masks(i) -> (valid (A, T), good (A,))`: a cheap reader for datasets that select by
    label throughout (`selects_by_label`); otherwise every scene is read."""
    cfg = cfg or GoodDrivingConfig()
    info = getattr(ds, "info", None)
    info = info if isinstance(info, dict) else {}
    fast = label_masks is not None and "dt" in info and selects_by_label(cfg, info.get("drivers"))
    out: dict[str, Any] = {
        "mode": cfg.mode,
        "scenes_label": 0,
        "scenes_rules": 0,
        "agents": 0,
        "windows": 0,
        "by_rule": {},
    }
    by_rule = {r: {"agents": 0, "windows": 0} for r in RULES}
    for i in range(len(ds)):
        if fast:
            valid, good = label_masks(i)  # type: ignore[misc]
            mode, step = "label", float(info["dt"])
        else:
            scene = ds[i]
            valid, step = scene.tracks.valid, float(scene.dt)
            mode = scene_mode(scene, cfg)
            if mode == "label":
                good = good_agents(scene, good_labels)
            else:
                rep = rule_report(scene, cfg)
                good = np.ones(scene.tracks.num_agents, bool)
                for r in RULES:
                    good &= rep[r]
                    by_rule[r]["agents"] += int(rep[r].sum())
                    by_rule[r]["windows"] += count_windows(valid, rep[r], step)
        out[f"scenes_{mode}"] += 1
        out["agents"] += int(np.asarray(good).sum())
        out["windows"] += count_windows(np.asarray(valid, bool), good, step)
    if out["scenes_rules"]:
        out["by_rule"] = by_rule
    return out


def count_windows(
    valid: np.ndarray,  # (A, T)
    good: np.ndarray,  # (A,)
    dt: float,
    first_t0: int = WINDOW_FIRST_T0,
    stride_steps: int = WINDOW_STRIDE_STEPS,
    min_future_s: float = WINDOW_MIN_FUTURE_S,
) -> int:
    """Fine-tuning windows of one scene: (t0, good agent) pairs with t0 = first_t0, +stride,
    ... while min_future_s of future fits, the agent valid at t0 and min_future_s later (as
    `motionlm.train.data.WindowIndex.build` enumerates them)."""
    A, T = valid.shape
    need = round(min_future_s / dt)
    t0s = np.arange(first_t0, T - need, stride_steps)
    if t0s.size == 0 or A == 0:
        return 0
    ok = valid[:, t0s] & valid[:, t0s + need] & np.asarray(good, bool)[:, None]
    return int(ok.sum())
