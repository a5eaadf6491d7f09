"""Open-loop motion-forecasting metrics on logged scenes (Waymo Open Motion style).

    motionlm eval --model runs/ft --open-loop --data data/highway --max-windows 500 --out /tmp/ol
    res = evaluate_open_loop("runs/ft", "data/highway", "/tmp/ol")   # -> /tmp/ol/open_loop.json

Windows: every scene's ego is the centre agent at t0 = history_steps, +2 s, ... while its
whole 8 s future is logged; the model samples R joint rollouts of the A modeled agents,
`aggregate_modes` turns them into K = 6 joint modes with probabilities. A logged scenario
(`Scene.current_step` >= 0: WOMD, AV2) gives one window at t0 = current_step, centred on the
ego (the SDC / AV), whose modeled agents are the ego, then the interactive pair
(ROLE_INTEREST), then the agents to predict (ROLE_PREDICT), then the nearest others.

WOMD-style metrics (`motionlm.eval.motion_metrics`, written to motion_metrics.json / .md and
under "motion_metrics" in open_loop.json): the same modes, tokens decoded to positions at the
2 Hz token rate (3 / 5 / 8 s = token 6 / 10 / 16), ground truth from the scene with its own
validity. "per_agent" scores the modeled agents with ROLE_PREDICT or ROLE_INTEREST (all
modeled agents in a scene without roles); "joint" scores the interactive pair where two of it
are modeled, else the per-agent set (`scored_masks`; the counts are in "joint_agents").
Context agents (window slots past A) enter the overlap test at their logged positions.

The metrics below are this module's own (`window_metrics`, kept for comparison with earlier
runs):

At 3, 5 and 8 s (token indices 5, 9, 15 at 2 Hz) and their mean over the three:
- minADE / minFDE (joint): min over the K modes of the mean over modeled agents (those logged
  at the horizon) of the average / final displacement; `ego_` variants use slot 0 only.
- miss rate (joint): no mode has *every* modeled agent within the lateral / longitudinal
  thresholds (1.0/2.0 m at 3 s, 1.8/3.6 at 5 s, 3.0/6.0 at 8 s) in that agent's logged heading
  frame at the horizon; thresholds are scaled by 0.5 below 1.4 m/s rising linearly to 1.0 at
  11 m/s of the agent's speed at t0 (Waymo's scaling).
- overlap rate: the most likely joint mode has two modeled agents whose boxes intersect at the
  same step (exact oriented-box SAT test; headings from the mode's own displacements, box sizes
  from the log). `logged_overlap_rate` is the same test on the logged futures (a floor: only
  real crashes overlap).

Lead response (`lead_response`): the car ahead of the ego is moved to 40 / 20 / 10 / 5 m
and the ego's predicted 2 s mean speed is reported per gap: a direct check that the model
reacts to the car it follows (the logged data hardly ever shows close following, so a low
NLL does not imply it).

Closing response (`closing_response`): on logged windows where a good driver is 8-35 m behind
a car it closes on at > 4 m/s, the predicted mean speed change over 2 s against the logged
one (the probe above moves a car without the rest of the scene that goes with it; these are
the real states).

Joint vs marginal decoding: the marginal run uses the same weights with cross-agent attention
removed (`ModelConfig.marginal`, a mask-only switch, so the checkpoint loads unchanged). A
model trained jointly then runs out of its training regime, which is the point of the
comparison (MotionLM reports a 38% higher overlap rate for marginal decoding). Exported
models have no such switch: only joint results are reported, and the JSON says so.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from motionlm import geometry, lanes
from motionlm.agent.policy import OPEN_LOOP_TOP_P
from motionlm.config import save_json
from motionlm.eval.motion_metrics import (
    HORIZONS_S,
    MISS_THRESHOLDS,
    MotionInputs,
    boxes_overlap,
    concat_inputs,
    metrics_markdown,
    motion_metrics,
    speed_scale,
)
from motionlm.eval.viz import box_corners
from motionlm.features import (
    FeatureConfig,
    Window,
    closing_windows,
    make_window,
    stack_windows,
    to_frame,
)
from motionlm.scene import ROLE_INTEREST, ROLE_PREDICT, Scene, wrap_angle

log = logging.getLogger(__name__)

Predictor = Callable[[dict[str, np.ndarray]], np.ndarray]  # batch -> xy (B, R, A, T, 2)

# Roles modeled first after the centre agent in a real log's window (`modeled_priority`).
PRIORITY_ROLES: tuple[int, ...] = (ROLE_INTEREST, ROLE_PREDICT)


def _headings(xy: np.ndarray, start_xy: np.ndarray, start_heading: np.ndarray) -> np.ndarray:
    """(..., A, T) headings from displacements along xy (..., A, T, 2); start heading at rest."""
    prev = np.concatenate([start_xy[..., None, :], xy[..., :-1, :]], axis=-2)
    d = xy - prev
    h = np.arctan2(d[..., 1], d[..., 0])
    moving = np.linalg.norm(d, axis=-1) > 0.2  # < 0.4 m/s at 2 Hz: keep the last heading
    out = np.empty_like(h)
    last = np.broadcast_to(start_heading, h.shape[:-1]).copy()
    for t in range(h.shape[-1]):  # T = 16 steps
        last = np.where(moving[..., t], h[..., t], last)
        out[..., t] = last
    return out


def window_metrics(
    modes_xy: np.ndarray,  # (K, A, T, 2) window frame
    mode_valid: np.ndarray,  # (K,) bool
    w: Window,
    token_dt: float,
) -> dict[str, float]:
    """Open-loop metrics of one window (NaN where no modeled agent is logged at a horizon)."""
    A = modes_xy.shape[1]
    gt, gv = w.future_xy[:A].astype(np.float64), w.future_valid[:A]  # (A, T, 2), (A, T)
    present = w.start_valid[:A]
    gv = gv & present[:, None]
    d = np.linalg.norm(modes_xy.astype(np.float64) - gt[None], axis=-1)  # (K, A, T)
    kv = mode_valid.astype(bool)
    speed0 = np.linalg.norm(w.agent_feat[:A, -1, 4:6], axis=-1)  # (A,)
    out: dict[str, float] = {}
    for hs in HORIZONS_S:
        h = round(hs / token_dt) - 1
        tag = f"{hs:g}s"
        agents = gv[:, h]  # (A,) logged at the horizon
        if not agents.any() or h >= gt.shape[1]:
            for k in ("minADE", "minFDE", "miss_rate", "ego_minADE", "ego_minFDE"):
                out[f"{k}_{tag}"] = math.nan
            continue
        steps = gv[:, : h + 1]  # (A, h+1)
        ade = (d[:, :, : h + 1] * steps).sum(-1) / np.maximum(steps.sum(-1), 1)  # (K, A)
        fde = d[:, :, h]  # (K, A)
        big = np.where(kv, 0.0, np.inf)  # padding modes never win
        j_ade = ade[:, agents].mean(-1) + big  # (K,)
        j_fde = fde[:, agents].mean(-1) + big
        out[f"minADE_{tag}"] = float(j_ade.min())
        out[f"minFDE_{tag}"] = float(j_fde.min())
        if agents[0]:
            out[f"ego_minADE_{tag}"] = float((ade[:, 0] + big).min())
            out[f"ego_minFDE_{tag}"] = float((fde[:, 0] + big).min())
        else:
            out[f"ego_minADE_{tag}"] = out[f"ego_minFDE_{tag}"] = math.nan
        # Miss: errors in each agent's logged heading frame at the horizon.
        hd = w.future_heading[:A, h].astype(np.float64)  # (A,)
        err = modes_xy[:, :, h].astype(np.float64) - gt[None, :, h]  # (K, A, 2)
        c, s = np.cos(hd), np.sin(hd)
        lon = np.abs(c * err[..., 0] + s * err[..., 1])
        lat = np.abs(-s * err[..., 0] + c * err[..., 1])
        lat_t, lon_t = MISS_THRESHOLDS[hs]
        scale = speed_scale(speed0)
        hit = (lat <= lat_t * scale) & (lon <= lon_t * scale)  # (K, A)
        joint_hit = (hit | ~agents[None]).all(-1) & kv  # (K,)
        out[f"miss_rate_{tag}"] = float(not joint_hit.any())
    # Overlap of the most likely joint mode among modeled agents present at t0.
    size = w.agent_feat[:A, -1, 6:8].astype(np.float64)  # (A, 2) length, width
    idx = np.flatnonzero(present)
    out["overlap"] = _overlap(modes_xy[0].astype(np.float64), None, w, size, idx)
    out["logged_overlap"] = _overlap(gt, gv, w, size, idx)
    return out


def _overlap(xy: np.ndarray, valid: np.ndarray | None, w: Window, size: np.ndarray, idx) -> float:
    if len(idx) < 2:
        return 0.0
    A = xy.shape[0]
    head = _headings(xy, w.start_xy[:A].astype(np.float64), w.start_heading[:A].astype(np.float64))
    corners = box_corners(xy, head, size[:, 0, None], size[:, 1, None])[..., :4, :]  # (A, T, 4, 2)
    i, j = np.triu_indices(len(idx), 1)
    ai, aj = idx[i], idx[j]
    ov = boxes_overlap(corners[ai], corners[aj])  # (pairs, T)
    if valid is not None:
        ov &= valid[ai] & valid[aj]
    return float(ov.any())


def modeled_priority(scene: Scene) -> list[int]:
    """Agents a real log asks about, in the order they are modeled after the ego: the
    interactive pair (ROLE_INTEREST), then the agents to predict (ROLE_PREDICT: WOMD
    tracks_to_predict, AV2 scored tracks), each group in track order."""
    role = np.asarray(scene.tracks.role)
    out: list[int] = []
    for flag in PRIORITY_ROLES:
        out += [int(a) for a in np.flatnonzero(role & flag) if int(a) not in out]
    return [a for a in out if a != scene.ego]


@dataclass(frozen=True)
class WindowTruth:
    """What the motion metrics need of a window beyond the Window itself, cut from the scene
    in the window frame: the logged futures of the A modeled agents at the token rate (with
    the log's own validity, gaps kept), their boxes, types, roles and speed at t0, and the
    logged futures of the context agents (for the overlap test)."""

    gt_xy: np.ndarray  # (A, T, 2)
    gt_heading: np.ndarray  # (A, T)
    gt_valid: np.ndarray  # (A, T) bool
    speed: np.ndarray  # (A,) |speed| at t0
    length: np.ndarray  # (A,)
    width: np.ndarray  # (A,)
    agent_type: np.ndarray  # (A,) AGENT_TYPES index
    role: np.ndarray  # (A,) ROLE_* flags
    ctx_xy: np.ndarray  # (C, T, 2) context agents (window slots A..N-1)
    ctx_heading: np.ndarray  # (C, T)
    ctx_valid: np.ndarray  # (C, T) bool
    ctx_length: np.ndarray  # (C,)
    ctx_width: np.ndarray  # (C,)


def window_truth(scene: Scene, w: Window, t0: int, cfg: FeatureConfig) -> WindowTruth:
    """The `WindowTruth` of window w cut from `scene` at step t0 (see `make_window`)."""
    tr = scene.tracks
    A, k, T = cfg.num_modeled, cfg.steps_per_token, cfg.future_tokens
    idx = w.agent_index
    present = idx >= 0
    safe = np.where(present, idx, 0)
    fut_t = t0 + k * np.arange(1, T + 1)
    ok_t = fut_t < tr.num_steps
    ft = np.clip(fut_t, 0, tr.num_steps - 1)
    xy = to_frame(tr.xy[safe][:, ft].astype(np.float64), w.origin)  # (N, T, 2)
    hd = wrap_angle(tr.heading[safe][:, ft].astype(np.float64) - w.origin[2])
    valid = tr.valid[safe][:, ft] & ok_t[None] & present[:, None]
    xy = xy * valid[..., None]
    hd = hd * valid
    L = np.where(present, tr.length[safe], 0.0)
    W = np.where(present, tr.width[safe], 0.0)
    return WindowTruth(
        gt_xy=xy[:A],
        gt_heading=hd[:A],
        gt_valid=valid[:A],
        speed=np.where(present[:A], np.abs(tr.speed[safe[:A], t0]), 0.0),
        length=L[:A],
        width=W[:A],
        agent_type=np.where(present[:A], tr.agent_type[safe[:A]], 0).astype(np.int64),
        role=np.where(present[:A], tr.role[safe[:A]], 0).astype(np.int64),
        ctx_xy=xy[A:],
        ctx_heading=hd[A:],
        ctx_valid=valid[A:],
        ctx_length=L[A:],
        ctx_width=W[A:],
    )


def scored_masks(w: Window, truth: WindowTruth) -> tuple[np.ndarray, np.ndarray, str]:
    """(per_agent (A,), joint (A,), joint_source) masks of the modeled agents to score.

    per_agent: the modeled agents with ROLE_PREDICT or ROLE_INTEREST when the window has
    any (a real log's agents to predict), else every modeled agent present at t0 (simulated
    scenes carry no roles). joint: the interactive pair (ROLE_INTEREST) when at least two of
    it are modeled ("interest"), else the per-agent set ("scored")."""
    A = truth.role.shape[0]
    present = w.start_valid[:A]
    asked = present & ((truth.role & (ROLE_PREDICT | ROLE_INTEREST)) > 0)
    per = asked if asked.any() else present.copy()
    pair = present & ((truth.role & ROLE_INTEREST) > 0)
    if pair.sum() >= 2:
        return per, pair, "interest"
    return per, per, "scored"


def motion_inputs(
    modes_xy: np.ndarray,  # (K, A, T, 2)
    prob: np.ndarray,  # (K,)
    mode_valid: np.ndarray,  # (K,)
    w: Window,
    truth: WindowTruth,
    mask: np.ndarray,  # (A,)
    token_dt: float,
) -> MotionInputs:
    """One window's `MotionInputs` (B = 1) for the agents in `mask`."""
    A = modes_xy.shape[1]
    return MotionInputs(
        pred_xy=np.asarray(modes_xy, np.float64)[None],
        pred_prob=np.asarray(prob, np.float64)[None],
        gt_xy=truth.gt_xy[None],
        gt_valid=truth.gt_valid[None],
        gt_heading=truth.gt_heading[None],
        current_xy=w.start_xy[None, :A].astype(np.float64),
        current_heading=w.start_heading[None, :A].astype(np.float64),
        current_speed=truth.speed[None].astype(np.float64),
        current_valid=w.start_valid[None, :A].copy(),
        length=truth.length[None].astype(np.float64),
        width=truth.width[None].astype(np.float64),
        agent_type=truth.agent_type[None],
        agent_mask=np.asarray(mask, bool)[None],
        mode_valid=np.asarray(mode_valid, bool)[None],
        ctx_xy=truth.ctx_xy[None],
        ctx_heading=truth.ctx_heading[None],
        ctx_valid=truth.ctx_valid[None],
        ctx_length=truth.ctx_length[None].astype(np.float64),
        ctx_width=truth.ctx_width[None].astype(np.float64),
        steps_per_second=1.0 / token_dt,
    )


def _windows(
    ds: Any, cfg: FeatureConfig, max_windows: int, stride_steps: int
) -> Iterator[tuple[Window, WindowTruth]]:
    """Windows of a dataset with their truth. A logged scenario (current_step >= 0: WOMD,
    AV2) gives one window at t0 = current_step centred on the ego, modeling the agents of
    `modeled_priority` first; a simulated scene gives one every `stride_steps` from
    history_steps while the ego's whole future is logged."""
    n = 0
    for i in range(len(ds)):
        sc = ds[i]
        T = sc.tracks.num_steps
        if sc.current_step >= 0:
            starts, prio = [int(sc.current_step)], modeled_priority(sc)
        else:
            starts, prio = list(range(cfg.history_steps, T - cfg.future_steps, stride_steps)), []
        for t0 in starts:
            if not sc.tracks.valid[sc.ego, t0]:
                continue
            w = make_window(sc, t0, sc.ego, cfg, prio)
            if sc.current_step < 0 and not w.future_valid[0, -1]:
                continue
            yield w, window_truth(sc, w, t0, cfg)
            n += 1
            if n >= max_windows:
                return


def _eager_predictors(
    spec: str | Path, num_rollouts: int, seed: int, temperature: float, top_p: float
) -> tuple[dict[str, Predictor], FeatureConfig, Any, str | None]:
    import torch

    from motionlm.checkpoint import load_pretrained
    from motionlm.model import MotionLM
    from motionlm.rollout import predict

    pre = load_pretrained(spec)
    models = {"joint": pre.model}
    note = None
    if getattr(pre.model_cfg, "marginal", False):
        models = {"marginal": pre.model}
        note = "the checkpoint is a marginal model: joint decoding is not available"
    else:
        marg = MotionLM(dataclasses.replace(pre.model_cfg, marginal=True))
        marg.load_state_dict(pre.model.state_dict(), strict=True)
        models["marginal"] = marg.eval()
    out: dict[str, Predictor] = {}
    for name, m in models.items():
        gen = torch.Generator(device=m.device).manual_seed(seed)

        def fn(batch, m=m, gen=gen):
            return predict(
                m, pre.tokenizer, batch, num_rollouts, gen, temperature=temperature, top_p=top_p
            ).xy

        out[name] = fn
    return out, pre.features, pre, note


def _exported_predictors(
    spec: str | Path, num_rollouts: int, seed: int, temperature: float, top_p: float
) -> tuple[dict[str, Predictor], FeatureConfig, Any, str | None]:
    from motionlm.runtime import as_generator, load_exported

    model = load_exported(spec)
    rng = as_generator(seed)

    def fn(batch):
        return model.predict(batch, num_rollouts, rng, temperature, 0, top_p).xy

    note = "exported models have no cross-agent attention switch: joint decoding only"
    return {"joint": fn}, model.feature_config, model, note


LEAD_CLOSING_M_S: tuple[float, ...] = (0.0, 5.0)  # m/s: lead speed = own - closing
LEAD_GAPS_M: tuple[float, ...] = (40.0, 20.0, 10.0, 5.0)


def lead_in_lane(w: Window) -> int:
    """Slot of the centre agent's lead at t0 (`motionlm.lanes`: the nearest agent ahead along
    its lane, as the model sees it), or -1."""
    return int(lanes.window_lanes(w)["index"][0])


def moved_lead(
    w: Window,
    slot: int,
    gap_m: float,
    closing_m_s: float | None = None,
    dt: float = 0.1,
    token_dt: float = 0.5,
) -> Window:
    """The window with agent `slot` shifted along x (its whole history) so that its centre is
    `gap_m` + the two half lengths ahead of the centre agent: a bumper-to-bumper gap of gap_m.

    closing_m_s: also set the car's speed to the centre agent's speed minus closing_m_s
    (along x, history rewritten consistently backwards from its current position; `dt` is
    the history step, `token_dt` the tokenizer's step for prev_xy), i.e. the centre agent
    approaches it at closing_m_s."""
    x = geometry.centre_distance(gap_m, w.agent_feat[0, -1, 6], w.agent_feat[slot, -1, 6])
    dx = np.float32(x - w.start_xy[slot, 0])
    feat = w.agent_feat.copy()
    feat[slot, :, 0] += dx * w.agent_valid[slot]
    start, prev = w.start_xy.copy(), w.prev_xy.copy()
    start[slot, 0] += dx
    prev[slot, 0] += dx
    if closing_m_s is not None:
        H = feat.shape[1]
        v_new = max(0.0, float(np.hypot(*w.agent_feat[0, -1, 4:6])) - float(closing_m_s))
        dv = np.float32(float(feat[slot, -1, 4]) - v_new)  # speed removed along x
        back = np.arange(H - 1, -1, -1, dtype=np.float32) * np.float32(dt)  # (H,) s before t0
        feat[slot, :, 0] += dv * back * w.agent_valid[slot]
        feat[slot, :, 4] -= dv * w.agent_valid[slot]
        prev[slot, 0] += dv * np.float32(token_dt)
    return dataclasses.replace(w, agent_feat=feat, start_xy=start, prev_xy=prev)


def lead_response(
    windows: list[Window],
    predictor: Predictor,
    token_dt: float,
    gaps_m: tuple[float, ...] = LEAD_GAPS_M,
    horizon_s: float = 2.0,
    max_windows: int = 64,
    batch_size: int = 8,
    closing_m_s: tuple[float, ...] = LEAD_CLOSING_M_S,
    dt: float = 0.1,
) -> dict[str, Any]:
    """Does the model react to the car ahead? In windows that have one, the car ahead of the
    centre agent is moved to each bumper gap (its own speed and history unchanged, everything
    else as logged) and the centre agent's predicted mean speed over the first `horizon_s` is
    averaged over rollouts and windows. An IDM-like driver slows down sharply at 5 m; a model
    that ignores other agents predicts the same speed at every gap.
    Second probe ("closing"): the car ahead is also given the centre agent's speed minus each
    of `closing_m_s` (0 = same speed) and the same speed is read at each gap: in the data, good
    drivers 20-45 m behind a car they close on at > 5 m/s slow by 2-5 m/s within 2 s.
    Returns {"windows", "current_speed", "speed_by_gap_m": {gap: m/s}, "slowdown_m_s",
    "closing": {closing: {gap: m/s}}} where slowdown = speed at the largest gap - speed at the
    smallest (logged lead speed)."""
    k = max(1, round(horizon_s / token_dt))
    picked = [(w, s) for w in windows if (s := lead_in_lane(w)) >= 0][:max_windows]
    out: dict[str, Any] = {"windows": len(picked), "horizon_s": k * token_dt}
    if not picked:
        return out

    def mean_speed(closing: float | None, g: float) -> float:
        vals = []
        for b in range(0, len(picked), batch_size):
            chunk = [
                moved_lead(w, s, g, closing, dt, token_dt) for w, s in picked[b : b + batch_size]
            ]
            xy = np.asarray(predictor(stack_windows(chunk)))  # (B, R, A, T, 2), frame origin
            vals.append(np.linalg.norm(xy[:, :, 0, k - 1], axis=-1).mean(axis=1) / (k * token_dt))
        return float(np.concatenate(vals).mean())

    speed = {f"{g:g}": mean_speed(None, g) for g in gaps_m}
    out["current_speed"] = float(np.mean([np.hypot(*w.agent_feat[0, -1, 4:6]) for w, _ in picked]))
    out["speed_by_gap_m"] = speed
    out["slowdown_m_s"] = speed[f"{max(gaps_m):g}"] - speed[f"{min(gaps_m):g}"]
    out["closing"] = {f"{c:g}": {f"{g:g}": mean_speed(c, g) for g in gaps_m} for c in closing_m_s}
    return out


def closing_response(
    windows: list[Window],
    predictor: Predictor,
    token_dt: float,
    horizon_s: float = 2.0,
    horizons_s: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0),
) -> dict[str, Any]:
    """On `closing_windows`: the centre agent's mean speed change over the first `horizon_s`
    (distance covered / horizon - current speed), logged vs predicted (mean over rollouts).
    ratio = predicted / logged: 1 brakes like the data, 0 ignores the car ahead.

    `by_horizon` repeats it for each of `horizons_s` (from the same rollouts): the ego executes
    only the first 0.5 s of a plan, so a model whose ratio grows with the horizon plans to
    brake later than the data does."""
    out: dict[str, Any] = {
        "windows": len(windows),
        "horizon_s": max(1, round(horizon_s / token_dt)) * token_dt,
    }
    if not windows:
        return out
    v0 = np.array([np.hypot(*w.agent_feat[0, -1, 4:6]) for w in windows])
    xy = np.concatenate(
        [
            np.asarray(predictor(stack_windows(windows[b : b + 8])))[:, :, 0]  # (B, R, T, 2)
            for b in range(0, len(windows), 8)
        ]
    )
    T = xy.shape[2]

    def at(h: float) -> dict[str, Any]:
        k = min(max(1, round(h / token_dt)), T)
        logged = np.array([np.hypot(*w.future_xy[0, k - 1]) for w in windows]) / (k * token_dt)
        pred = np.linalg.norm(xy[:, :, k - 1], axis=-1).mean(axis=1) / (k * token_dt)
        dl, dp = float((logged - v0).mean()), float((pred - v0).mean())
        return {"logged_dv_m_s": dl, "predicted_dv_m_s": dp, "ratio": dp / dl if dl else None}

    main = at(horizon_s)
    out["current_speed"] = float(v0.mean())
    out.update(main)
    out["by_horizon"] = {f"{h:g}": at(h) for h in horizons_s}
    return out


def evaluate_open_loop(
    model_spec: str | Path,
    data_dir: str | Path,
    out_dir: str | Path | None = None,
    max_windows: int = 500,
    num_rollouts: int = 16,
    num_modes: int = 6,
    seed: int = 0,
    temperature: float = 1.0,
    top_p: float = OPEN_LOOP_TOP_P,
    batch_size: int = 8,
    stride_s: float = 2.0,
) -> dict[str, Any]:
    """Open-loop metrics of a checkpoint (or export dir) on a dataset; writes open_loop.json."""
    from motionlm.aggregate import aggregate_modes
    from motionlm.dataset import Dataset

    if max_windows < 1:
        raise ValueError(f"--max-windows must be >= 1, got {max_windows}")
    if num_rollouts < num_modes:
        raise ValueError(f"--rollouts={num_rollouts} must be >= num_modes={num_modes}")
    ds = Dataset(data_dir)
    exported = (Path(model_spec) / "export.json").is_file()
    make = _exported_predictors if exported else _eager_predictors
    predictors, cfg, pre, note = make(model_spec, num_rollouts, seed, temperature, top_p)
    if not exported:
        from motionlm.checkpoint import check_dataset_compatible

        check_dataset_compatible(pre, float(ds.info.get("dt", cfg.dt)), str(data_dir))
    stride = max(1, round(stride_s / cfg.dt))
    pairs = list(_windows(ds, cfg, max_windows, stride))
    if not pairs:
        raise ValueError(
            f"{data_dir}: no window with a fully logged {cfg.future_tokens * cfg.token_dt:g} s "
            "ego future (scenes too short?), and no logged scenario whose ego is valid at its "
            "current step"
        )
    windows = [w for w, _ in pairs]
    results: dict[str, Any] = {}
    motion: dict[str, Any] = {}
    t_start = time.perf_counter()
    for name, fn in predictors.items():
        rows = []
        per_parts: list[MotionInputs] = []
        joint_parts: list[MotionInputs] = []
        sources = {"interest": 0, "scored": 0}
        for b in range(0, len(pairs), batch_size):
            chunk = pairs[b : b + batch_size]
            xy = np.asarray(fn(stack_windows([w for w, _ in chunk])))  # (B, R, A, T, 2)
            A = xy.shape[2]
            for k, (w, truth) in enumerate(chunk):
                valid = w.future_valid[:A] & w.start_valid[:A, None]  # (A, T)
                modes = aggregate_modes(xy[k], valid, num_modes)
                rows.append(window_metrics(modes.xy, modes.mode_valid, w, cfg.token_dt))
                per, joint, source = scored_masks(w, truth)
                sources[source] += 1
                args = (modes.xy, modes.prob, modes.mode_valid, w, truth)
                per_parts.append(motion_inputs(*args, per, cfg.token_dt))
                joint_parts.append(motion_inputs(*args, joint, cfg.token_dt))
        results[name] = _summarise(rows)
        log.info("open loop (%s): %s", name, {k: round(v, 3) for k, v in results[name].items()})
        motion[name] = _motion_results(per_parts, joint_parts, sources)
    results["motion_metrics"] = motion
    first = next(iter(predictors))
    results["lead_response"] = lead_response(windows, predictors[first], cfg.token_dt, dt=cfg.dt)
    results["lead_response"]["decoding"] = first
    log.info("lead response: %s", results["lead_response"])
    results["closing_response"] = closing_response(
        closing_windows(ds, cfg), predictors[first], cfg.token_dt
    )
    results["closing_response"]["decoding"] = first
    log.info("closing response: %s", results["closing_response"])
    out: dict[str, Any] = {
        "windows": len(windows),
        **results,
        "config": {
            "model": str(model_spec),
            "data": str(data_dir),
            "num_rollouts": num_rollouts,
            "num_modes": num_modes,
            "seed": seed,
            "temperature": temperature,
            "top_p": top_p,
            "stride_s": stride_s,
            "horizons_s": list(HORIZONS_S),
            "wall_s": time.perf_counter() - t_start,
        },
    }
    if note:
        out["note"] = note
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        save_json(_nan_to_none(_json_keys(out)), Path(out_dir) / "open_loop.json")
        write_motion_metrics(motion, out_dir, out["config"])
    return out


def _motion_results(
    per_parts: list[MotionInputs], joint_parts: list[MotionInputs], sources: dict[str, int]
) -> dict[str, Any]:
    """`motion_metrics` of the per-agent and joint selections of every window, in one dict:
    {"joint", "per_agent", "per_agent_by_type", "buckets", "joint_agents"}."""
    per = motion_metrics(concat_inputs(per_parts))
    joint = motion_metrics(concat_inputs(joint_parts))
    return {
        "joint": joint["joint"],
        "per_agent": per["per_agent"],
        "per_agent_by_type": per["per_agent_by_type"],
        "buckets": {"joint": joint["buckets"]["joint"], "per_agent": per["buckets"]["per_agent"]},
        "joint_agents": {
            "windows_scoring_the_interactive_pair": sources["interest"],
            "windows_scoring_every_scored_agent": sources["scored"],
        },
    }


def _json_keys(obj: Any) -> Any:
    """Horizon keys as "3" / "5" / "8" (seconds) for JSON."""
    if isinstance(obj, dict):
        return {(f"{k:g}" if isinstance(k, float) else k): _json_keys(v) for k, v in obj.items()}
    return obj


def write_motion_metrics(
    motion: dict[str, Any], out_dir: str | Path, config: dict[str, Any] | None = None
) -> tuple[Path, Path]:
    """Write motion_metrics.json ({decoding: results}, horizons as "3"/"5"/"8" s keys, NaN as
    null) and motion_metrics.md (tables per decoding) into out_dir; returns both paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    body = {"metrics": motion, "config": config or {}}
    jp, mp = out / "motion_metrics.json", out / "motion_metrics.md"
    save_json(_nan_to_none(_json_keys(body)), jp)
    md = ["# Motion metrics (WOMD style, see motionlm.eval.motion_metrics)\n"]
    md += [metrics_markdown(res, title=f"{name} decoding") for name, res in motion.items()]
    mp.write_text("\n".join(md))
    return jp, mp


def _summarise(rows: list[dict[str, float]]) -> dict[str, float]:
    keys = rows[0].keys()
    s = {}
    for k in keys:
        v = np.array([r[k] for r in rows], np.float64)
        v = v[np.isfinite(v)]
        name = {"overlap": "overlap_rate", "logged_overlap": "logged_overlap_rate"}.get(k, k)
        s[name] = float(v.mean()) if v.size else math.nan
    for k in ("minADE", "minFDE", "miss_rate"):
        vals = [
            s[f"{k}_{h:g}s"] for h in HORIZONS_S if math.isfinite(s.get(f"{k}_{h:g}s", math.nan))
        ]
        s[k] = float(np.mean(vals)) if vals else math.nan
    return s


def _nan_to_none(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
