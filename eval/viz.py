"""Rerun recordings of closed-loop episodes and dataset scenes (rerun-sdk 0.41).

    motionlm viz --data data/highway --scene 3 --rrd scene3.rrd     # a logged dataset scene
    rerun scene3.rrd                                                  # open it in the viewer
    save_scene("scene3.rrd", Dataset("data/highway")[3])             # the same from Python

    rec = new_recording("ep-100000", "runs/eval/episode.rrd")
    record_episode(rec, log)            # map, boxes, ego history, futures, metrics, events
    rec.disconnect()

Entity layout (2-D only, one root):
    world/map/<kind>        static line strips, one entity per map kind (lane centres, solid and
                            striped lines, road edges, crosswalks, bike lanes; stop signs as
                            points)
    world/agents            every agent as a closed strip of its 4 box corners, labelled by track
                            id (real logs: by type too), coloured by driver (simulated) or by
                            type (real logs)
    world/logged/futures    real logs: the logged future of the agents that matter (SDC, tracks
                            to predict, interactive pair) from the current step on, static
    world/ego/history       the ego's last `history_steps` positions
    world/plan/futures      the sampled futures of the latest replan, coloured by mode probability
    world/plan/chosen       the plan the ego follows
    metrics/<name>          per-step scalars (speed, acceleration, jerk, lead_ttc, policy_ms)
    events                  text log: crash, off-road

Frames: highway-env's world frame has y pointing *down* (its screen convention); this module
is the only place where y is flipped (rerun draws y up), so maps look like the road seen from
above with the first lane at the top. Real logs (WOMD, AV2) are in a y-up map frame already and
are drawn as they are (`y_down`). Timelines: `step` (sequence) and `time` (duration, s).
Files are deterministic: wall-clock log times are disabled.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from motionlm.eval.metrics import EpisodeLog, metric_series
from motionlm.scene import (
    AGENT_TYPES,
    DRIVER_LABELS,
    MAP_KINDS,
    ROLE_INTEREST,
    ROLE_PREDICT,
    ROLE_SDC,
    Scene,
)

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
    "road_edge": (250, 250, 120),
    "crosswalk": (120, 200, 250),
    "stop_sign": (255, 40, 40),
    "bike_lane": (80, 160, 80),
}
TYPE_COLORS: dict[str, tuple[int, int, int]] = {
    "car": (60, 120, 220),
    "truck": (40, 80, 160),
    "other": (150, 150, 150),
    "pedestrian": (240, 150, 40),
    "cyclist": (200, 80, 200),
}
LOGGED_FUTURE_COLOR = (255, 255, 255)
Y_UP_ENVS: tuple[str, ...] = ("womd", "av2", "replay")  # real logs (and their replay): y up
LOW_PROB, HIGH_PROB = np.array([120, 180, 255]), np.array([255, 60, 30])


def flip_y(xy: np.ndarray, flip: bool = True) -> np.ndarray:
    """World (y down) -> display (y up). The only y flip of the project's rerun output;
    `flip=False` (a y-up real log) only converts to float32."""
    out = np.array(xy, np.float32, copy=True)
    if flip:
        out[..., 1] *= -1.0
    return out


def y_down(scene: Scene) -> bool:
    """Whether the scene's world frame has y down (highway-env) and must be flipped."""
    return scene.env not in Y_UP_ENVS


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
    flip = y_down(scene)
    for k, kind in enumerate(MAP_KINDS):
        rows = np.flatnonzero(road.kind == k)
        strips = [flip_y(road.points[m][road.valid[m]], flip) for m in rows]
        if kind == "stop_sign" and strips:
            rec.log(
                f"world/map/{kind}",
                rr.Points2D(np.concatenate(strips), colors=[MAP_COLORS[kind]], radii=0.8),
                static=True,
            )
            continue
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
    flip = y_down(scene)
    corners = flip_y(
        box_corners(tr.xy, tr.heading, tr.length[:, None], tr.width[:, None]), flip
    )  # (A, T, 5, 2)
    drivers = [DRIVER_LABELS[d] for d in tr.driver]
    logged = all(d == "logged" for d in drivers)
    if logged:  # real logs: colour and label by type
        types = [AGENT_TYPES[k] for k in tr.agent_type]
        base = np.array([TYPE_COLORS[k] for k in types], np.uint8)
        labels = np.array([f"{int(i)} {k}" for i, k in zip(tr.track_id, types)])
    else:
        base = np.array([DRIVER_COLORS.get(d, (150, 150, 150)) for d in drivers], np.uint8)
        labels = np.array([str(int(i)) for i in tr.track_id])
    base[scene.ego] = EGO_COLOR
    ego_xy = flip_y(tr.xy[scene.ego], flip)
    if scene.current_step >= 0:
        record_logged_futures(rec, scene)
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


def record_logged_futures(rec, scene: Scene) -> None:
    """The logged future (current step on) of the SDC, the tracks to predict and the
    interactive pair, static under world/logged/futures."""
    import rerun as rr

    tr, t0 = scene.tracks, scene.current_step
    keep = (tr.role & (ROLE_SDC | ROLE_PREDICT | ROLE_INTEREST)) > 0
    keep[scene.ego] = True
    strips = []
    for a in np.flatnonzero(keep):
        ok = tr.valid[a, t0:]
        if ok.sum() >= 2:
            strips.append(flip_y(tr.xy[a, t0:][ok], y_down(scene)))
    if strips:
        rec.log(
            "world/logged/futures",
            rr.LineStrips2D(strips, colors=[LOGGED_FUTURE_COLOR], radii=0.2, draw_order=1.5),
            static=True,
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
        flip = y_down(scene)
        futures = plan.get("futures")
        if futures is not None and len(futures):
            fut = np.asarray(futures, np.float64)  # (R, T, 2)
            strips = flip_y(
                np.concatenate([np.broadcast_to(start, (len(fut), 1, 2)), fut], 1), flip
            )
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
            strip = flip_y(np.concatenate([start[None], np.asarray(chosen, np.float64)]), flip)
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


def save_scene(path: str | Path, scene: Scene, predictions: dict | None = None) -> Path:
    """Write a logged scene (map, agent boxes, ego history, crash / off-road events, the logged
    futures of a real log, and `scene_predictions` if given) to its own .rrd file."""
    rec = new_recording(str(scene.scene_id), path)
    try:
        record_scene(rec, scene)
        record_events(rec, scene)
        if predictions is not None:
            record_predictions(rec, scene, predictions)
    finally:
        rec.disconnect()
    return Path(path)


def scene_predictions(
    scene: Scene, pretrained: Any, t0: int | None = None, num_rollouts: int = 16, seed: int = 0
) -> dict[str, np.ndarray]:
    """Sample the model at step t0 (default: the scene's current step, else the middle) on the
    ego's window and aggregate its rollouts into joint modes, in the world frame:
    {"step", "agents" (A,) scene agent indices (-1 padding), "xy" (K, A, T, 2), "prob" (K,),
    "valid" (A,)}."""
    import torch

    from motionlm.aggregate import aggregate_batch
    from motionlm.features import from_frame, make_window, stack_windows
    from motionlm.rollout import predict

    if t0 is None:
        t0 = scene.current_step if scene.current_step >= 0 else scene.tracks.num_steps // 2
    feats = pretrained.features
    w = make_window(scene, int(t0), scene.ego, feats)
    model = pretrained.model
    gen = torch.Generator(device=model.device).manual_seed(int(seed))
    pred = predict(model, pretrained.tokenizer, stack_windows([w]), num_rollouts, gen)
    A = pred.xy.shape[2]
    modes = aggregate_batch(pred.xy, pred.agent_valid)
    keep = modes.mode_valid[0]
    return {
        "step": np.int64(t0),
        "agents": w.agent_index[:A],
        "xy": from_frame(modes.xy[0][keep].astype(np.float64), w.origin),
        "prob": modes.prob[0][keep],
        "valid": pred.agent_valid[0],
    }


def record_predictions(rec, scene: Scene, pred: dict[str, np.ndarray]) -> None:
    """Sampled joint modes (from `scene_predictions`) at their step as world/sampled/mode_<k>,
    coloured by mode probability; each mode is one entity so the viewer can hide it."""
    import rerun as rr

    t = int(pred["step"])
    rec.set_time("step", sequence=t)
    rec.set_time("time", duration=t * scene.dt)
    tr, flip = scene.tracks, y_down(scene)
    colors = prob_colors(pred["prob"])
    for k in range(len(pred["prob"])):
        strips = []
        for slot, a in enumerate(pred["agents"]):
            if a < 0 or not pred["valid"][slot]:
                continue
            start = tr.xy[a, t].astype(np.float64)[None]
            strips.append(flip_y(np.concatenate([start, pred["xy"][k, slot]]), flip))
        if strips:
            rec.log(
                f"world/sampled/mode_{k}",
                rr.LineStrips2D(
                    strips,
                    colors=[colors[k]],
                    radii=0.15,
                    labels=[f"p={float(pred['prob'][k]):.2f}"] * len(strips),
                    draw_order=3.0,
                ),
            )
