"""The plan tracker inverts highway-env's kinematic bicycle: plans made by that bicycle are
reproduced within centimetres, offsets decay, outputs respect the action ranges."""

from __future__ import annotations

import math

import numpy as np
import pytest

from motionlm.agent.controller import (
    ACC_RANGE,
    STEER_RANGE,
    ControllerConfig,
    VehicleState,
    bicycle_step,
    from_env_action,
    interpolate_plan,
    to_env_action,
    track,
)

CFG = ControllerConfig()


def drive(v0: float, acc, steer, n: int = 120) -> list[VehicleState]:
    s = VehicleState(np.zeros(2), 0.0, v0)
    out = [s]
    for t in range(n):
        s = bicycle_step(s, acc(t), steer(t))
        out.append(s)
    return out


def follow(truth: list[VehicleState], frames: int = 80, replan: int = 5) -> np.ndarray:
    """Replan every 0.5 s from the vehicle's own state with 8 waypoints from `truth`."""
    s = truth[0]
    errs = []
    t = 0
    while t < frames:
        plan = np.array([truth[t + 5 * k].xy for k in range(1, 9)])  # (8, 2) at 2 Hz
        vel = s.speed * np.array([math.cos(s.heading), math.sin(s.heading)])
        dense = interpolate_plan(plan, s.xy, vel, token_dt=0.5, dt=0.1)
        for i in range(replan):
            s = bicycle_step(s, *track(s, dense, i, CFG))
            t += 1
            errs.append(np.linalg.norm(s.xy - truth[t].xy))
    return np.array(errs)


@pytest.mark.parametrize(
    "name,v0,acc,steer,tol",
    [
        ("straight", 25.0, lambda t: 0.0, lambda t: 0.0, 1e-6),
        ("curve", 20.0, lambda t: 0.0, lambda t: 0.05, 0.03),  # radius ~ 100 m
        ("s-curve", 30.0, lambda t: 1.0, lambda t: 0.04 * math.sin(t / 10), 0.03),
        ("brake", 20.0, lambda t: 2.0 if t < 30 else -3.0, lambda t: 0.0, 0.06),
    ],
)
def test_reproduces_bicycle_plans(name, v0, acc, steer, tol):
    err = follow(drive(v0, acc, steer))
    assert err.max() < tol, f"{name}: max error {err.max():.4f} m"


def test_interpolation_passes_through_waypoints():
    plan = np.array([[10.0, 0.0], [20.0, 1.0], [30.0, 3.0]])
    dense = interpolate_plan(plan, np.zeros(2), np.array([20.0, 0.0]), token_dt=0.5, dt=0.1)
    assert dense.shape == (16, 2)
    np.testing.assert_allclose(dense[[0, 5, 10, 15]], np.vstack([[0, 0], plan]), atol=1e-12)
    # Constant-velocity waypoints are resampled exactly linearly.
    lin = interpolate_plan(
        np.stack([np.arange(1, 5) * 10.0, np.zeros(4)], -1), np.zeros(2), np.array([20.0, 0.0])
    )
    np.testing.assert_allclose(lin[:, 0], np.arange(21) * 2.0, atol=1e-12)


def test_lateral_offset_decays_without_oscillation():
    v0 = 25.0
    plan = np.stack([np.arange(1, 17) * 0.5 * v0, np.zeros(16)], -1)
    dense = interpolate_plan(plan, np.zeros(2), np.array([v0, 0.0]))
    s = VehicleState(np.array([0.0, 1.0]), 0.0, v0 - 3.0)  # 1 m aside, 3 m/s slow
    ys, xs = [], []
    for i in range(60):
        s = bicycle_step(s, *track(s, dense, i, CFG))
        ys.append(s.xy[1])
        xs.append(s.xy[0] - dense[i + 1, 0])
    ys = np.array(ys)
    assert abs(ys[19]) < 0.02 and abs(xs[29]) < 0.02  # within 2 cm after 2 s / 3 s
    assert np.all(ys > -0.01), "lateral correction overshoots"
    assert np.all(np.diff(ys) < 1e-9), "lateral error must decrease monotonically"


def test_outputs_are_clipped_and_env_action_is_the_inverse_of_lmap():
    dense = np.stack([np.arange(20) * 10.0, np.full(20, 30.0)], -1)  # far away and fast
    acc, steer = track(VehicleState(np.zeros(2), 0.0, 5.0), dense, 0, CFG)
    assert acc == ACC_RANGE[1]
    assert abs(steer) <= STEER_RANGE[1] + 1e-12
    np.testing.assert_allclose(to_env_action(6.0, -math.pi / 3), [1.0, -1.0])
    np.testing.assert_allclose(to_env_action(0.0, 0.0), [0.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(to_env_action(100.0, 0.0), [1.0, 0.0])
    for a, d in [(-4.5, 0.3), (2.0, -0.9), (0.0, 0.0)]:
        np.testing.assert_allclose(from_env_action(to_env_action(a, d)), [a, d], atol=1e-6)


def test_stop_plan_holds_steering_and_brakes():
    dense = np.zeros((10, 2))
    acc, steer = track(VehicleState(np.zeros(2), 0.2, 3.0), dense, 0, CFG)
    assert steer == 0.0 and acc == ACC_RANGE[0]


def test_bad_inputs_name_the_argument():
    with pytest.raises(ValueError, match="plan_xy"):
        interpolate_plan(np.zeros((3,)), np.zeros(2))
    with pytest.raises(ValueError, match="dense_plan"):
        track(VehicleState(np.zeros(2), 0.0, 1.0), np.zeros((1, 2)), 0)
    with pytest.raises(ValueError, match="lookahead_s"):
        ControllerConfig(lookahead_s=0.01)


def test_one_replan_interval_of_control_reads_only_the_first_three_waypoints():
    # Between replans (0.5 s = 5 frames) the tracker reads the spline up to frame 6, and the
    # Catmull-Rom segment holding it is shaped by waypoints 1-3: a plan cut after 3 tokens
    # drives the ego exactly as the full one: `--plan-tokens 3` changes the driving only
    # through the mode being chosen over 1.5 s and the target speed read over 1.5 s.
    rng = np.random.default_rng(0)
    for _ in range(20):
        v0 = float(rng.uniform(5, 30))
        s0 = VehicleState(np.zeros(2), float(rng.uniform(-0.1, 0.1)), v0)
        t = np.arange(1, 17) * 0.5
        plan = np.stack([v0 * t + rng.normal(0, 1, 16).cumsum(), rng.normal(0, 0.5, 16)], -1)
        vel = v0 * np.array([math.cos(s0.heading), math.sin(s0.heading)])
        controls = []
        for wp in (plan, plan[:3]):
            dense = interpolate_plan(wp, s0.xy, vel)
            s, out = s0, []
            for k in range(5):
                acc, steer = track(s, dense, k, CFG)
                out.append((acc, steer))
                s = bicycle_step(s, acc, steer)
            controls.append(out)
        np.testing.assert_allclose(controls[0], controls[1], rtol=0, atol=1e-12)
    # ... and a 2-token plan does not: the third waypoint shapes the second segment.
    dense2 = interpolate_plan(plan[:2], s0.xy, vel)
    dense3 = interpolate_plan(plan[:3], s0.xy, vel)
    assert not np.allclose(dense2[6], dense3[6])
