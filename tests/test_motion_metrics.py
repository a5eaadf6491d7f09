"""WOMD-style motion metrics on hand-built scenes whose answers are known exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from motionlm.eval.motion_metrics import (
    BUCKETS,
    MotionInputs,
    MotionMetricsError,
    average_precision,
    box_corners,
    boxes_overlap,
    classify_trajectories,
    concat_inputs,
    metrics_markdown,
    miss_thresholds,
    motion_metrics,
    speed_scale,
)

T = 16  # 8 s at 2 Hz
STEP_S = (np.arange(T) + 1) * 0.5  # (T,) seconds after t0


def vec(x: float, y: float) -> np.ndarray:
    return np.array([x, y])


def line(speed: float, heading: float = 0.0, start=(0.0, 0.0)) -> np.ndarray:
    """(T, 2) a straight future at constant speed along `heading` from `start`."""
    d = np.array([math.cos(heading), math.sin(heading)])
    return np.asarray(start, np.float64) + speed * STEP_S[:, None] * d


def inputs(
    gt: np.ndarray,  # (A, T, 2)
    modes: np.ndarray,  # (K, A, T, 2)
    prob,  # (K,)
    *,
    speed=20.0,  # (A,) or scalar, m/s at t0
    heading=None,  # (A,) heading at t0 and along the future; None: from the motion
    start=None,  # (A, 2) positions at t0; None: origin
    valid=None,  # (A, T)
    mask=None,  # (A,)
    length=5.0,
    width=2.0,
    **extra,
) -> MotionInputs:
    gt = np.asarray(gt, np.float64)
    A = gt.shape[0]
    start = np.zeros((A, 2)) if start is None else np.asarray(start, np.float64)
    if heading is None:
        d = gt[:, -1] - start
        heading = np.arctan2(d[:, 1], d[:, 0])
    heading = np.broadcast_to(np.asarray(heading, np.float64), (A,))
    return MotionInputs(
        pred_xy=np.asarray(modes, np.float64)[None],
        pred_prob=np.asarray(prob, np.float64)[None],
        gt_xy=gt[None],
        gt_valid=(np.ones((A, T), bool) if valid is None else np.asarray(valid, bool))[None],
        gt_heading=np.repeat(heading[:, None], T, 1)[None],
        current_xy=start[None],
        current_heading=heading[None].copy(),
        current_speed=np.broadcast_to(np.asarray(speed, np.float64), (A,))[None].copy(),
        current_valid=np.ones((1, A), bool),
        length=np.full((1, A), length),
        width=np.full((1, A), width),
        agent_type=np.zeros((1, A), np.int64),
        agent_mask=(np.ones(A, bool) if mask is None else np.asarray(mask, bool))[None],
        **extra,
    )


def test_a_perfect_mode_scores_zero_error_no_miss_and_map_one():
    gt = line(20.0)[None]  # (1, T, 2)
    modes = np.stack([gt, gt + 20.0, gt - 20.0, gt + vec(0, 30), gt - vec(0, 30), gt + 50.0])
    prob = [0.5, 0.1, 0.1, 0.1, 0.1, 0.1]
    res = motion_metrics(inputs(gt, modes, prob))
    for group in ("joint", "per_agent"):
        for h in (3.0, 5.0, 8.0):
            r = res[group][h]
            assert r["minADE"] == pytest.approx(0.0, abs=1e-12)
            assert r["minFDE"] == pytest.approx(0.0, abs=1e-12)
            assert r["miss_rate"] == 0.0 and r["overlap_rate"] == 0.0
            assert r["mAP"] == 1.0 and r["soft_mAP"] == 1.0 and r["count"] == 1
            assert r["ap_by_bucket"] == {"straight": 1.0}
    assert set(res["per_agent_by_type"]) == {"car"}
    assert res["buckets"] == {"per_agent": {"straight": 1}, "joint": {"straight": 1}}


def test_offset_modes_give_known_ade_and_fde():
    gt = line(20.0)[None]
    const = gt + vec(4.0, 3.0)  # 5 m off at every step: 4 m along, 3 m across
    growing = gt + (0.1 * np.arange(1, T + 1))[None, :, None] * [0.0, 1.0]  # 0.1 m per step
    res = motion_metrics(inputs(gt, np.stack([const, growing]), [0.7, 0.3]))
    r3, r8 = res["per_agent"][3.0], res["per_agent"][8.0]
    # growing: steps 1..6 -> mean(0.1..0.6) = 0.35, final 0.6; 16 steps -> 0.85, 1.6.
    assert r3["minADE"] == pytest.approx(0.35) and r3["minFDE"] == pytest.approx(0.6)
    assert r8["minADE"] == pytest.approx(0.85) and r8["minFDE"] == pytest.approx(1.6)
    res = motion_metrics(inputs(gt, const[None], [1.0]))
    assert res["joint"][5.0]["minADE"] == pytest.approx(5.0)
    assert res["joint"][5.0]["minFDE"] == pytest.approx(5.0)
    assert res["joint"][5.0]["miss_rate"] == 1.0  # 3 m lateral > 1.8 m
    assert res["joint"][8.0]["miss_rate"] == 0.0  # 3 <= 3 m lateral, 4 <= 6 m longitudinal
    # Padding modes never win, even when perfect.
    x = inputs(gt, np.stack([const, gt]), [1.0, 0.0], mode_valid=np.array([[True, False]]))
    assert motion_metrics(x)["per_agent"][3.0]["minFDE"] == pytest.approx(5.0)


def test_speed_scaling_of_the_miss_thresholds():
    np.testing.assert_allclose(speed_scale(np.array([0.0, 5.0, 20.0, -20.0])), [0.5, 0.6875, 1, 1])
    # 5 m/s: 0.5 + 0.5 * (5 - 1.4) / (11 - 1.4) = 0.6875.
    lat, lon = miss_thresholds(3.0, np.array([0.0, 5.0, 20.0]))
    np.testing.assert_allclose(lat, [0.5, 0.6875, 1.0])
    np.testing.assert_allclose(lon, [1.0, 1.375, 2.0])
    lat, lon = miss_thresholds(8.0, np.array([5.0]))
    np.testing.assert_allclose([lat[0], lon[0]], [3.0 * 0.6875, 6.0 * 0.6875])
    # The scale decides the miss: a 0.8 m lateral error at 3 s hits at 20 m/s (1.0 m), misses
    # at 5 m/s (0.6875 m) and at rest (0.5 m).
    for v, miss in ((20.0, 0.0), (5.0, 1.0), (0.0, 1.0)):
        gt = line(v)[None]
        r = motion_metrics(inputs(gt, (gt + vec(0.0, 0.8))[None], [1.0], speed=v, heading=0.0))
        assert r["per_agent"][3.0]["miss_rate"] == miss, v


def test_lateral_and_longitudinal_errors_in_the_heading_frame():
    h = math.pi / 3  # neither axis of the world frame
    gt = line(20.0, h)[None]
    fwd = np.array([math.cos(h), math.sin(h)])
    left = np.array([-math.sin(h), math.cos(h)])
    lat_err = motion_metrics(inputs(gt, (gt + 1.5 * left)[None], [1.0], heading=h))
    lon_err = motion_metrics(inputs(gt, (gt + 1.5 * fwd)[None], [1.0], heading=h))
    # 3 s at 20 m/s: lateral 1.0 m, longitudinal 2.0 m.
    assert lat_err["per_agent"][3.0]["miss_rate"] == 1.0
    assert lon_err["per_agent"][3.0]["miss_rate"] == 0.0
    assert lat_err["per_agent"][5.0]["miss_rate"] == 0.0  # 1.8 m at 5 s
    assert lat_err["per_agent"][3.0]["minFDE"] == pytest.approx(1.5)
    assert lat_err["per_agent"][3.0]["mAP"] == 0.0  # the only prediction misses


def test_joint_needs_one_mode_for_every_agent_marginal_does_not():
    gt = np.stack([line(20.0), line(20.0, start=(0.0, 10.0))])  # (2, T, 2)
    off = np.array([0.0, 4.0])
    m0 = np.stack([gt[0], gt[1] + off])  # agent 0 exact, agent 1 4 m left
    m1 = np.stack([gt[0] + off, gt[1]])  # the other way round
    x = inputs(gt, np.stack([m0, m1]), [0.6, 0.4], start=[[0.0, 0.0], [0.0, 10.0]], heading=0.0)
    res = motion_metrics(x)
    for h in (3.0, 5.0, 8.0):
        per, joint = res["per_agent"][h], res["joint"][h]
        assert per["minFDE"] == pytest.approx(0.0, abs=1e-12) and per["count"] == 2
        assert per["minADE"] == pytest.approx(0.0, abs=1e-12) and per["miss_rate"] == 0.0
        assert joint["minFDE"] == pytest.approx(2.0) and joint["minADE"] == pytest.approx(2.0)
        assert joint["count"] == 1
    # Each mode leaves one agent 4 m off sideways, beyond 1.0 / 1.8 / 3.0 m: a joint miss.
    assert [res["joint"][h]["miss_rate"] for h in (3.0, 5.0, 8.0)] == [1.0, 1.0, 1.0]
    # mAP: joint 0 (no hit); per agent, ranked 0.6 TP (agent 0), 0.6 FP (agent 1), 0.4 FP,
    # 0.4 TP over 2 ground truths: precision 1, 1/2, 1/3, 1/2 at recall 1/2, 1/2, 1/2, 1
    # -> 1/2 * 1 + 1/2 * 1/2 = 0.75.
    assert res["joint"][3.0]["mAP"] == 0.0 and res["per_agent"][3.0]["mAP"] == 0.75
    # Scoring only agent 0: the joint metric is agent 0's.
    one = motion_metrics(
        inputs(
            gt,
            np.stack([m0, m1]),
            [0.6, 0.4],
            start=[[0.0, 0.0], [0.0, 10.0]],
            heading=0.0,
            mask=[True, False],
        )
    )
    assert one["joint"][3.0]["minFDE"] == pytest.approx(0.0, abs=1e-12)
    assert one["per_agent"][3.0]["count"] == 1


def test_overlap_of_crossing_boxes_in_the_most_likely_mode():
    # Agent 0 drives +x from (-20, 0), agent 1 +y from (0, -20), both at 10 m/s: in the
    # predicted mode both are at the origin 2 s after t0 (step 4), in the log agent 1 is late.
    start = np.array([[-20.0, 0.0], [0.0, -20.0]])
    gt = np.stack([line(10.0, 0.0, start[0]), line(10.0, math.pi / 2, start[1] - [0.0, 30.0])])
    crash = np.stack([line(10.0, 0.0, start[0]), line(10.0, math.pi / 2, start[1])])
    safe = gt.copy()
    kw = dict(start=start, heading=[0.0, math.pi / 2], speed=10.0)
    res = motion_metrics(inputs(gt, np.stack([crash, safe]), [0.6, 0.4], **kw))
    for h in (3.0, 5.0, 8.0):
        assert res["joint"][h]["overlap_rate"] == 1.0
        assert res["per_agent"][h]["overlap_rate"] == 1.0  # both agents overlap
        assert res["joint"][h]["logged_overlap_rate"] == 0.0  # agent 1 passes 3 s later
    res = motion_metrics(inputs(gt, np.stack([crash, safe]), [0.4, 0.6], **kw))
    assert res["joint"][8.0]["overlap_rate"] == 0.0  # the most likely mode is the safe one
    # A parked context car where agent 0's most likely (safe) mode passes at 4 s (x = 20).
    ctx = dict(
        ctx_xy=np.broadcast_to([20.0, 0.5], (1, 1, T, 2)).copy(),
        ctx_heading=np.zeros((1, 1, T)),
        ctx_valid=np.ones((1, 1, T), bool),
        ctx_length=np.full((1, 1), 4.0),
        ctx_width=np.full((1, 1), 2.0),
    )
    res = motion_metrics(inputs(gt, np.stack([crash, safe]), [0.4, 0.6], **kw, **ctx))
    assert res["joint"][3.0]["overlap_rate"] == 0.0  # by 3 s agent 0 is at x = 10
    assert res["joint"][5.0]["overlap_rate"] == 1.0
    assert res["joint"][5.0]["logged_overlap_rate"] == 1.0  # the log drives into it too
    assert res["per_agent"][5.0]["overlap_rate"] == 0.5  # agent 0 only
    # The context car is not logged after 3.5 s: nothing to hit.
    ctx["ctx_valid"] = np.broadcast_to(STEP_S <= 3.5, (1, 1, T)).copy()
    res = motion_metrics(inputs(gt, np.stack([crash, safe]), [0.4, 0.6], **kw, **ctx))
    assert res["joint"][8.0]["overlap_rate"] == 0.0


def test_separating_axis_on_rotated_boxes():
    def box(x, y, h):
        return box_corners(np.array([x, y]), np.array(h), np.array(4.0), np.array(2.0))

    a = box(0, 0, 0)
    assert boxes_overlap(a, box(3.5, 0, 0)) and not boxes_overlap(a, box(4.5, 0, 0))
    assert not boxes_overlap(a, box(3.5, 0, np.pi / 2))  # spans x 2.5..4.5
    assert boxes_overlap(a, box(2.9, 0, np.pi / 2))
    assert boxes_overlap(a, box(0, 0, np.pi / 4))  # crossing at the centre
    # Side by side at 45 degrees: centres 1.6 * sqrt(2) = 2.26 m apart across the boxes (more
    # than the 2 m width) while their axis-aligned bounding boxes intersect; 1.7 m apart overlap.
    assert not boxes_overlap(box(0, 0, np.pi / 4), box(-1.6, 1.6, np.pi / 4))
    assert boxes_overlap(box(0, 0, np.pi / 4), box(-1.2, 1.2, np.pi / 4))


def test_average_precision_by_hand():
    # One ground truth: the confident prediction is wrong, the other right.
    # Sorted: FP, TP -> precision 0, 1/2; recall 0, 1 -> AP = 1 * 1/2.
    assert average_precision(np.array([0.7, 0.3]), np.array([False, True]), 1) == 0.5
    # Two ground truths: TP 0.9 (scene A), FP 0.7 and TP 0.3 (scene B):
    # precision 1, 1/2, 2/3; recall 1/2, 1/2, 1; interpolated 1, 2/3, 2/3 -> 1/2 + 1/2 * 2/3.
    ap = average_precision(np.array([0.9, 0.7, 0.3]), np.array([True, False, True]), 2)
    assert ap == pytest.approx(5 / 6)
    assert average_precision(np.array([0.5]), np.array([True]), 2) == 0.5  # recall 1/2
    assert math.isnan(average_precision(np.zeros(0), np.zeros(0, bool), 0))


def test_map_with_a_confident_wrong_mode_and_soft_map_duplicates():
    gt = line(20.0)[None]
    wrong = gt + vec(0.0, 5.0)  # misses at every horizon (lateral 5 > 3 m)
    res = motion_metrics(inputs(gt, np.stack([wrong, gt]), [0.7, 0.3]))
    assert res["per_agent"][3.0]["mAP"] == 0.5 and res["joint"][8.0]["mAP"] == 0.5
    # Two scenes, one bucket: A has two hits (0.9, then a duplicate 0.8), B one hit at 0.7.
    # mAP: TP, FP (duplicate), TP over 2 ground truths = 5/6; soft mAP drops the duplicate: 1.
    a = inputs(gt, np.stack([gt, gt + vec(0.0, 0.5), wrong]), [0.9, 0.08, 0.02])
    a = MotionInputs(**{**a.__dict__, "pred_prob": np.array([[0.9, 0.8, 0.1]])})
    b = inputs(gt, np.stack([gt, wrong, wrong]), [0.7, 0.2, 0.1])
    res = motion_metrics(concat_inputs([a, b]))
    r = res["per_agent"][3.0]
    assert r["mAP"] == pytest.approx(5 / 6) and r["soft_mAP"] == 1.0 and r["count"] == 2


def test_invalid_ground_truth_steps_are_excluded():
    gt = line(20.0)[None].copy()
    valid = np.ones((1, T), bool)
    valid[0, :3] = False
    gt[0, :3] = 1000.0  # garbage where not logged
    pred = line(20.0)[None]
    res = motion_metrics(inputs(gt, pred[None], [1.0], valid=valid, heading=0.0))
    assert res["per_agent"][3.0]["minADE"] == pytest.approx(0.0, abs=1e-12)
    # Not logged at 5 s (step 9): the agent is not scored there, but at 3 and 8 s.
    valid[0, 9] = False
    res = motion_metrics(inputs(gt, (pred + vec(0.0, 1.0))[None], [1.0], valid=valid, heading=0.0))
    assert res["per_agent"][5.0]["count"] == 0 and math.isnan(res["per_agent"][5.0]["minFDE"])
    assert res["joint"][5.0]["count"] == 0 and math.isnan(res["joint"][5.0]["mAP"])
    assert res["per_agent"][8.0]["count"] == 1
    # ADE at 8 s over the 12 logged steps only: every one is 1 m off.
    assert res["per_agent"][8.0]["minADE"] == pytest.approx(1.0)
    # An agent outside agent_mask is never scored.
    res = motion_metrics(inputs(gt, pred[None], [1.0], valid=valid, mask=[False]))
    assert res["per_agent"][3.0]["count"] == 0 and res["per_agent_by_type"] == {}


def _bucket(gt_xy, heading_end, speed0, heading0=0.0, valid=None):
    gt_xy = np.asarray(gt_xy, np.float64)
    h = np.linspace(heading0, heading_end, T + 1)[1:]
    v = np.ones(T, bool) if valid is None else valid
    b = classify_trajectories(np.zeros(2), np.array(heading0), np.array(speed0), gt_xy, h, v, 2.0)
    return BUCKETS[int(b)] if b >= 0 else None


def arc(radius: float, angle: float, left: bool = True) -> np.ndarray:
    """(T, 2) a circular arc from the origin heading +x, turning by `angle` (left: +y)."""
    a = np.linspace(0, angle, T + 1)[1:]
    y = radius * (1 - np.cos(a))
    return np.stack([radius * np.sin(a), y if left else -y], -1)


def test_bucket_classification_of_trajectory_shapes():
    assert _bucket(line(10.0), 0.0, 10.0) == "straight"
    lane_change = line(10.0) + np.linspace(0, 6.0, T)[:, None] * [0.0, 1.0]
    assert _bucket(lane_change, 0.0, 10.0) == "straight_left"
    assert _bucket(lane_change * [1, -1], 0.0, 10.0) == "straight_right"
    assert _bucket(arc(20.0, math.pi / 2), math.pi / 2, 8.0) == "left_turn"
    assert _bucket(arc(20.0, math.pi / 2, left=False), -math.pi / 2, 8.0) == "right_turn"
    # A U-turn ends 8 m behind its start (x < -5 m), heading reversed.
    u = arc(6.0, math.pi) + np.linspace(0, -8.0, T)[:, None] * [1.0, 0.0]
    assert _bucket(u, math.pi * 0.999, 5.0) == "left_u_turn"
    assert _bucket(u * [1, -1], -math.pi * 0.999, 5.0) == "right_u_turn"
    assert _bucket(line(0.1), 0.0, 0.1) == "stationary"
    assert _bucket(line(1.0), 0.0, 3.0) == "straight"  # slow, but starts at 3 m/s
    # In the start heading frame: the same lane change rotated by 2 rad is still straight-left.
    c, s = math.cos(2.0), math.sin(2.0)
    rot = lane_change @ np.array([[c, s], [-s, c]])
    assert _bucket(rot, 2.0, 10.0, heading0=2.0) == "straight_left"
    # The last *valid* step decides: a turn whose last 8 steps are not logged stays straight.
    v = np.r_[np.ones(4, bool), np.zeros(T - 4, bool)]
    assert _bucket(arc(40.0, math.pi / 2), math.pi / 2 * 4 / 16, 8.0, valid=v) == "straight"
    assert _bucket(line(10.0), 0.0, 10.0, valid=np.zeros(T, bool)) is None


def test_bad_inputs_name_the_field_and_markdown_table():
    gt = line(20.0)[None]
    x = inputs(gt, gt[None], [1.0])
    with pytest.raises(MotionMetricsError, match="gt_valid has shape"):
        motion_metrics(MotionInputs(**{**x.__dict__, "gt_valid": np.ones((1, 1, 3), bool)}))
    with pytest.raises(MotionMetricsError, match="agent_type has an index"):
        motion_metrics(MotionInputs(**{**x.__dict__, "agent_type": np.array([[9]])}))
    with pytest.raises(MotionMetricsError, match="not a whole number of steps"):
        motion_metrics(MotionInputs(**{**x.__dict__, "steps_per_second": 0.8}))
    with pytest.raises(MotionMetricsError, match="non-finite"):
        motion_metrics(MotionInputs(**{**x.__dict__, "gt_xy": gt[None] * np.nan}))
    md = metrics_markdown(motion_metrics(x), title="demo")
    assert "| 3 s | 0.0000 | 0.0000 | 0.0000 | 0.0000 | 0.0000 | 1.0000 | 1.0000 | 1 |" in md
    assert "| mean |" in md and "### per_agent: car" in md and "straight 1" in md
    # 4 s of predictions: only the 3 s horizon is reported.
    cut = {k: v[..., :8, :] if k in ("pred_xy", "gt_xy") else v for k, v in x.__dict__.items()}
    cut.update(gt_valid=x.gt_valid[..., :8], gt_heading=x.gt_heading[..., :8])
    assert list(motion_metrics(MotionInputs(**cut))["joint"]) == [3.0]


# ---------------------------------------------------------------- motionlm eval --open-loop


def logged_scenes(n: int = 3) -> list:
    """toy_scenes dressed as logged scenarios: env "womd", current step 10, driver "logged",
    the ego the SDC, two agents valid at t0 the interactive pair, one more to predict, and a
    pedestrian among the pair (its type only: the metrics split per type)."""
    import dataclasses

    from motionlm.scene import (
        AGENT_TYPES,
        DRIVER_LABELS,
        ROLE_INTEREST,
        ROLE_PREDICT,
        ROLE_SDC,
    )
    from tests.fixtures import toy_scenes

    out = []
    for sc in toy_scenes(n, num_agents=7, num_steps=100, seed=3):
        tr = sc.tracks
        role = np.zeros(tr.num_agents, np.uint8)
        role[sc.ego] = ROLE_SDC
        here = [a for a in range(tr.num_agents) if a != sc.ego and tr.valid[a, 10]]
        role[here[-1]] |= ROLE_INTEREST | ROLE_PREDICT  # farthest first: priority, not distance
        role[here[-2]] |= ROLE_INTEREST | ROLE_PREDICT
        role[here[-3]] |= ROLE_PREDICT
        types = tr.agent_type.copy()
        types[here[-1]] = AGENT_TYPES.index("pedestrian")
        tracks = dataclasses.replace(
            tr,
            role=role,
            agent_type=types,
            driver=np.full(tr.num_agents, DRIVER_LABELS.index("logged"), np.int8),
        )
        out.append(sc.replace(env="womd", current_step=10, tracks=tracks).validate())
    return out


def test_priority_agents_are_modeled_first():
    from motionlm.eval.open_loop import modeled_priority
    from motionlm.features import FeatureConfig, make_window, select_agents

    sc = logged_scenes(1)[0]
    prio = modeled_priority(sc)
    role = sc.tracks.role
    assert len(prio) == 3 and all(role[a] & 4 for a in prio[:2]) and role[prio[2]] == 2
    cfg = FeatureConfig()
    w = make_window(sc, 10, sc.ego, cfg, prio)
    assert list(w.agent_index[:4]) == [sc.ego, *prio]
    # Without a priority list: nearest first, as before (the pair is the farthest).
    near = select_agents(sc, 10, sc.ego, cfg)
    assert list(near[:4]) != [sc.ego, *prio]
    d = np.linalg.norm(sc.tracks.xy[near[1:4], 10] - sc.tracks.xy[sc.ego, 10], axis=-1)
    assert np.all(np.diff(d) >= 0)
    # An agent not present at t0 is skipped, not modeled as padding.
    late = [a for a in range(sc.tracks.num_agents) if not sc.tracks.valid[a, 10]]
    if late:
        assert late[0] not in select_agents(sc, 10, sc.ego, cfg, [late[0]])


def test_open_loop_eval_on_logged_scenes_writes_womd_metrics(tmp_path):
    import json

    import torch

    from motionlm.checkpoint import save_pretrained
    from motionlm.cli import main
    from motionlm.dataset import write_dataset
    from motionlm.features import FeatureConfig
    from motionlm.model import ModelConfig, MotionLM
    from motionlm.tokenizer import build_tokenizer

    scenes = logged_scenes(3)
    write_dataset(tmp_path / "data", scenes)
    torch.manual_seed(0)
    f = FeatureConfig()
    tok = build_tokenizer({"kind": "verlet"})
    cfg = ModelConfig.for_features(
        f, tok.vocab_size, d_model=16, num_heads=2, enc_layers=0, dec_layers=1, num_latents=4
    )
    save_pretrained(tmp_path / "m" / "pretrained_model", MotionLM(cfg), tok, f)
    out = tmp_path / "ol"
    argv = ["eval", "--model", str(tmp_path / "m"), "--open-loop", "--data", str(tmp_path / "data")]
    assert main([*argv, "--out", str(out), "--rollouts", "8"]) == 0
    ol = json.loads((out / "open_loop.json").read_text())
    assert ol["windows"] == 3  # one per logged scenario, at its current step
    mm = json.loads((out / "motion_metrics.json").read_text())
    assert set(mm["metrics"]) == {"joint", "marginal"}
    md = (out / "motion_metrics.md").read_text()
    assert "## joint decoding" in md and "| 8 s |" in md and "### per_agent: pedestrian" in md
    for res in mm["metrics"].values():
        assert res["joint_agents"]["windows_scoring_the_interactive_pair"] == 3
        for h in ("3", "5", "8"):
            j, p = res["joint"][h], res["per_agent"][h]
            assert j["count"] == 3 and p["count"] == 9  # 3 pairs + 3 more agents to predict
            for r in (j, p):
                assert r["minFDE"] >= 0 and r["minADE"] >= 0
                for k in ("miss_rate", "overlap_rate", "logged_overlap_rate", "mAP", "soft_mAP"):
                    assert 0.0 <= r[k] <= 1.0, (h, k)
                assert r["mAP"] <= r["soft_mAP"] + 1e-12
            assert res["per_agent_by_type"]["pedestrian"][h]["count"] == 3
        # Longer horizons are harder for a random model.
        assert res["joint"]["8"]["minFDE"] > res["joint"]["3"]["minFDE"]
        assert sum(res["buckets"]["per_agent"].values()) == 9
