"""Waymo Open Motion (WOMD) style open-loop prediction metrics, in plain numpy.

    from motionlm.eval.motion_metrics import MotionInputs, motion_metrics, metrics_markdown
    res = motion_metrics(MotionInputs(pred_xy=..., pred_prob=..., gt_xy=..., ...))
    res["joint"][8.0]["minFDE"], res["per_agent"][3.0]["mAP"], res["per_agent_by_type"]["car"]
    print(metrics_markdown(res))          # one table per group: rows horizons, columns metrics

What is scored. B scenes, K joint modes of A agents over T steps at `steps_per_second` (2 Hz:
step i is t0 + (i + 1) / 2 s), horizons 3, 5, 8 s = step indices 5, 9, 15. An agent is
*eligible* at a horizon when it is in `agent_mask`, valid at the current step and its ground
truth is valid at the horizon's step (WOMD also drops an object from a horizon whose final
step is not logged). Padding modes (`mode_valid` False) never count.

- minADE / minFDE. Per agent and mode: the mean displacement over the valid ground-truth
  steps up to the horizon (invalid steps excluded, not zero-filled) / the displacement at the
  horizon step. "per_agent": for every eligible agent, the minimum over modes (the marginal
  minimum: each agent may pick a different joint mode). "joint": for every scene, the minimum
  over modes of the *mean over its eligible agents* (WOMD's interactive minADE: one mode must
  explain the whole scene).
- miss rate. The error at the horizon step in the agent's ground-truth heading frame at that
  step is a hit when |lateral| <= lat * s and |longitudinal| <= lon * s, (lat, lon) =
  (1.0, 2.0) m at 3 s, (1.8, 3.6) at 5 s, (3.0, 6.0) at 8 s, s = `speed_scale` of the agent's
  speed at the current step (0.5 below 1.4 m/s, 1.0 above 11 m/s, linear in between). Per
  agent: a miss when no mode hits. Joint: a miss when no single mode hits every eligible agent.
- overlap rate. The most likely valid mode (largest `pred_prob`) is laid out as boxes
  (length x width, heading from consecutive predicted positions, see `predicted_headings`);
  an agent overlaps when its box intersects, at some step up to the horizon, the box of
  another agent of the same mode (at its predicted position) or of a context agent (at its
  logged position), at steps where both ground truths are valid. Per agent: its own boxes;
  joint: any eligible agent of the scene. Rotated rectangles are tested by separating axes.
  logged overlap rate: the same test on the logged futures and headings (not a WOMD metric:
  the floor a perfect prediction would get, nonzero where logged boxes touch).
- mAP. Every eligible ground truth (an agent, or a scene for "joint") falls in one of 8
  shape buckets (`BUCKETS`, `classify_trajectories`). Its K modes are predictions scored by
  `pred_prob`; a mode is a true positive if it is a hit (as in the miss rate) and the
  highest-scored hit of that ground truth, otherwise a false positive. Per bucket,
  predictions of all scenes are sorted by score (stable: equal scores keep input order),
  precision / recall are accumulated (recall over the bucket's number of ground truths),
  precision is interpolated (the maximum precision at this or any higher recall) and AP is
  the area under that step curve; mAP is the mean AP over the buckets that have a ground
  truth. soft mAP: the same with the extra hits of a ground truth left out instead of counted
  as false positives (WOMD's soft mAP ignores such duplicates).

What differs from the official implementation (waymo_open_dataset/metrics/motion_metrics):
- Steps: predictions and ground truth are both at `steps_per_second` (2 Hz for our tokens);
  WOMD takes 2 Hz predictions too but reads the 10 Hz ground truth, so our ADE averages the
  same 2 Hz steps, while the bucket classification uses the 2 Hz ground truth, not 10 Hz.
- Bucket classifier: the thresholds are WOMD's published ones (stationary: max(start, end
  speed) < 2 m/s and displacement < 5 m; straight: |heading change| < pi/6, then |lateral
  displacement| < 5 m is straight, more is straight-left / straight-right; a heading change
  below -pi/6 with negative lateral displacement is a right turn, else a left turn; either
  is a U-turn when the longitudinal displacement is below -5 m), measured from the current
  state to the last valid ground-truth step in the current heading frame. The end speed is
  the finite difference of the last two valid ground-truth positions (WOMD reads the logged
  velocity). Left is +y (real logs, y up); in highway-env's y-down frame left and right swap.
- Joint mAP buckets a scene by its first eligible agent (slot order); WOMD's interactive
  breakdown may differ. Scores are the joint mode probabilities as given: no score threshold
  and no re-normalisation; duplicates are not suppressed (the caller's NMS / k-means did that).
- Overlap: only the agents given (modeled + `ctx_*` context) are tested, not every object of
  the scene; a predicted agent is tested only at steps where its ground truth is valid.
- Per-type results break down the per-agent group by `motionlm.scene.AGENT_TYPES` names
  (WOMD reports vehicle / pedestrian / cyclist).
- Scenes and agents are averaged with equal weight over everything passed in (WOMD averages
  per object type first, then over types, for its headline number).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from motionlm.geometry import box_corners, boxes_overlap
from motionlm.scene import AGENT_TYPES, wrap_angle

HORIZONS_S: tuple[float, ...] = (3.0, 5.0, 8.0)
# WOMD miss thresholds: horizon (s) -> (lateral, longitudinal) metres before speed scaling.
MISS_THRESHOLDS: dict[float, tuple[float, float]] = {
    3.0: (1.0, 2.0),
    5.0: (1.8, 3.6),
    8.0: (3.0, 6.0),
}
SPEED_SCALE_LOW_M_S = 1.4  # at or below: scale 0.5
SPEED_SCALE_HIGH_M_S = 11.0  # at or above: scale 1.0

BUCKETS: tuple[str, ...] = (
    "stationary",
    "straight",
    "straight_left",
    "straight_right",
    "left_u_turn",
    "left_turn",
    "right_u_turn",
    "right_turn",
)
# WOMD's trajectory-type thresholds (motion_metrics_utils).
STATIONARY_MAX_SPEED_M_S = 2.0
STATIONARY_MAX_DISPLACEMENT_M = 5.0
STRAIGHT_MAX_LATERAL_M = 5.0
STRAIGHT_MAX_HEADING_CHANGE = math.pi / 6
U_TURN_MAX_LONGITUDINAL_M = -5.0

MIN_HEADING_STEP_M = 0.2  # predicted headings: shorter steps keep the previous heading

METRIC_KEYS: tuple[str, ...] = (
    "minADE",
    "minFDE",
    "miss_rate",
    "overlap_rate",
    "logged_overlap_rate",
    "mAP",
    "soft_mAP",
)


class MotionMetricsError(ValueError):
    """Inputs of the motion metrics have the wrong shape or values. The message names the field."""


@dataclass(frozen=True)
class MotionInputs:
    """Predictions and ground truth of B scenes, all in one frame per scene (metres, radians).

    Step i of the T steps is t0 + (i + 1) / steps_per_second; the current step t0 is given
    separately (`current_*`)."""

    pred_xy: np.ndarray  # (B, K, A, T, 2) joint modes
    pred_prob: np.ndarray  # (B, K) mode confidences (sum to 1 over the valid modes)
    gt_xy: np.ndarray  # (B, A, T, 2) logged future positions
    gt_valid: np.ndarray  # (B, A, T) bool
    gt_heading: np.ndarray  # (B, A, T) logged future headings
    current_xy: np.ndarray  # (B, A, 2) positions at t0
    current_heading: np.ndarray  # (B, A) headings at t0
    current_speed: np.ndarray  # (B, A) speeds at t0 (m/s; the sign is ignored)
    current_valid: np.ndarray  # (B, A) bool, logged at t0
    length: np.ndarray  # (B, A) box length, metres
    width: np.ndarray  # (B, A) box width, metres
    agent_type: np.ndarray  # (B, A) int, index into motionlm.scene.AGENT_TYPES
    agent_mask: np.ndarray  # (B, A) bool, agents to score
    mode_valid: np.ndarray | None = None  # (B, K) bool; None: every mode is real
    ctx_xy: np.ndarray | None = None  # (B, N, T, 2) logged futures of context (not predicted)
    ctx_heading: np.ndarray | None = None  # (B, N, T)
    ctx_valid: np.ndarray | None = None  # (B, N, T) bool
    ctx_length: np.ndarray | None = None  # (B, N)
    ctx_width: np.ndarray | None = None  # (B, N)
    steps_per_second: float = 2.0
    horizons_s: tuple[float, ...] = HORIZONS_S

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """(B, K, A, T)."""
        B, K, A, T, _ = self.pred_xy.shape
        return B, K, A, T

    def validate(self) -> MotionInputs:
        """Check every field's shape, dtype kind and finiteness; raises MotionMetricsError."""
        p = np.asarray(self.pred_xy)
        if p.ndim != 5 or p.shape[-1] != 2:
            raise MotionMetricsError(f"MotionInputs.pred_xy must be (B, K, A, T, 2), got {p.shape}")
        B, K, A, T, _ = p.shape
        want = {
            "pred_xy": (B, K, A, T, 2),
            "pred_prob": (B, K),
            "gt_xy": (B, A, T, 2),
            "gt_valid": (B, A, T),
            "gt_heading": (B, A, T),
            "current_xy": (B, A, 2),
            "current_heading": (B, A),
            "current_speed": (B, A),
            "current_valid": (B, A),
            "length": (B, A),
            "width": (B, A),
            "agent_type": (B, A),
            "agent_mask": (B, A),
            "mode_valid": (B, K),
        }
        ctx = [self.ctx_xy, self.ctx_heading, self.ctx_valid, self.ctx_length, self.ctx_width]
        if any(c is not None for c in ctx):
            if any(c is None for c in ctx):
                raise MotionMetricsError(
                    "MotionInputs: ctx_xy, ctx_heading, ctx_valid, ctx_length, ctx_width are "
                    "given together or not at all"
                )
            N = np.asarray(self.ctx_xy).shape[1] if np.asarray(self.ctx_xy).ndim == 4 else -1
            want.update(
                ctx_xy=(B, N, T, 2),
                ctx_heading=(B, N, T),
                ctx_valid=(B, N, T),
                ctx_length=(B, N),
                ctx_width=(B, N),
            )
        bools = ("gt_valid", "current_valid", "agent_mask", "mode_valid", "ctx_valid")
        for name, shape in want.items():
            v = getattr(self, name)
            if v is None:
                continue
            v = np.asarray(v)
            if v.shape != shape:
                raise MotionMetricsError(
                    f"MotionInputs.{name} has shape {v.shape}, expected {shape} "
                    "(B, K, A, T from pred_xy)"
                )
            if name in bools:
                if v.dtype != np.bool_:
                    raise MotionMetricsError(f"MotionInputs.{name} must be bool, got {v.dtype}")
            elif name == "agent_type":
                if not np.issubdtype(v.dtype, np.integer):
                    raise MotionMetricsError(f"MotionInputs.agent_type must be int, got {v.dtype}")
                if v.size and (v.min() < 0 or v.max() >= len(AGENT_TYPES)):
                    raise MotionMetricsError(
                        f"MotionInputs.agent_type has an index outside 0..{len(AGENT_TYPES) - 1}"
                    )
            elif not np.all(np.isfinite(v)):
                raise MotionMetricsError(f"MotionInputs.{name} has a non-finite value")
        if not self.steps_per_second > 0:
            raise MotionMetricsError(
                f"MotionInputs.steps_per_second must be > 0, got {self.steps_per_second}"
            )
        for h in self.horizons_s:
            if h not in MISS_THRESHOLDS:
                raise MotionMetricsError(
                    f"MotionInputs.horizons_s: {h} s has no miss threshold; known: "
                    f"{sorted(MISS_THRESHOLDS)}"
                )
            n = h * self.steps_per_second
            if abs(n - round(n)) > 1e-6 or round(n) < 1:
                raise MotionMetricsError(
                    f"MotionInputs.horizons_s: {h} s is not a whole number of steps at "
                    f"{self.steps_per_second} steps/s"
                )
        return self


def concat_inputs(parts: list[MotionInputs]) -> MotionInputs:
    """One MotionInputs of several along B (same K, A, T; context N padded to the largest)."""
    if not parts:
        raise MotionMetricsError("concat_inputs: no inputs")
    first = parts[0]
    has_ctx = [p.ctx_xy is not None for p in parts]
    out: dict[str, Any] = {}
    for name in MotionInputs.__dataclass_fields__:
        vals = [getattr(p, name) for p in parts]
        if name in ("steps_per_second", "horizons_s"):
            if any(v != getattr(first, name) for v in vals):
                raise MotionMetricsError(f"concat_inputs: {name} differs between parts")
            out[name] = getattr(first, name)
        elif name == "mode_valid":
            out[name] = (
                None
                if all(v is None for v in vals)
                else np.concatenate(
                    [
                        np.ones(p.pred_prob.shape, bool) if v is None else v
                        for p, v in zip(parts, vals, strict=True)
                    ]
                )
            )
        elif name.startswith("ctx_"):
            if not any(has_ctx):
                out[name] = None
                continue
            N = max(p.ctx_xy.shape[1] for p in parts if p.ctx_xy is not None)
            padded = []
            for p, v in zip(parts, vals, strict=True):
                B, _, _, T = p.shape
                if v is None:  # a part without context: N invalid agents
                    tail = {"ctx_xy": (T, 2), "ctx_heading": (T,), "ctx_valid": (T,)}
                    shape = (B, N, *tail.get(name, ()))
                    v = np.zeros(shape, bool if name == "ctx_valid" else np.float32)
                elif v.shape[1] < N:
                    pad = [(0, 0), (0, N - v.shape[1])] + [(0, 0)] * (v.ndim - 2)
                    v = np.pad(v, pad)
                padded.append(v)
            out[name] = np.concatenate(padded)
        else:
            out[name] = np.concatenate(vals)
    return MotionInputs(**out)


# ---------------------------------------------------------------- building blocks


def speed_scale(speed: np.ndarray) -> np.ndarray:
    """WOMD's miss-threshold scale of a speed (m/s): 0.5 below 1.4, 1.0 above 11, linear."""
    v = np.abs(np.asarray(speed, np.float64))
    r = (v - SPEED_SCALE_LOW_M_S) / (SPEED_SCALE_HIGH_M_S - SPEED_SCALE_LOW_M_S)
    return np.clip(0.5 + 0.5 * r, 0.5, 1.0)


def miss_thresholds(horizon_s: float, speed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lateral, longitudinal) thresholds in metres at `horizon_s` for speeds (...) m/s."""
    lat, lon = MISS_THRESHOLDS[horizon_s]
    s = speed_scale(speed)
    return lat * s, lon * s


def heading_frame_error(
    pred_xy: np.ndarray, gt_xy: np.ndarray, gt_heading: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(lateral, longitudinal) |error| of pred (..., 2) against gt (..., 2) in the frame of
    gt_heading (...): longitudinal along the heading, lateral across it."""
    d = np.asarray(pred_xy, np.float64) - np.asarray(gt_xy, np.float64)
    c, s = np.cos(gt_heading), np.sin(gt_heading)
    lon = c * d[..., 0] + s * d[..., 1]
    lat = -s * d[..., 0] + c * d[..., 1]
    return np.abs(lat), np.abs(lon)


def predicted_headings(
    xy: np.ndarray, start_xy: np.ndarray, start_heading: np.ndarray
) -> np.ndarray:
    """(..., T) headings of trajectories xy (..., T, 2) from their consecutive positions
    (the first step from start_xy (..., 2)); a step shorter than MIN_HEADING_STEP_M (0.4 m/s
    at 2 Hz) keeps the previous heading, starting from start_heading (...)."""
    xy = np.asarray(xy, np.float64)
    prev = np.concatenate([np.asarray(start_xy, np.float64)[..., None, :], xy[..., :-1, :]], -2)
    d = xy - prev
    h = np.arctan2(d[..., 1], d[..., 0])
    moving = np.hypot(d[..., 0], d[..., 1]) > MIN_HEADING_STEP_M
    out = np.empty(h.shape, np.float64)
    last = np.broadcast_to(np.asarray(start_heading, np.float64), h.shape[:-1]).copy()
    for t in range(h.shape[-1]):  # T steps (16 at most for 8 s at 2 Hz)
        last = np.where(moving[..., t], h[..., t], last)
        out[..., t] = last
    return out


def classify_trajectories(
    current_xy: np.ndarray,  # (..., 2)
    current_heading: np.ndarray,  # (...)
    current_speed: np.ndarray,  # (...)
    gt_xy: np.ndarray,  # (..., T, 2)
    gt_heading: np.ndarray,  # (..., T)
    gt_valid: np.ndarray,  # (..., T)
    steps_per_second: float = 2.0,
) -> np.ndarray:
    """(...) int bucket index into BUCKETS of each ground-truth future, -1 if no step is valid.

    From the current state to the last valid step, in the current heading frame: dx along,
    dy across (left +), the heading change, the start and end speeds (end: finite difference
    of the last two valid positions, or from the current position if only one is valid)."""
    gt_xy = np.asarray(gt_xy, np.float64)
    valid = np.asarray(gt_valid, bool)
    T = valid.shape[-1]
    t_idx = np.arange(T)
    last = np.where(valid, t_idx, -1).max(-1)  # (...)
    has = last >= 0
    li = np.maximum(last, 0)
    end_xy = np.take_along_axis(gt_xy, li[..., None, None], -2)[..., 0, :]
    end_h = np.take_along_axis(np.asarray(gt_heading, np.float64), li[..., None], -1)[..., 0]
    # The valid step before the last one (-1: the current state).
    before = np.where(valid & (t_idx < li[..., None]), t_idx, -1).max(-1)
    prev_xy = np.where(
        (before >= 0)[..., None],
        np.take_along_axis(gt_xy, np.maximum(before, 0)[..., None, None], -2)[..., 0, :],
        current_xy,
    )
    end_speed = np.linalg.norm(end_xy - prev_xy, axis=-1) * steps_per_second / (li - before)
    start_h = np.asarray(current_heading, np.float64)
    d = end_xy - np.asarray(current_xy, np.float64)
    c, s = np.cos(start_h), np.sin(start_h)
    dx = c * d[..., 0] + s * d[..., 1]
    dy = -s * d[..., 0] + c * d[..., 1]
    dh = wrap_angle(end_h - start_h)
    v_max = np.maximum(np.abs(np.asarray(current_speed, np.float64)), end_speed)
    out = np.where(dy > 0, BUCKETS.index("straight_left"), BUCKETS.index("straight_right")).astype(
        np.int64
    )
    out = np.where(np.abs(dy) < STRAIGHT_MAX_LATERAL_M, BUCKETS.index("straight"), out)
    u_turn = dx < U_TURN_MAX_LONGITUDINAL_M
    right = (dh < -STRAIGHT_MAX_HEADING_CHANGE) & (dy < 0)
    turn = np.where(
        right,
        np.where(u_turn, BUCKETS.index("right_u_turn"), BUCKETS.index("right_turn")),
        np.where(u_turn, BUCKETS.index("left_u_turn"), BUCKETS.index("left_turn")),
    )
    out = np.where(np.abs(dh) < STRAIGHT_MAX_HEADING_CHANGE, out, turn)
    still = (v_max < STATIONARY_MAX_SPEED_M_S) & (np.hypot(dx, dy) < STATIONARY_MAX_DISPLACEMENT_M)
    out = np.where(still, BUCKETS.index("stationary"), out)
    return np.where(has, out, -1)


def average_precision(scores: np.ndarray, tp: np.ndarray, num_gt: int) -> float:
    """Area under the interpolated precision-recall curve of predictions (scores (P,), tp (P,)
    bool) over `num_gt` ground truths; NaN when num_gt is 0.

    Sorted by score (descending, stable), precision_i = TP_i / i, recall_i = TP_i / num_gt;
    the precision at each point is replaced by the best precision at any later point and AP
    = sum_i (recall_i - recall_{i-1}) * that precision."""
    if num_gt <= 0:
        return math.nan
    scores = np.asarray(scores, np.float64)
    if scores.size == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    hit = np.asarray(tp, bool)[order]
    ctp = np.cumsum(hit)
    precision = ctp / np.arange(1, len(hit) + 1)
    recall = ctp / num_gt
    interp = np.maximum.accumulate(precision[::-1])[::-1]
    prev = np.concatenate([[0.0], recall[:-1]])
    return float(np.sum((recall - prev) * interp))


# ---------------------------------------------------------------- the metrics


@dataclass(frozen=True)
class _Horizon:
    """Per-mode, per-agent quantities of one horizon."""

    ade: np.ndarray  # (B, K, A)
    fde: np.ndarray  # (B, K, A)
    hit: np.ndarray  # (B, K, A) within the miss thresholds
    eligible: np.ndarray  # (B, A)
    overlap: np.ndarray  # (B, A) the most likely mode's box overlaps another
    logged_overlap: np.ndarray  # (B, A) the same test on the logged future


def _overlaps(x: MotionInputs, best: np.ndarray, logged: bool = False) -> np.ndarray:
    """(B, A, T) bool: the most likely mode's box of each agent overlaps another box at that
    step, where both ground truths are valid. logged: the same test with every agent at its
    logged position and heading instead (how often the log itself overlaps: a floor)."""
    B, _, A, _ = x.shape
    if logged:
        xy = np.asarray(x.gt_xy, np.float64)
        head = np.asarray(x.gt_heading, np.float64)
    else:
        xy = np.asarray(x.pred_xy, np.float64)[np.arange(B), best]  # (B, A, T, 2)
        head = predicted_headings(xy, x.current_xy, x.current_heading)
    L = np.asarray(x.length, np.float64)[..., None]
    W = np.asarray(x.width, np.float64)[..., None]
    corners = box_corners(xy, head, L, W)  # (B, A, T, 4, 2)
    gv = x.gt_valid & x.current_valid[:, :, None]  # (B, A, T)
    ov = boxes_overlap(corners[:, :, None], corners[:, None, :])  # (B, A, A, t)
    ov &= gv[:, :, None] & gv[:, None, :]
    ov &= ~np.eye(A, dtype=bool)[None, :, :, None]
    out = np.asarray(ov.any(axis=2))
    if x.ctx_xy is not None and x.ctx_valid is not None and x.ctx_xy.shape[1]:
        cc = box_corners(
            np.asarray(x.ctx_xy, np.float64),
            np.asarray(x.ctx_heading, np.float64),
            np.asarray(x.ctx_length, np.float64)[..., None],
            np.asarray(x.ctx_width, np.float64)[..., None],
        )  # (B, N, T, 4, 2)
        oc = boxes_overlap(corners[:, :, None], cc[:, None])  # (B, A, N, T)
        oc &= gv[:, :, None] & x.ctx_valid[:, None]
        out = out | oc.any(axis=2)
    return np.asarray(out, bool)


def _horizon(
    x: MotionInputs, hs: float, mode_ok: np.ndarray, overlap: np.ndarray, logged: np.ndarray
) -> _Horizon:
    """One horizon's quantities; overlap / logged: (B, A, T) per-step overlaps (`_overlaps`)."""
    hi = round(hs * x.steps_per_second) - 1
    pred = np.asarray(x.pred_xy, np.float64)[..., : hi + 1, :]  # (B, K, A, h, 2)
    gt = np.asarray(x.gt_xy, np.float64)[:, None, :, : hi + 1]  # (B, 1, A, h, 2)
    sv = x.gt_valid[:, None, :, : hi + 1]  # (B, 1, A, h)
    d = np.linalg.norm(pred - gt, axis=-1)  # (B, K, A, h)
    ade = (d * sv).sum(-1) / np.maximum(sv.sum(-1), 1)
    fde = d[..., hi]
    lat, lon = heading_frame_error(pred[..., hi, :], gt[..., hi, :], x.gt_heading[:, None, :, hi])
    lat_t, lon_t = miss_thresholds(hs, x.current_speed)  # (B, A)
    hit = (lat <= lat_t[:, None]) & (lon <= lon_t[:, None]) & mode_ok[:, :, None]
    eligible = x.agent_mask & x.current_valid & x.gt_valid[:, :, hi]
    return _Horizon(
        ade,
        fde,
        hit,
        eligible,
        np.asarray(overlap[..., : hi + 1].any(-1)),
        np.asarray(logged[..., : hi + 1].any(-1)),
    )


def _ap_entries(hit: np.ndarray, prob: np.ndarray, ok: np.ndarray):
    """Predictions of G ground truths with K modes: hit (G, K), prob (G, K), ok (G, K) real
    modes -> (scores, tp, soft_keep) flat over the real modes. tp: the highest-scored hit of
    its ground truth; soft_keep: False for the other hits (dropped by soft mAP)."""
    if hit.shape[0] == 0:
        return np.zeros(0), np.zeros(0, bool), np.zeros(0, bool)
    score = np.where(ok, prob, -np.inf)
    order = np.argsort(-score, axis=1, kind="stable")  # (G, K) best first
    ranked_hit = np.take_along_axis(hit & ok, order, 1)
    first = ranked_hit & (np.cumsum(ranked_hit, 1) == 1)
    tp = np.zeros_like(hit)
    np.put_along_axis(tp, order, first, 1)
    keep = ~(hit & ok & ~tp)
    return prob[ok], tp[ok], keep[ok]


def _map(
    hit: np.ndarray, prob: np.ndarray, ok: np.ndarray, bucket: np.ndarray
) -> tuple[float, float, dict[str, float]]:
    """(mAP, soft mAP, AP per bucket) of G ground truths: hit/prob/ok (G, K), bucket (G,)."""
    aps, soft, by = [], [], {}
    for i, name in enumerate(BUCKETS):
        sel = bucket == i
        n = int(sel.sum())
        if n == 0:
            continue
        s, tp, keep = _ap_entries(hit[sel], prob[sel], ok[sel])
        ap = average_precision(s, tp, n)
        aps.append(ap)
        soft.append(average_precision(s[keep], tp[keep], n))
        by[name] = ap
    if not aps:
        return math.nan, math.nan, {}
    return float(np.mean(aps)), float(np.mean(soft)), by


def _mean(v: np.ndarray) -> float:
    return float(np.mean(v)) if v.size else math.nan


def _group(
    ade, fde, hit, overlap, logged_overlap, prob, ok, bucket
) -> dict[str, Any]:  # all (G, K) but overlap (G,), bucket (G,)
    big = np.where(ok, 0.0, np.inf)
    m, soft, by = _map(hit, prob, ok, bucket)
    return {
        "minADE": _mean((ade + big).min(-1)),
        "minFDE": _mean((fde + big).min(-1)),
        "miss_rate": _mean(~hit.any(-1)),
        "overlap_rate": _mean(overlap.astype(np.float64)),
        "logged_overlap_rate": _mean(logged_overlap.astype(np.float64)),
        "mAP": m,
        "soft_mAP": soft,
        "count": len(ade),
        "ap_by_bucket": by,
    }


def motion_metrics(x: MotionInputs) -> dict[str, Any]:
    """WOMD-style metrics (see the module docstring) of a batch of scenes.

    Returns {"joint": {horizon_s: metrics}, "per_agent": {horizon_s: metrics},
    "per_agent_by_type": {type name: {horizon_s: metrics}} (types with a scored agent),
    "buckets": {"joint" | "per_agent": {bucket: count at the longest horizon}}}, metrics =
    {"minADE", "minFDE", "miss_rate", "overlap_rate", "logged_overlap_rate", "mAP",
    "soft_mAP": float (NaN when
    nothing is eligible), "count": scenes (joint) / agents (per agent) scored,
    "ap_by_bucket": {bucket: AP}}. Horizons past the last predicted step are left out."""
    x.validate()
    B, K, _, T = x.shape
    ok = np.ones((B, K), bool) if x.mode_valid is None else np.asarray(x.mode_valid, bool)
    if B and not ok.any(-1).all():
        raise MotionMetricsError("MotionInputs.mode_valid: a scene has no valid mode")
    prob = np.where(ok, np.asarray(x.pred_prob, np.float64), 0.0)
    best = np.argmax(np.where(ok, prob, -np.inf), axis=1)  # (B,) most likely mode
    bucket = classify_trajectories(
        x.current_xy,
        x.current_heading,
        x.current_speed,
        x.gt_xy,
        x.gt_heading,
        x.gt_valid,
        x.steps_per_second,
    )  # (B, A)
    types = np.asarray(x.agent_type, np.int64)
    out: dict[str, Any] = {"joint": {}, "per_agent": {}, "per_agent_by_type": {}, "buckets": {}}
    ov_pred = _overlaps(x, best)  # (B, A, T) per step, every horizon reads a prefix
    ov_log = _overlaps(x, best, logged=True)
    for hs in x.horizons_s:
        if round(hs * x.steps_per_second) > T:
            continue
        h = _horizon(x, hs, ok, ov_pred, ov_log)
        # Per agent: each eligible (b, a) is one ground truth with K predictions.
        bi, ai = np.nonzero(h.eligible)
        per = _group(
            h.ade[bi, :, ai],
            h.fde[bi, :, ai],
            h.hit[bi, :, ai],
            h.overlap[bi, ai],
            h.logged_overlap[bi, ai],
            prob[bi],
            ok[bi],
            bucket[bi, ai],
        )
        out["per_agent"][hs] = per
        for t, name in enumerate(AGENT_TYPES):
            sel = types[bi, ai] == t
            if sel.any():
                out["per_agent_by_type"].setdefault(name, {})[hs] = _group(
                    h.ade[bi[sel], :, ai[sel]],
                    h.fde[bi[sel], :, ai[sel]],
                    h.hit[bi[sel], :, ai[sel]],
                    h.overlap[bi[sel], ai[sel]],
                    h.logged_overlap[bi[sel], ai[sel]],
                    prob[bi[sel]],
                    ok[bi[sel]],
                    bucket[bi[sel], ai[sel]],
                )
        # Joint: each scene with an eligible agent is one ground truth.
        e = h.eligible[:, None, :]  # (B, 1, A)
        n = np.maximum(h.eligible.sum(-1), 1)[:, None]  # (B, 1)
        scenes = h.eligible.any(-1)
        first = np.argmax(h.eligible, axis=1)  # (B,) first eligible slot
        out["joint"][hs] = _group(
            ((h.ade * e).sum(-1) / n)[scenes],
            ((h.fde * e).sum(-1) / n)[scenes],
            ((h.hit | ~e).all(-1) & ok)[scenes],
            (h.overlap & h.eligible).any(-1)[scenes],
            (h.logged_overlap & h.eligible).any(-1)[scenes],
            prob[scenes],
            ok[scenes],
            bucket[np.arange(B), first][scenes],
        )
        out["buckets"] = {
            "per_agent": _bucket_counts(bucket[bi, ai]),
            "joint": _bucket_counts(bucket[np.arange(B), first][scenes]),
        }
    return out


def _bucket_counts(b: np.ndarray) -> dict[str, int]:
    return {name: int((b == i).sum()) for i, name in enumerate(BUCKETS) if (b == i).any()}


def mean_over_horizons(group: dict[float, dict[str, Any]]) -> dict[str, float]:
    """The mean of each metric over the horizons that have a finite value (MotionLM's tables
    average 3, 5 and 8 s)."""
    out: dict[str, float] = {}
    for k in METRIC_KEYS:
        v = [r[k] for r in group.values() if isinstance(r.get(k), float) and math.isfinite(r[k])]
        out[k] = float(np.mean(v)) if v else math.nan
    return out


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def group_markdown(group: dict[Any, dict[str, Any]]) -> str:
    """A markdown table of one group: rows = horizons and their mean, columns = metrics.

    Horizon keys may be floats or their JSON strings ("3.0")."""
    head = ["horizon", "minADE", "minFDE", "miss rate", "overlap rate", "logged overlap"]
    head += ["mAP", "soft mAP", "count"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for h in sorted(group, key=float):
        r = group[h]
        cells = [f"{float(h):g} s", *(_fmt(r.get(k)) for k in METRIC_KEYS), _fmt(r.get("count"))]
        lines.append("| " + " | ".join(cells) + " |")
    if group:
        m = mean_over_horizons(group)
        lines.append("| mean | " + " | ".join(_fmt(m[k]) for k in METRIC_KEYS) + " | |")
    return "\n".join(lines)


def metrics_markdown(results: dict[str, Any], title: str | None = None) -> str:
    """Markdown of `motion_metrics` results: a table for "joint", "per_agent" and each agent
    type of "per_agent_by_type", and the bucket counts."""
    parts = [f"## {title}\n"] if title else []
    for name in ("joint", "per_agent"):
        if results.get(name):
            parts.append(f"### {name}\n\n{group_markdown(results[name])}\n")
    for t, g in results.get("per_agent_by_type", {}).items():
        parts.append(f"### per_agent: {t}\n\n{group_markdown(g)}\n")
    for name, counts in results.get("buckets", {}).items():
        if counts:
            cells = ", ".join(f"{b} {n}" for b, n in counts.items())
            parts.append(f"Trajectory buckets ({name}): {cells}\n")
    return "\n".join(parts)
