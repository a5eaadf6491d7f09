"""Rerun recordings of closed-loop episodes and dataset scenes (rerun-sdk 0.41).

    motionlm viz --data data/highway --scene 3 --rrd scene3.rrd     # a logged dataset scene
    rerun scene3.rrd                                                  # open it in the viewer
    save_scene("scene3.rrd", Dataset("data/highway")[3])             # the same from Python

    rec = new_recording("ep-100000", "runs/eval/episode.rrd")
    record_episode(rec, log)            # map, boxes, ego history, futures, metrics, events
    rec.disconnect()

Entity layout (2-D only, one root):
    world/map/<kind>        static line strips (lane centres, solid and striped boundaries)
    world/agents            every agent as a closed strip of its 4 box corners, labelled by track id
    world/ego/history       the ego's last `history_steps` positions
    world/plan/futures      the sampled futures of the latest replan, coloured by mode probability
    world/plan/chosen       the plan the ego follows
    metrics/<name>          per-step scalars (speed, acceleration, jerk, lead_ttc, policy_ms)
    events                  text log: crash, off-road

Frames: the world frame has y pointing *down* (highway-env's screen convention); this module
is the only place where y is flipped (rerun draws y up), so maps look like the road seen from
above with the first lane at the top. Timelines: `step` (sequence) and `time` (duration, s).
Files are deterministic: wall-clock log times are disabled.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from motionlm.eval.metrics import EpisodeLog, metric_series
from motionlm.scene import DRIVER_LABELS, MAP_KINDS, Scene

log = logging.getLogger(__name__)

DRIVER_COLORS: dict[str, tuple[int, int, int]] = {
    "expert": (60, 120, 220),
    "idm": (150, 150, 150),
    "aggressive": (240, 150, 40),
    "defensive": (40, 170, 160),
    "noisy": (150, 90, 200),
    "reckless": (220, 60, 60),
    "learner": (40, 180, 70),
}
EGO_COLOR = (30, 200, 80)
CRASH_COLOR = (255, 0, 0)
MAP_COLORS = {
    "centre": (90, 90, 90),
    "boundary_solid": (230, 230, 230),
    "boundary_striped": (170, 170, 170),
}
LOW_PROB, HIGH_PROB = np.array([120, 180, 255]), np.array([255, 60, 30])


def flip_y(xy: np.ndarray) -> np.ndarray:
    """World (y down) -> display (y up). The only y flip of the project's rerun output."""
    out = np.array(xy, np.float32, copy=True)
    out[..., 1] *= -1.0
    return out


def box_corners(
    xy: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """(..., 5, 2) closed box outlines (first corner repeated) for centres (..., 2)."""
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]  # (..., 1)
    lx = np.array([0.5, 0.5, -0.5, -0.5, 0.5]) * np.asarray(length)[..., None]
    ly = np.array([0.5, -0.5, -0.5, 0.5, 0.5]) * np.asarray(width)[..., None]
    return np.stack([xy[..., None, 0] + c * lx - s * ly, xy[..., None, 1] + s * lx + c * ly], -1)


def prob_colors(p: np.ndarray) -> np.ndarray:
    """(R,) probabilities -> (R, 4) uint8 RGBA, light blue (unlikely) to red (likely)."""
    p = np.asarray(p, np.float64)
    w = p / p.max() if p.size and p.max() > 0 else np.zeros_like(p)
    rgb = LOW_PROB[None] * (1 - w[:, None]) + HIGH_PROB[None] * w[:, None]
    alpha = 90 + 165 * w
    return np.concatenate([rgb, alpha[:, None]], -1).astype(np.uint8)


def new_recording(recording_id: str, path: str | Path, app_id: str = "motionlm"):
    """A headless recording stream writing to `path`, with deterministic (no wall-clock) rows."""
    os.environ.setdefault("RERUN_ANALYTICS", "false")
    import rerun as rr

    rec = rr.RecordingStream(app_id, recording_id=recording_id)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    rec.save(str(path))
    rec.set_log_time_enabled(False)
    return rec


def record_map(rec, scene: Scene) -> None:
    """Map polylines, static, one entity per kind."""
    import rerun as rr

    road = scene.road
    for k, kind in enumerate(MAP_KINDS):
        rows = np.flatnonzero(road.kind == k)
        strips = [flip_y(road.points[m][road.valid[m]]) for m in rows]
        strips = [s for s in strips if len(s) >= 2]
        if strips:
            radius = 0.08 if kind == "centre" else 0.15
            rec.log(
                f"world/map/{kind}",
                rr.LineStrips2D(strips, colors=[MAP_COLORS[kind]], radii=radius, draw_order=0.0),
                static=True,
            )


def record_scene(rec, scene: Scene, history_steps: int = 100) -> None:
    """Map + agent boxes + ego history for every step of a scene (dataset or episode)."""
    import rerun as rr

    record_map(rec, scene)
    tr = scene.tracks
    corners = flip_y(
        box_corners(tr.xy, tr.heading, tr.length[:, None], tr.width[:, None])
    )  # (A, T, 5, 2)
    drivers = [DRIVER_LABELS[d] for d in tr.driver]
    base = np.array([DRIVER_COLORS.get(d, (150, 150, 150)) for d in drivers], np.uint8)  # (A, 3)
    base[scene.ego] = EGO_COLOR
    labels = np.array([str(int(i)) for i in tr.track_id])
    ego_xy = flip_y(tr.xy[scene.ego])
    for t in range(tr.num_steps):
        rec.set_time("step", sequence=t)
        rec.set_time("time", duration=t * scene.dt)
        here = np.flatnonzero(tr.valid[:, t])
        colors = np.where(tr.crashed[here, t, None], np.array(CRASH_COLOR, np.uint8), base[here])
        rec.log(
            "world/agents",
            rr.LineStrips2D(
                list(corners[here, t]),
                colors=colors,
                labels=list(labels[here]),
                radii=0.12,
                draw_order=2.0,
            ),
        )
        lo = max(0, t - history_steps)
        hist = ego_xy[lo : t + 1][tr.valid[scene.ego, lo : t + 1]]
        if len(hist) >= 2:
            rec.log(
                "world/ego/history",
                rr.LineStrips2D([hist], colors=[EGO_COLOR], radii=0.25, draw_order=1.0),
            )


def record_plans(rec, scene: Scene, plans: list[dict] | tuple[dict, ...]) -> None:
    """Sampled futures and the chosen plan at every replan (dicts from `Policy.last_plan`)."""
    import rerun as rr

    tr = scene.tracks
    for plan in plans:
        t = int(plan["step"])
        rec.set_time("step", sequence=t)
        rec.set_time("time", duration=t * scene.dt)
        start = tr.xy[scene.ego, min(t, tr.num_steps - 1)]
        futures = plan.get("futures")
        if futures is not None and len(futures):
            fut = np.asarray(futures, np.float64)  # (R, T, 2)
            strips = flip_y(np.concatenate([np.broadcast_to(start, (len(fut), 1, 2)), fut], 1))
            p = _rollout_prob(plan, len(fut))
            order = np.argsort(p, kind="stable")  # likely ones drawn last, on top
            rec.log(
                "world/plan/futures",
                rr.LineStrips2D(
                    list(strips[order]), colors=prob_colors(p[order]), radii=0.15, draw_order=3.0
                ),
            )
        chosen = plan.get("chosen")
        if chosen is not None and len(chosen):
            strip = flip_y(np.concatenate([start[None], np.asarray(chosen, np.float64)]))
            rec.log(
                "world/plan/chosen",
                rr.LineStrips2D([strip], colors=[(255, 220, 0)], radii=0.3, draw_order=4.0),
            )


def _rollout_prob(plan: dict, R: int) -> np.ndarray:
    """(R,) the probability of each rollout's mode (uniform when the plan has no modes)."""
    if "mode_prob" in plan and "assignment" in plan:
        mp = np.asarray(plan["mode_prob"], np.float64)
        a = np.asarray(plan["assignment"], np.int64)  # -1: dropped by the `checked` plan choice
        return np.where(a >= 0, mp[np.maximum(a, 0)], 0.0)
    if "rollout_prob" in plan:
        return np.asarray(plan["rollout_prob"], np.float64)
    return np.full(R, 1.0 / max(R, 1))


def record_series(rec, series: dict[str, np.ndarray], dt: float) -> None:
    """Per-step scalars as `metrics/<name>` (NaN steps are left out)."""
    import rerun as rr

    for name, values in series.items():
        v = np.asarray(values, np.float64)
        ok = np.isfinite(v)
        if not ok.any():
            continue
        steps = np.flatnonzero(ok)
        rec.send_columns(
            f"metrics/{name}",
            indexes=[
                rr.TimeColumn("step", sequence=steps),
                rr.TimeColumn("time", duration=steps * dt),
            ],
            columns=rr.Scalars.columns(scalars=v[ok]),
        )


def record_events(rec, scene: Scene) -> list[tuple[int, str]]:
    """Ego crash and off-road onsets as text-log rows; returns [(step, message)]."""
    import rerun as rr

    tr, e = scene.tracks, scene.ego
    events: list[tuple[int, str]] = []
    crashed = tr.crashed[e] & tr.valid[e]
    if crashed.any():
        events.append((int(np.argmax(crashed)), "ego crashed"))
    off = ~tr.on_road[e] & tr.valid[e]
    onsets = np.flatnonzero(off & ~np.r_[False, off[:-1]])
    events += [(int(t), "ego left the road") for t in onsets]
    for t, msg in sorted(events):
        rec.set_time("step", sequence=t)
        rec.set_time("time", duration=t * scene.dt)
        rec.log("events", rr.TextLog(msg, level=rr.TextLogLevel.WARN))
    return sorted(events)


def record_episode(
    rec,
    episode_log: EpisodeLog,
    plans: list[dict] | tuple[dict, ...] | None = None,
    metrics_series: dict[str, np.ndarray] | None = None,
) -> None:
    """Everything about one closed-loop episode into `rec` (see the module docstring)."""
    scene = episode_log.scene
    record_scene(rec, scene)
    record_plans(rec, scene, episode_log.plans if plans is None else plans)
    record_series(
        rec, metric_series(episode_log) if metrics_series is None else metrics_series, scene.dt
    )
    record_events(rec, scene)


def save_episode(path: str | Path, episode_log: EpisodeLog) -> Path:
    """Write one episode to its own .rrd file; returns the path."""
    rec = new_recording(f"{episode_log.policy or 'policy'}-{episode_log.seed}", path)
    try:
        record_episode(rec, episode_log)
    finally:
        rec.disconnect()
    return Path(path)


def save_scene(path: str | Path, scene: Scene) -> Path:
    """Write a logged scene (map, agent boxes, ego history, crash / off-road events) to its own
    .rrd file; returns the path."""
    rec = new_recording(str(scene.scene_id), path)
    try:
        record_scene(rec, scene)
        record_events(rec, scene)
    finally:
        rec.disconnect()
    return Path(path)
