"""Smoothing options of plan following: the tracker's jerk limit, mode choice with hysteresis
and plan blending. Each is off by default; on, it bounds what it promises and leaves braking
the plan needs untouched."""

from __future__ import annotations

import math

import numpy as np
import pytest

from motionlm.agent.controller import (
    ControllerConfig,
    VehicleState,
    acceleration_profile,
    bicycle_step,
    interpolate_plan,
    limit_jerk,
    start_velocity,
    track,
)
from motionlm.agent.policy import (
    ModelPolicy,
    PolicyError,
    blend_plans,
    hysteresis_choice,
    load_policy,
)

LIMITED = ControllerConfig(max_jerk=2.0)  # 0.2 m/s^2 per 0.1 s frame


def straight_plan(v0: float, v_plan: float) -> tuple[VehicleState, np.ndarray]:
    """A vehicle at v0 on the x axis and a dense straight plan at v_plan from it."""
    s = VehicleState(np.zeros(2), 0.0, v0)
    plan = np.stack([v_plan * 0.5 * np.arange(1, 17), np.zeros(16)], -1)  # (16, 2) at 2 Hz
    return s, interpolate_plan(plan, s.xy, np.array([v0, 0.0]))


def run(s: VehicleState, dense: np.ndarray, cfg: ControllerConfig, n: int) -> np.ndarray:
    acc, out = 0.0, []
    for i in range(n):
        acc, steer = track(s, dense, i, cfg, prev_acc=acc)
        out.append(acc)
        s = bicycle_step(s, acc, steer)
    return np.array(out)


def test_jerk_limit_bounds_the_acceleration_change_on_a_step_of_plan_speed():
    s, dense = straight_plan(15.0, 20.0)  # the plan asks for +5 m/s at once
    free = run(s, dense, ControllerConfig(), 10)
    limited = run(s, dense, LIMITED, 30)
    assert free[0] == pytest.approx(6.0)  # deadbeat: the full range in the first frame
    steps = np.abs(np.diff(np.concatenate([[0.0], limited])))
    assert steps.max() <= 0.2 + 1e-9
    np.testing.assert_allclose(limited[:5], [0.2, 0.4, 0.6, 0.8, 1.0], atol=1e-9)
    assert limited.max() > 2.0  # it still speeds up towards the plan


def test_an_emergency_brake_reaches_full_deceleration_in_the_first_frame():
    s, dense = straight_plan(20.0, 0.0)  # stop now
    acc, _ = track(s, dense, 0, LIMITED, prev_acc=1.0)
    assert acc == pytest.approx(-6.0)
    # A mild slow-down above the bypass is smoothed; with bypass 0 any harder braking passes.
    assert limit_jerk(-1.0, 0.0, LIMITED) == pytest.approx(-0.2)
    assert limit_jerk(-1.0, 0.0, ControllerConfig(max_jerk=2.0, jerk_bypass_acc=0.0)) == -1.0
    assert limit_jerk(-3.5, -0.5, LIMITED) == -3.5
    # Releasing a brake is rate limited too (no lurch after an emergency stop).
    assert limit_jerk(0.0, -6.0, LIMITED) == pytest.approx(-5.8)


def test_limit_off_or_no_previous_command_is_the_old_tracker():
    s, dense = straight_plan(15.0, 20.0)
    old = track(s, dense, 0, ControllerConfig())
    assert track(s, dense, 0, ControllerConfig(), prev_acc=0.0) == old
    assert track(s, dense, 0, LIMITED, prev_acc=None) == old
    assert limit_jerk(3.0, 0.0, ControllerConfig()) == 3.0
    with pytest.raises(ValueError, match="max_jerk"):
        ControllerConfig(max_jerk=0.0)
    with pytest.raises(ValueError, match="jerk_bypass_acc"):
        ControllerConfig(max_jerk=1.0, jerk_bypass_acc=1.0)


def modes_and_previous() -> tuple[np.ndarray, np.ndarray]:
    """Two hand-built modes 6 tokens long: 0 keeps 20 m/s in lane, 1 drifts 3.5 m left;
    the previous plan was the drifting one."""
    t = 0.5 * np.arange(1, 7)
    keep = np.stack([20 * t, np.zeros(6)], -1)
    left = np.stack([20 * t, 3.5 * t / 3.0], -1)
    return np.stack([keep, left]), left + 0.1


def test_hysteresis_keeps_the_previous_mode_unless_the_new_one_is_much_more_likely():
    modes, prev = modes_and_previous()
    assert hysteresis_choice(modes, [0.55, 0.45], prev, 1.5) == 1  # slightly more likely: keep
    assert hysteresis_choice(modes, [0.80, 0.20], prev, 1.5) == 0  # 4x as likely: switch
    assert hysteresis_choice(modes, [0.55, 0.45], prev, 1.0) == 0  # off: the most likely
    none = np.full_like(prev, np.nan)
    assert hysteresis_choice(modes, [0.45, 0.55], none, 3.0) == 1  # no previous: most likely
    # Only the rows the previous plan covers count.
    part = prev.copy()
    part[3:] = np.nan
    assert hysteresis_choice(modes, [0.55, 0.45], part, 1.5) == 1


class TwoModeRuntime:
    """A plan_fn whose 16 ego rollouts form two modes: 9 in lane, 7 drifting left (A=1)."""

    def __init__(self, left_first: bool):
        self.calls = 0
        self.left_first = left_first

    def __call__(self, batch):
        self.calls += 1
        t = 0.5 * np.arange(1, 17)
        keep = np.stack([20 * t, np.zeros(16)], -1)
        left = np.stack([20 * t, np.minimum(t, 3.0) * 1.2], -1)
        # First call: the left mode is the likely one; then the lane mode is, narrowly.
        n_left = 12 if (self.calls == 1 and self.left_first) else 7
        xy = np.stack([left] * n_left + [keep] * (16 - n_left))[:, None]  # (16, 1, 16, 2)
        return xy.astype(np.float32), np.zeros((16, 1, 16), np.int64)


def test_model_policy_hysteresis_follows_the_previous_mode_through_replans():
    from motionlm.sim.env import make_env

    feats = _features()
    chosen = {}
    for h in (1.0, 2.0):
        pol = ModelPolicy(
            plan_fn_factory=lambda seed: TwoModeRuntime(True), features=feats, mode_hysteresis=h
        )
        env = make_env("highway", {"vehicles_count": 4, "duration": 2})
        env.reset(seed=3)
        pol.reset(env, 3)
        modes = []
        for _ in range(11):  # replans at frames 0, 5, 10
            pol.act(env)
            if pol.replanned:
                modes.append((pol.last_plan["chosen_mode"], pol.last_plan["mode_prob"].tolist()))
            env.step(np.zeros(2, np.float32))
        chosen[h] = modes
    # Off: the most likely mode at every replan (left first, then lane at 9/16 vs 7/16).
    assert [m for m, _ in chosen[1.0]] == [0, 0, 0]
    assert chosen[1.0][1][1][:2] == pytest.approx([9 / 16, 7 / 16])
    # Ratio 2: 9/16 is not twice 7/16, so the drifting plan begun at the first replan is kept.
    assert [m for m, _ in chosen[2.0]] == [0, 1, 1]
    with pytest.raises(PolicyError, match="mode_hysteresis"):
        ModelPolicy(
            plan_fn_factory=lambda seed: TwoModeRuntime(True), features=feats, mode_hysteresis=0.5
        )


def _features():
    from motionlm.features import FeatureConfig

    return FeatureConfig()


def test_blend_plans_hands_over_from_the_old_path_to_the_new():
    old = np.stack([np.arange(41) * 2.0, np.zeros(41)], -1)  # 20 m/s along x
    new = np.stack([4.0 + np.arange(41) * 2.0, 0.1 * np.arange(41)], -1)  # drifts in y
    out = blend_plans(old, 5, new, 4)
    np.testing.assert_allclose(out[0], new[0])
    np.testing.assert_allclose(out[5:], new[5:])
    # y displacement: weights 1 - j/5 on the old (0) plan for j = 1..4.
    np.testing.assert_allclose(out[1:5, 1], [0.1 * j * j / 5 for j in range(1, 5)], atol=1e-12)
    np.testing.assert_allclose(blend_plans(old, 5, new, 0), new)


def test_load_policy_passes_the_jerk_limit_and_the_expert_plan_stays_bounded():
    from motionlm.eval.closed_loop import run_episode

    pol = load_policy("expert-plan", max_jerk=2.0, jerk_bypass_acc=-3.0, plan_blend_steps=3)
    assert pol.controller.max_jerk == 2.0 and pol.plan_blend_steps == 3
    row, ep = run_episode(pol, "highway", 5, {"vehicles_count": 10, "duration": 4})
    acc = ep.controls[:, 0][np.isfinite(ep.controls[:, 0])]
    d = np.diff(acc)
    assert np.all((np.abs(d) <= 0.2 + 1e-9) | (acc[1:] <= -3.0)), d
    assert row["collision"] == 0.0


def replan_loop(cfg: ControllerConfig, frames: int = 150) -> np.ndarray:
    """Follow a straight bicycle path whose acceleration is sin(t / 15) m/s^2 (true mean abs
    jerk 0.435 m/s^3), replanning every 0.5 s with its next 16 waypoints; the commands."""
    s = VehicleState(np.zeros(2), 0.0, 20.0)
    truth = [s]
    for t in range(frames + 90):
        truth.append(bicycle_step(truth[-1], math.sin(t / 15), 0.0))
    s, prev, accs, t = truth[0], None, [], 0
    while t < frames:
        plan = np.array([truth[t + 5 * k].xy for k in range(1, 17)])
        dense = interpolate_plan(plan, s.xy, start_velocity(s, prev, cfg), method=cfg.interpolation)
        for i in range(5):
            prev, steer = track(s, dense, i, cfg, prev)
            accs.append(prev)
            s = bicycle_step(s, prev, steer)
            t += 1
    assert np.linalg.norm(s.xy - truth[t].xy) < 0.01  # every variant stays on the path
    return np.array(accs)


def test_c2_spline_with_the_discrete_start_tracks_a_smooth_plan_at_its_own_jerk():
    true_jerk = np.abs(np.diff(np.sin(np.arange(150) / 15))).mean() / 0.1
    assert true_jerk == pytest.approx(0.435, abs=1e-3)
    jerk = {
        (i, v): np.abs(
            np.diff(replan_loop(ControllerConfig(interpolation=i, start_velocity=v)))
        ).mean()
        / 0.1
        for i in ("hermite", "c2")
        for v in ("speed", "discrete")
    }
    # Catmull-Rom saws inside each 0.5 s plan; the replan resets the a dt^2 / 2 lag at once.
    assert jerk["hermite", "speed"] > 3 * true_jerk
    assert jerk["hermite", "discrete"] > 2.5 * true_jerk
    assert jerk["c2", "speed"] > 2.5 * true_jerk
    assert jerk["c2", "discrete"] == pytest.approx(true_jerk, rel=0.02)


def test_c2_spline_passes_through_the_waypoints_with_the_start_velocity():
    k = np.arange(1, 9)
    plan = np.stack([10 * k + 0.25 * k**2, 0.3 * np.sin(k)], -1)  # 20 m/s, +2 m/s^2, weaving
    dense = interpolate_plan(plan, np.zeros(2), np.array([20.0, 0.0]), method="c2")
    np.testing.assert_allclose(dense[5::5], plan, atol=1e-9)
    v0 = (-3 * dense[0] + 4 * dense[1] - dense[2]) / 0.2  # second-order derivative at 0
    np.testing.assert_allclose(v0, [20.0, 0.0], atol=0.1)

    def acc_jump(d: np.ndarray) -> float:  # largest change of the 10 Hz acceleration
        return float(np.abs(np.diff(np.diff(d, 2, axis=0) / 0.01, axis=0)).max())

    cr = interpolate_plan(plan, np.zeros(2), np.array([20.0, 0.0]))
    assert acc_jump(dense) < 0.75 * acc_jump(cr)  # 1.27 vs 1.77 m/s^2 per frame
    with pytest.raises(ValueError, match="method"):
        interpolate_plan(plan, np.zeros(2), method="linear")
    s = VehicleState(np.zeros(2), 0.0, 20.0)
    cfg = ControllerConfig(start_velocity="discrete")
    np.testing.assert_allclose(start_velocity(s, 2.0, cfg), [19.9, 0.0])
    np.testing.assert_allclose(start_velocity(s, None, cfg), [20.0, 0.0])
    np.testing.assert_allclose(start_velocity(s, 2.0, ControllerConfig()), [20.0, 0.0])


def test_cli_flags_reach_the_plan_follower(tmp_path, capsys):
    import json

    from motionlm.cli import main

    out = tmp_path / "s"
    rc = main(
        ["eval", "--model", "expert-plan", "--episodes", "1", "--seed", "100000", "--out",
         str(out), "--env-config", "vehicles_count=5", "duration=1", "--max-jerk", "2",
         "--jerk-bypass-acc", "-4", "--interpolation", "c2", "--start-velocity", "discrete"]
    )  # fmt: skip
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["config"]["policy_kwargs"] == {
        "replan_every_s": 0.5,
        "max_jerk": 2.0,
        "jerk_bypass_acc": -4.0,
        "interpolation": "c2",
        "start_velocity": "discrete",
    }
    rc = main(["eval", "--model", "expert", "--out", str(out), "--jerk-bypass-acc", "-1"])
    assert rc == 2
    assert "--jerk-bypass-acc needs --max-jerk" in capsys.readouterr().err


PROFILE = ControllerConfig(longitudinal="profile")


def test_profile_fits_a_constant_acceleration_plan_exactly():
    k = np.arange(1, 17) * 0.5
    plan = np.stack([20 * k + 0.5 * 1.5 * k**2, np.zeros(16)], -1)  # 20 m/s, +1.5 m/s^2
    dense = interpolate_plan(plan, np.zeros(2), np.array([20.0, 0.0]), method="c2")
    free = acceleration_profile(dense, 20.0, None, PROFILE)  # a0 fitted
    np.testing.assert_allclose(free[:20], 1.5, atol=0.02)
    cont = acceleration_profile(dense, 20.0, 1.5, PROFILE)  # a0 given: nothing to change
    np.testing.assert_allclose(cont[:20], 1.5, atol=0.02)
    assert len(free) == len(dense) - 1


def test_profile_continues_the_current_acceleration_instead_of_stepping():
    s, dense = straight_plan(20.0, 20.0)  # the plan holds 20 m/s; the vehicle is at +2 m/s^2
    deadbeat, _ = track(s, dense, 0, ControllerConfig(), prev_acc=2.0)
    prof = acceleration_profile(dense, 20.0, 2.0, PROFILE)
    acc, _ = track(s, dense, 0, PROFILE, prev_acc=2.0, acc_target=float(prof[0]))
    assert abs(deadbeat - 2.0) > 1.9  # the tracker drops the acceleration in one frame
    assert abs(acc - 2.0) < 1.0  # the profile bends it down: j dt, not a step
    assert np.all(np.diff(prof[:20]) < 0)  # monotonically towards the plan's 0 m/s^2
    np.testing.assert_allclose(prof[:20], 2.0 * np.exp(-0.1 * np.arange(1, 21) / 0.5), atol=0.02)


def test_profile_passes_a_hard_brake_at_once_and_eases_into_a_mild_one():
    s, dense = straight_plan(20.0, 0.0)  # stop now
    prof = acceleration_profile(dense, 20.0, 0.0, PROFILE)
    acc, _ = track(s, dense, 0, PROFILE, prev_acc=0.0, acc_target=float(prof[0]))
    assert acc == pytest.approx(-6.0) and prof[0] == pytest.approx(-6.0)
    k = 0.5 * np.arange(1, 17)
    mild = np.stack([20 * k - 0.5 * k**2, np.zeros(16)], -1)  # -1 m/s^2
    dense = interpolate_plan(mild, np.zeros(2), np.array([20.0, 0.0]), method="c2")
    prof = acceleration_profile(dense, 20.0, 0.0, PROFILE)
    assert -0.25 < prof[0] < 0 and prof[19] == pytest.approx(-1.0, abs=0.05)
    # A stopped vehicle under a stopped plan stays put (the profile never reverses it).
    s0 = VehicleState(np.zeros(2), 0.0, 0.05)
    acc, _ = track(s0, np.zeros((20, 2)), 0, PROFILE, prev_acc=-6.0, acc_target=-6.0)
    assert acc == pytest.approx(-0.5)


def noisy_replan_loop(cfg: ControllerConfig, frames: int = 300, seed: int = 0) -> np.ndarray:
    """A vehicle at 20 m/s replanning every 0.5 s with a sampled plan: 20 m/s plus waypoint
    noise of 0.3 m (as a sampled rollout's); the acceleration commands."""
    rng = np.random.default_rng(seed)
    s, prev, accs = VehicleState(np.zeros(2), 0.0, 20.0), None, []
    k = 0.5 * np.arange(1, 17)
    while len(accs) < frames:
        plan = np.stack([s.xy[0] + 20 * k + rng.normal(0, 0.3, 16), rng.normal(0, 0.05, 16)], -1)
        dense = interpolate_plan(plan, s.xy, start_velocity(s, prev, cfg))
        prof = acceleration_profile(dense, s.speed, prev, cfg)
        for i in range(5):
            prev, steer = track(s, dense, i, cfg, prev, acc_target=float(prof[i]))
            accs.append(prev)
            s = bicycle_step(s, prev, steer)
    assert abs(s.speed - 20.0) < 1.5 and abs(s.xy[1]) < 0.5  # both keep the plan's mean
    return np.array(accs)


def test_profile_averages_sampling_noise_away_where_the_tracker_follows_it():
    jerk = {
        m: np.abs(np.diff(noisy_replan_loop(ControllerConfig(longitudinal=m)))).mean() / 0.1
        for m in ("track", "profile")
    }
    assert jerk["profile"] < 0.15 * jerk["track"], jerk
    longer = ControllerConfig(longitudinal="profile", profile_horizon_s=3.0)
    assert np.abs(np.diff(noisy_replan_loop(longer))).mean() / 0.1 < jerk["profile"]


def test_profile_steers_from_the_nearest_point_of_the_path():
    # A lane change 4 m left over 3 s; the vehicle is 4 m ahead of the plan's clock.
    k = 0.5 * np.arange(1, 17)
    plan = np.stack([20 * k, 4.0 * np.clip(k / 3.0, 0, 1)], -1)
    dense = interpolate_plan(plan, np.zeros(2), np.array([20.0, 0.0]))
    near = int(np.argmin(np.sum((dense - [24.0, 0.0]) ** 2, axis=-1)))
    s = VehicleState(dense[near].copy(), 0.0, 20.0)
    _, steer_clock = track(s, dense, 0, ControllerConfig())
    _, steer_path = track(s, dense, 0, PROFILE, acc_target=0.0)
    chord = dense[near + 1] - dense[near]
    beta = math.atan(0.5 * math.tan(steer_path))
    assert beta == pytest.approx(math.atan2(chord[1], chord[0]), abs=1e-6)  # the path's own
    assert steer_path != pytest.approx(steer_clock, abs=1e-3)


def test_profile_config_is_checked_and_reaches_the_policy():
    with pytest.raises(ValueError, match="longitudinal"):
        ControllerConfig(longitudinal="pid")
    with pytest.raises(ValueError, match="profile_horizon_s"):
        ControllerConfig(longitudinal="profile", profile_horizon_s=0.1)
    with pytest.raises(ValueError, match="profile_time_constant_s"):
        ControllerConfig(longitudinal="profile", profile_time_constant_s=0.0)
    pol = load_policy("expert-plan", longitudinal="profile", profile_horizon_s=3.0)
    assert pol.controller.longitudinal == "profile" and pol.controller.profile_horizon_s == 3.0


def test_expert_plan_under_profile_control_keeps_the_acceleration_continuous():
    from motionlm.eval.closed_loop import run_episode

    rows = {}
    for m in ("track", "profile"):
        pol = load_policy("expert-plan", longitudinal=m)
        row, _ = run_episode(pol, "highway", 7, {"vehicles_count": 10, "duration": 6})
        rows[m] = row
    assert rows["profile"]["collision"] == 0.0 and rows["profile"]["offroad"] == 0.0
    assert rows["profile"]["mean_abs_jerk"] < 0.5 * rows["track"]["mean_abs_jerk"], rows


def test_cli_profile_flags_reach_the_plan_follower(tmp_path, capsys):
    import json

    from motionlm.cli import main

    out = tmp_path / "p"
    rc = main(
        ["eval", "--model", "expert-plan", "--episodes", "1", "--seed", "100000", "--out",
         str(out), "--env-config", "vehicles_count=5", "duration=1", "--longitudinal",
         "profile", "--profile-horizon", "3"]
    )  # fmt: skip
    assert rc == 0
    kw = json.loads((out / "metrics.json").read_text())["config"]["policy_kwargs"]
    assert kw["longitudinal"] == "profile" and kw["profile_horizon_s"] == 3.0
    rc = main(["eval", "--model", "expert", "--out", str(out), "--profile-horizon", "3"])
    assert rc == 2
    assert "--profile-horizon needs --longitudinal profile" in capsys.readouterr().err
