"""Episode metrics on hand-built scenes with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from motionlm.eval.metrics import (
    METRICS,
    EpisodeLog,
    MetricError,
    aggregate_metrics,
    compute_metrics,
    lead_ttc,
    metric_series,
    register_metric,
)
from tests.fixtures import hand_scene, lane_lines

DT = 0.1
REQUIRED_KEYS = {
    "episodes",
    "collision_rate",
    "offroad_rate",
    "failure_rate",
    "progress_m",
    "mean_speed",
    "hard_brake_rate",
    "mean_abs_jerk",
    "kinematic_infeasibility_rate",
    "ttc_violation_rate",
    "policy_ms_per_replan",
}


def integrate(acc: np.ndarray, v0: float) -> tuple[np.ndarray, np.ndarray]:
    """Speeds (T,) and x (T,) for per-step accelerations (T-1,), highway-env update order."""
    v = np.concatenate([[v0], v0 + np.cumsum(acc) * DT])
    x = np.concatenate([[0.0], np.cumsum(v[:-1]) * DT])
    return v, x


def make_log(
    ego_xy: np.ndarray,
    ego_speed: np.ndarray,
    ego_heading: np.ndarray | None = None,
    others: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = (),  # (xy (T, 2), speed, heading)
    crashed_from: int | None = None,
    offroad_at: int | None = None,
    road_points: np.ndarray | None = None,
    replan_ms: tuple[float, ...] = (),
) -> EpisodeLog:
    T = len(ego_speed)
    A = 1 + len(others)
    xy = np.zeros((A, T, 2), np.float32)
    sp = np.zeros((A, T), np.float32)
    hd = np.zeros((A, T), np.float32)
    xy[0], sp[0] = ego_xy, ego_speed
    if ego_heading is not None:
        hd[0] = ego_heading
    for i, (oxy, osp, ohd) in enumerate(others, start=1):
        xy[i], sp[i], hd[i] = oxy, osp, ohd
    crashed = np.zeros((A, T), bool)
    if crashed_from is not None:
        crashed[0, crashed_from:] = True
    on_road = np.ones((A, T), bool)
    if offroad_at is not None:
        on_road[0, offroad_at] = False
    if road_points is None:
        road_points = lane_lines((0.0,), -50, 2000, 50)
    scene = hand_scene(
        xy, road_points, heading=hd, speed=sp, crashed=crashed, on_road=on_road, scene_id="m", dt=DT
    )
    return EpisodeLog(
        scene=scene,
        controls=np.zeros((T, 2)),
        replan_ms=np.array(replan_ms, np.float64),
        policy_ms=np.zeros(T),
    )


def cruise(T: int = 50, v: float = 20.0) -> EpisodeLog:
    speed, x = integrate(np.zeros(T - 1), v)
    return make_log(np.stack([x, np.zeros(T)], -1), speed)


def test_clean_cruise():
    m = compute_metrics(cruise())
    assert m["collision"] == 0 and m["offroad"] == 0 and m["hard_brake"] == 0
    assert m["kinematic_infeasibility"] == 0 and m["ttc_violation"] == 0
    assert m["mean_speed"] == pytest.approx(20.0)
    assert m["progress_m"] == pytest.approx(49 * 2.0, rel=1e-5)
    assert m["mean_abs_jerk"] == pytest.approx(0.0, abs=1e-3)
    assert math.isnan(m["policy_ms_per_replan"])


def test_known_crash_excludes_wreck_kinematics():
    # Crash at step 30, then highway-env's wreck braking a = -speed (-20 m/s^2).
    acc = np.zeros(49)
    acc[30:] = -20.0 * 0.9 ** np.arange(19)
    speed, x = integrate(acc, 20.0)
    log = make_log(np.stack([x, np.zeros(50)], -1), speed, crashed_from=30)
    m = compute_metrics(log)
    assert m["collision"] == 1.0
    assert m["hard_brake"] == 0.0  # the wreck's braking is not the policy's
    assert m["kinematic_infeasibility"] == 0.0


def test_known_offroad():
    log = cruise()
    assert compute_metrics(log)["offroad"] == 0.0
    speed, x = integrate(np.zeros(49), 20.0)
    assert compute_metrics(make_log(np.stack([x, np.zeros(50)], -1), speed, offroad_at=12))[
        "offroad"
    ] == pytest.approx(1.0)


def test_failure_is_a_crash_or_leaving_the_road():
    speed, x = integrate(np.zeros(49), 20.0)
    xy = np.stack([x, np.zeros(50)], -1)
    clean, crash, off = (
        make_log(xy, speed),
        make_log(xy, speed, crashed_from=30),
        make_log(xy, speed, offroad_at=12),
    )
    both = make_log(xy, speed, crashed_from=30, offroad_at=12)
    got = [compute_metrics(g)["failure"] for g in (clean, crash, off, both)]
    assert got == [0.0, 1.0, 1.0, 1.0]
    rows = [compute_metrics(g) for g in (clean, crash, off, both)]
    agg = aggregate_metrics(rows)
    # 2 crashes and 2 off-road episodes, but only 3 of 4 episodes failed (one did both)
    assert (agg["collision_rate"], agg["offroad_rate"], agg["failure_rate"]) == (0.5, 0.5, 0.75)


def test_known_jerk_and_hard_brake():
    # +2 m/s^2 for 20 steps then -2 for 19: one jump of -4 m/s^2 in 0.1 s = -40 m/s^3
    # among 38 jerk samples.
    acc = np.r_[np.full(20, 2.0), np.full(19, -2.0)]
    speed, x = integrate(acc, 15.0)
    m = compute_metrics(make_log(np.stack([x, np.zeros(40)], -1), speed))
    assert m["mean_abs_jerk"] == pytest.approx(40.0 / 38.0, rel=1e-3)  # float32 speeds
    assert m["hard_brake"] == 0.0
    acc[25] = -4.5
    speed, x = integrate(acc, 15.0)
    assert compute_metrics(make_log(np.stack([x, np.zeros(40)], -1), speed))["hard_brake"] == 1.0


def test_known_ttc():
    T = 20
    t = np.arange(T) * DT
    ego = np.stack([25.0 * t, np.zeros(T)], -1)
    lead = np.stack([30.0 + 10.0 * t, np.zeros(T)], -1)  # bumper gap 25 m, closing 15 m/s
    side = np.stack([8.0 + 10.0 * t, np.full(T, 4.0)], -1)  # next lane: not the lead
    z = np.zeros(T)
    log = make_log(
        ego, np.full(T, 25.0), others=[(lead, np.full(T, 10.0), z), (side, np.full(T, 10.0), z)]
    )
    ttc = lead_ttc(log)
    np.testing.assert_allclose(ttc, np.maximum(25.0 - 15.0 * t, 0.0) / 15.0, rtol=1e-5, atol=1e-6)
    assert compute_metrics(log)["ttc_violation"] == 1.0  # 1.5 s is crossed at t = 0.17 s
    # A lead 60 m ahead at the same closing speed: at t = 1.9 s the gap is 55 - 28.5 m,
    # TTC 1.77 s, no violation.
    far = np.stack([60.0 + 10.0 * t, np.zeros(T)], -1)
    log2 = make_log(ego, np.full(T, 25.0), others=[(far, np.full(T, 10.0), z)])
    assert lead_ttc(log2).min() == pytest.approx((55.0 - 15.0 * 1.9) / 15.0, rel=1e-5)
    assert compute_metrics(log2)["ttc_violation"] == 0.0
    # A faster lead never closes.
    log3 = make_log(ego, np.full(T, 25.0), others=[(lead, np.full(T, 30.0), z)])
    assert np.all(np.isinf(lead_ttc(log3)))
    # Bumpers overlapping (a car cutting in just ahead): 0 s while closing, inf while it pulls
    # away.
    touching = np.stack([4.0 + 25.0 * t, np.full(T, 1.8)], -1)
    log4 = make_log(ego, np.full(T, 25.0), others=[(touching, np.full(T, 30.0), z)])
    assert np.all(np.isinf(lead_ttc(log4)))
    log5 = make_log(ego, np.full(T, 25.0), others=[(touching, np.full(T, 20.0), z)])
    assert np.all(lead_ttc(log5) == 0.0)


def test_progress_follows_a_curved_lane():
    R, T = 100.0, 60
    arc = np.linspace(0, math.pi / 2, 200)
    road = np.stack([R * np.sin(arc), R - R * np.cos(arc)], -1)[None]  # quarter circle
    theta = np.arange(T) * 2.0 / R  # 2 m per 0.1 s step along the arc
    ego = np.stack([R * np.sin(theta), R - R * np.cos(theta)], -1)
    log = make_log(ego, np.full(T, 20.0), ego_heading=theta, road_points=road)
    m = compute_metrics(log)
    assert m["progress_m"] == pytest.approx((T - 1) * 2.0, rel=1e-3)  # arc length, not x
    assert m["kinematic_infeasibility"] == 0.0  # curvature 0.01 1/m


def test_progress_along_a_route_does_not_count_laps_past_its_exit():
    """A ring of radius 24 m whose route leaves it after a quarter turn, radially: an ego that
    laps the ring 1.5 times is credited the quarter arc it shares with the route; one that takes
    the exit, the quarter arc and the 50 m it drives out. Without a route, the laps count."""
    import dataclasses

    R = 24.0
    ring = R * np.stack(
        [np.cos(np.linspace(0, 2 * np.pi, 400)), np.sin(np.linspace(0, 2 * np.pi, 400))], -1
    )
    quarter = np.linspace(0, np.pi / 2, 100)
    route = np.concatenate(
        [
            R * np.stack([np.cos(quarter), np.sin(quarter)], -1),
            np.stack([np.zeros(51), R + np.arange(51.0)], -1),
        ]
    )
    lap = np.arange(0.0, 3 * np.pi, 2.0 / R)  # 2 m per step
    lapping = R * np.stack([np.cos(lap), np.sin(lap)], -1)
    log = make_log(lapping, np.full(len(lap), 20.0), road_points=ring[None])
    assert compute_metrics(log)["progress_m"] == pytest.approx(3 * np.pi * R, rel=0.01)
    on_route = dataclasses.replace(log, route_path=route)
    assert compute_metrics(on_route)["progress_m"] == pytest.approx(np.pi * R / 2, abs=0.5)
    ego = route[::2]  # along the route, about 2 m a step
    taking = dataclasses.replace(
        make_log(ego, np.full(len(ego), 20.0), road_points=ring[None]), route_path=route
    )
    assert compute_metrics(taking)["progress_m"] == pytest.approx(np.pi * R / 2 + 50.0, abs=0.5)


def test_kinematic_infeasibility_from_curvature_and_acceleration():
    T = 30
    # 1 m steps turning 0.4 rad each: curvature 0.4 1/m > 0.3.
    h = np.arange(T) * 0.4
    steps = np.stack([np.cos(h), np.sin(h)], -1)
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(steps[:-1], 0)])
    heading = (h + np.pi) % (2 * np.pi) - np.pi
    assert compute_metrics(make_log(xy, np.full(T, 10.0), heading))["kinematic_infeasibility"]
    # 0.25 rad per 1 m step is feasible.
    h = np.arange(T) * 0.25
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(np.stack([np.cos(h), np.sin(h)], -1)[:-1], 0)])
    heading = (h + np.pi) % (2 * np.pi) - np.pi
    assert not compute_metrics(make_log(xy, np.full(T, 10.0), heading))["kinematic_infeasibility"]
    # Straight, step length growing by 0.12 m per step: 12 m/s^2 > 10.4.
    x = np.cumsum(np.r_[0.0, 1.0 + 0.12 * np.arange(T - 1)])
    log = make_log(np.stack([x, np.zeros(T)], -1), np.full(T, 10.0))
    assert compute_metrics(log)["kinematic_infeasibility"] == 1.0


def test_aggregation_keys_and_values():
    rows = [compute_metrics(cruise())]
    speed, x = integrate(np.zeros(49), 10.0)
    rows.append(
        compute_metrics(
            make_log(np.stack([x, np.zeros(50)], -1), speed, crashed_from=40, replan_ms=(2.0, 4.0))
        )
    )
    agg = aggregate_metrics(rows)
    assert REQUIRED_KEYS <= set(agg)
    assert agg["episodes"] == 2
    assert agg["collision_rate"] == 0.5
    assert agg["mean_speed"] == pytest.approx(15.0)
    assert agg["policy_ms_per_replan"] == pytest.approx(3.0)  # NaN of the first ignored


def test_registry_rejects_duplicates_and_unknown_names():
    with pytest.raises(MetricError, match="already registered"):
        register_metric("collision")(lambda log: 0.0)
    with pytest.raises(MetricError, match="unknown metric"):
        compute_metrics(cruise(), ["nope"])
    name = "test_only_lane_changes"
    try:
        register_metric(name, aggregate="rate")(lambda log: 1.0)
        assert compute_metrics(cruise(), [name]) == {name: 1.0}
        assert aggregate_metrics([{name: 1.0}, {name: 0.0}])[f"{name}_rate"] == 0.5
    finally:
        METRICS.pop(name, None)


def test_series_shapes():
    s = metric_series(cruise(T=30))
    assert set(s) >= {"speed", "acceleration", "jerk", "lead_ttc"}
    assert all(v.shape == (30,) for v in s.values())
    assert np.isnan(s["acceleration"][0]) and s["acceleration"][5] == pytest.approx(0.0, abs=1e-3)


# ---------------------------------------------------------------- open-loop metrics


def straight_scene(xy, speed, driver=None, scene_id="ol"):
    """A scene on a straight 300 m road: xy (A, T, 2), speed (A, T); heading 0, 5 x 2 m cars."""
    return hand_scene(
        xy, lane_lines((0.0,), 0, 300, 10), speed=speed, driver=driver, scene_id=scene_id, dt=DT
    )


def lanes_window(lanes=(0, 1, 2, 3)):
    from motionlm.features import FeatureConfig, make_window

    A, T = 4, 100
    t = np.arange(T) * DT
    xy = np.zeros((A, T, 2), np.float32)
    xy[:, :, 0] = 20.0 * t[None] + 15.0 * np.arange(A)[:, None]
    xy[:, :, 1] = 4.0 * np.asarray(lanes)[:, None]  # lane of each agent (default: one each)
    scene = straight_scene(xy, np.full((A, T), 20.0))
    return make_window(scene, 10, 0, FeatureConfig())


def test_open_loop_perfect_and_shifted_modes():
    from motionlm.eval.open_loop import window_metrics

    w = lanes_window()
    K = 6
    modes = np.repeat(w.future_xy[None].astype(np.float64), K, 0)  # (K, A, T, 2)
    valid = np.r_[True, np.zeros(K - 1, bool)]
    m = window_metrics(modes, valid, w, 0.5)
    for h in ("3s", "5s", "8s"):
        assert m[f"minADE_{h}"] == pytest.approx(0.0, abs=1e-5)
        assert m[f"miss_rate_{h}"] == 0.0
    assert m["overlap"] == 0.0 and m["logged_overlap"] == 0.0
    # Shift every agent 1.5 m sideways: a miss at 3 s (1.0 m), not at 5 s (1.8) or 8 s (3.0).
    shifted = modes.copy()
    shifted[..., 1] += 1.5
    m = window_metrics(shifted, valid, w, 0.5)
    assert m["minADE_8s"] == pytest.approx(1.5, abs=1e-4)
    assert m["minFDE_3s"] == pytest.approx(1.5, abs=1e-4)
    assert (m["miss_rate_3s"], m["miss_rate_5s"], m["miss_rate_8s"]) == (1.0, 0.0, 0.0)
    # Joint miss: one agent off by 2.5 m longitudinally at 3 s (threshold 2.0) -> miss.
    one = modes.copy()
    one[0, 2, :, 0] += 2.5
    assert window_metrics(one, valid, w, 0.5)["miss_rate_3s"] == 1.0
    # Padding modes never win, even if they are perfect.
    bad = modes.copy()
    bad[0] += 10.0
    assert window_metrics(bad, valid, w, 0.5)["minADE_3s"] == pytest.approx(10 * 2**0.5, rel=1e-4)


def test_open_loop_overlap_of_the_most_likely_mode():
    from motionlm.eval.open_loop import window_metrics

    w = lanes_window()
    modes = np.repeat(w.future_xy[None].astype(np.float64), 2, 0)
    modes[0, 1] = modes[0, 0] + [2.0, 0.5]  # agent 1 drives into the ego in mode 0
    m = window_metrics(modes, np.array([True, True]), w, 0.5)
    assert m["overlap"] == 1.0 and m["logged_overlap"] == 0.0


def test_box_sat_and_speed_scale():
    from motionlm.eval.open_loop import boxes_overlap, speed_scale
    from motionlm.eval.viz import box_corners

    def box(x, y, h):
        return box_corners(np.array([x, y]), np.array(h), np.array(4.0), np.array(2.0))[:4]

    a = box(0, 0, 0)
    assert boxes_overlap(a, box(3.5, 0, 0)) and not boxes_overlap(a, box(4.5, 0, 0))
    assert not boxes_overlap(a, box(3.5, 0, np.pi / 2))  # rotated: spans x 2.5..4.5
    assert boxes_overlap(a, box(2.9, 0, np.pi / 2))
    assert boxes_overlap(a, box(2.0, 2.0, np.pi / 4)) and not boxes_overlap(
        a, box(3.5, 3.0, np.pi / 4)
    )
    np.testing.assert_allclose(
        speed_scale(np.array([0.0, 1.4, 6.2, 11.0, 30.0])), [0.5, 0.5, 0.75, 1.0, 1.0]
    )


def test_lead_response_moves_the_car_ahead_and_reads_the_ego_speed():
    """A fake model whose ego drives at min(20, x of the car ahead) m/s: the metric must
    report 20 / 20 / 15 / 10 m/s at 40 / 20 / 10 / 5 m bumper gaps (centres 5 m further)."""
    from motionlm.eval.open_loop import lead_in_lane, lead_response, moved_lead

    w = lanes_window(lanes=(0, 1, 0, 3))  # agent 2 is 30 m ahead of the ego, same lane
    assert lead_in_lane(w) == 2 and lead_in_lane(lanes_window()) == -1
    assert moved_lead(w, 2, 10.0).start_xy[2, 0] == pytest.approx(15.0)
    assert moved_lead(w, 2, 10.0).agent_feat[2, -1, 0] == pytest.approx(15.0)
    assert np.array_equal(moved_lead(w, 2, 10.0).agent_feat[1], w.agent_feat[1])

    def fake(batch):
        B, A, T = batch["start_xy"].shape[0], 4, 16
        v = np.clip(batch["start_xy"][:, 2, 0], 0.0, 20.0)  # (B,)
        t = 0.5 * np.arange(1, T + 1)
        xy = np.zeros((B, 2, A, T, 2))
        xy[:, :, 0, :, 0] = v[:, None, None] * t
        return xy

    res = lead_response([w, lanes_window()], fake, token_dt=0.5)
    assert res["windows"] == 1  # the window without a car ahead is skipped
    assert res["speed_by_gap_m"] == pytest.approx({"40": 20.0, "20": 20.0, "10": 15.0, "5": 10.0})
    assert res["slowdown_m_s"] == pytest.approx(10.0)
    assert res["current_speed"] == pytest.approx(20.0, abs=0.05)
    # The closing probe only changes the car's speed, not where it is: same speeds here.
    assert res["closing"]["5"] == pytest.approx(res["speed_by_gap_m"])


def test_closing_lead_has_a_consistent_slower_history():
    """closing_m_s=5: the car ahead moves 5 m/s slower than the ego, and its history (one
    sample per dt) and prev_xy (one token step back) are rewritten from its current position
    at that speed."""
    from motionlm.eval.open_loop import moved_lead

    w = lanes_window(lanes=(0, 1, 0, 3))
    v_ego = float(np.hypot(*w.agent_feat[0, -1, 4:6]))
    m = moved_lead(w, 2, 20.0, closing_m_s=5.0, dt=0.1, token_dt=0.5)
    assert m.agent_feat[2, -1, 4] == pytest.approx(v_ego - 5.0, abs=1e-4)
    x = m.agent_feat[2, :, 0][w.agent_valid[2]]
    steps = np.diff(x) / 0.1  # finite-difference speed of the rewritten history
    np.testing.assert_allclose(steps, v_ego - 5.0, atol=1e-3)
    assert m.start_xy[2, 0] == pytest.approx(moved_lead(w, 2, 20.0).start_xy[2, 0])
    assert (m.start_xy[2, 0] - m.prev_xy[2, 0]) / 0.5 == pytest.approx(v_ego - 5.0, abs=1e-3)


def closing_scene():
    """Agent 0 (an expert) at 25 m/s brakes at 3 m/s^2 behind agent 1 (idm, 18 m/s, 20 m
    ahead at t = 1 s); agent 2 is in the next lane (never a lead)."""
    from motionlm.scene import DRIVER_LABELS

    A, T = 3, 60
    t = np.arange(T) * DT
    v0 = np.maximum(25.0 - 3.0 * np.maximum(t - 1.0, 0.0), 18.0)
    x0 = np.concatenate([[0.0], np.cumsum(v0[:-1] * DT)])
    xy = np.zeros((A, T, 2), np.float32)
    xy[0, :, 0] = x0
    xy[1, :, 0] = 25.0 + 25.0 * 1.0 - 18.0 * 1.0 + 18.0 * t  # 25 m centre gap at t = 1 s
    xy[2, :, 0], xy[2, :, 1] = 30.0 + 25.0 * t, 4.0
    speed = np.stack([v0, np.full(T, 18.0), np.full(T, 25.0)])
    drivers = [DRIVER_LABELS.index(d) for d in ("expert", "idm", "expert")]
    return straight_scene(xy, speed, drivers, scene_id="closing")


def test_closing_response_compares_predicted_and_logged_braking():
    """closing_windows finds the expert closing on the slower car (not the one in the next
    lane, not the idm car); a predictor that replays the log scores ratio 1, one that keeps
    the current speed scores 0."""
    from motionlm.eval.open_loop import closing_response, closing_windows
    from motionlm.features import FeatureConfig

    cfg = FeatureConfig(future_tokens=4)
    ws = closing_windows([closing_scene()], cfg, stride_steps=5)
    assert ws and all(int(w.agent_index[0]) == 0 for w in ws)
    # Every window: gap 8-35 m and closing > 4 m/s at t0 (the expert is still > 22 m/s).
    assert all(np.hypot(*w.agent_feat[0, -1, 4:6]) > 22.0 for w in ws)

    def replay(batch):  # the logged future of each window, R = 2 rollouts
        xy = np.stack([w.future_xy for w in batch_windows[: len(batch["start_xy"])]])
        del batch_windows[: len(batch["start_xy"])]
        return np.repeat(xy[:, None], 2, axis=1)

    def constant(batch):
        v = np.hypot(*np.moveaxis(batch["agent_feat"][:, 0, -1, 4:6], -1, 0))  # (B,)
        tk = 0.5 * np.arange(1, 5)
        xy = np.zeros((len(v), 2, 4, 4, 2))
        xy[:, :, 0, :, 0] = v[:, None, None] * tk
        return xy

    batch_windows = list(ws)
    r = closing_response(ws, replay, token_dt=0.5)
    assert r["windows"] == len(ws) and r["logged_dv_m_s"] < -1.0
    assert r["ratio"] == pytest.approx(1.0, abs=1e-5)
    assert closing_response(ws, constant, token_dt=0.5)["ratio"] == pytest.approx(0.0, abs=1e-4)
    # Per horizon, from the same rollouts: replay is 1 at every horizon, constant speed 0.
    batch_windows = list(ws)
    by = closing_response(ws, replay, token_dt=0.5, horizons_s=(0.5, 1.0, 2.0))["by_horizon"]
    assert list(by) == ["0.5", "1", "2"]
    assert all(v["ratio"] == pytest.approx(1.0, abs=1e-5) for v in by.values())
    assert by["0.5"]["logged_dv_m_s"] > by["2"]["logged_dv_m_s"]  # braking grows with time
    by = closing_response(ws, constant, token_dt=0.5)["by_horizon"]
    assert list(by) == ["0.5", "1", "2", "4"]  # 4 s is past T = 4 tokens: clamped to 2 s
    assert all(v["ratio"] == pytest.approx(0.0, abs=1e-4) for v in by.values())
