"""Regression scenarios: file format round trip, errors, deterministic replay, suite summary."""

from __future__ import annotations

import json

import numpy as np
import pytest

from motionlm.eval.scenarios import evaluate_scenarios, replay_scenario
from motionlm.scenario import (
    Scenario,
    ScenarioError,
    load_scenario,
    load_scenarios,
    make_scenario,
    scenario_name,
    write_scenario,
)

ENV = {"vehicles_count": 10, "duration": 5}


def _scenario(actions: np.ndarray, **kw) -> Scenario:
    base = dict(
        round_index=2,
        env="highway-v0",
        env_overrides=ENV,
        seed=200123,
        actions=actions,
        event_step=len(actions),
        reason="ttc",
        lead_s=1.0,
        dt=0.1,
        horizon_s=2.0,
    )
    base.update(kw)
    return make_scenario(**base)


def test_round_trip_is_exact_and_names_are_stable(tmp_path):
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, size=(30, 2))
    sc = _scenario(acts, mix={"expert": 0.5, "idm": 0.5})
    assert sc.name == scenario_name(2, 200123, 30, "ttc") == "r002-s200123-t0030-ttc"
    assert sc.start_step == 20 and sc.source["event_step"] == 30  # 1 s before the event
    p = write_scenario(tmp_path, sc)
    back = load_scenario(p)
    assert np.array_equal(back.actions, acts[:20])  # bit-exact floats through JSON
    assert back.mix == {"expert": 0.5, "idm": 0.5} and back.env_overrides == ENV
    # Writing again keeps the existing file (the suite is append-only).
    before = p.read_bytes()
    write_scenario(tmp_path, sc)
    assert p.read_bytes() == before
    # Lead time before step 0 clamps.
    assert _scenario(acts[:5]).start_step == 0


def test_bad_files_name_the_problem(tmp_path):
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(tmp_path / "nope.json")
    with pytest.raises(ScenarioError, match=r"no \*\.json"):
        load_scenarios(tmp_path)
    good = _scenario(np.zeros((12, 2))).to_json()
    for mutate, msg in [
        (lambda d: d.update(version=9), "version=9"),
        (lambda d: d.pop("seed"), "missing field 'seed'"),
        (lambda d: d.update(start_step=3), "start_step=3 but 2 prefix actions"),
        (lambda d: d.update(expected="fast"), "expected='fast'"),
        (lambda d: d.update(format="other"), "field format"),
    ]:
        d = json.loads(json.dumps(good))
        mutate(d)
        f = tmp_path / "bad.json"
        f.write_text(json.dumps(d))
        with pytest.raises(ScenarioError, match=msg):
            load_scenario(f)


def _recorded_prefix(steps: int, seed: int) -> tuple[np.ndarray, dict]:
    """Drive `steps` frames with the expert and keep the exact env actions and final pose."""
    from motionlm.sim import Expert, env_action, make_env

    env = make_env("highway", ENV)
    env.reset(seed=seed)
    ex = Expert(env)
    acts = []
    for _ in range(steps):
        a = env_action(env, ex.act(env.unwrapped.vehicle))
        acts.append(a)
        env.step(a)
    pos = env.unwrapped.vehicle.position
    return np.stack(acts), {"x": float(pos[0]), "y": float(pos[1])}


def test_replay_is_deterministic_and_reproduces_the_prefix(tmp_path):
    from motionlm.agent.policy import ConstantVelocityPolicy, ExpertPolicy

    acts, pose = _recorded_prefix(15, 200123)
    sc = _scenario(acts, lead_s=0.0, ego_at_start=pose)
    assert sc.start_step == 15
    r1 = replay_scenario(sc, ConstantVelocityPolicy())
    r2 = replay_scenario(sc, ConstantVelocityPolicy())
    assert r1 == r2
    assert r1.prefix_matches
    assert r1.steps_driven == (round(r1.crash_time_s * 10) if r1.crashed else 20)
    # A wrong recorded pose is detected (the replay would not be the logged situation).
    bad = _scenario(acts, lead_s=0.0, ego_at_start={"x": pose["x"] + 1.0, "y": pose["y"]})
    assert not replay_scenario(bad, ExpertPolicy()).prefix_matches
    # Suite summary over a directory, written as JSON + markdown.
    write_scenario(tmp_path / "suite", sc)
    write_scenario(tmp_path / "suite", _scenario(acts[:10], lead_s=0.0, reason="crash"))
    s = evaluate_scenarios(ExpertPolicy(), tmp_path / "suite", out_dir=tmp_path / "out")
    assert s["num_scenarios"] == 2 and s["passed"] + s["failed"] == 2
    assert s["pass_rate"] == s["passed"] / 2
    md = (tmp_path / "out" / "scenarios.md").read_text()
    assert f"{s['passed']}/2 passed" in md and "r002-s200123-t0010-crash" in md


def test_replay_restores_the_ego_target_speed_the_learner_set():
    """Model policies change the ego's target_speed (NPC followers read it); the replay sets
    the recorded value before each prefix step, so the state at the hand-over is the logged one."""
    from motionlm.agent.policy import ExpertPolicy
    from motionlm.sim import Expert, env_action, make_env

    env = make_env("highway", ENV)
    env.reset(seed=200124)
    ex = Expert(env)
    rng = np.random.default_rng(3)
    acts, speeds = [], []
    for _ in range(20):
        env.unwrapped.vehicle.target_speed = float(rng.uniform(15, 35))
        speeds.append(env.unwrapped.vehicle.target_speed)
        a = env_action(env, ex.act(env.unwrapped.vehicle))
        acts.append(a)
        env.step(a)
    pos = env.unwrapped.vehicle.position
    sc = _scenario(
        np.stack(acts),
        seed=200124,
        lead_s=0.0,
        target_speed=np.asarray(speeds),
        ego_at_start={"x": float(pos[0]), "y": float(pos[1])},
    )
    assert np.array_equal(Scenario(**{**sc.__dict__}).target_speed, speeds)
    seen = {}

    class Spy(ExpertPolicy):
        def act(self, env):
            seen.setdefault("ts", env.unwrapped.vehicle.target_speed)
            return super().act(env)

    res = replay_scenario(sc, Spy())
    assert res.prefix_matches and seen["ts"] == speeds[-1]
    with pytest.raises(ScenarioError, match="target_speed has 3 values for 20"):
        Scenario(**{**sc.__dict__, "target_speed": np.ones(3)})


def test_an_on_road_scenario_fails_a_policy_that_leaves_the_road_and_passes_the_expert(tmp_path):
    from motionlm.agent.policy import ExpertPolicy

    class SteersOff(ExpertPolicy):
        def act(self, env):
            return np.array([0.0, 0.15])  # (accel m/s^2, steering rad): off the road in ~2 s

    acts, _ = _recorded_prefix(10, 200123)
    sc = _scenario(acts, lead_s=0.0, reason="offroad", expected="on_road", horizon_s=3.0)
    sc = load_scenario(write_scenario(tmp_path, sc))
    assert sc.expected == "on_road"
    off = replay_scenario(sc, SteersOff())
    assert not off.passed and not off.crashed
    assert off.offroad_time_s is not None and 0.5 < off.offroad_time_s < 3.0
    assert off.steps_driven == round(off.offroad_time_s * 10)
    ok = replay_scenario(sc, ExpertPolicy())
    assert ok.passed and ok.offroad_time_s is None and ok.steps_driven == 30
    # The same departure under "no_crash" passes: only "on_road" asks for the road.
    assert replay_scenario(_scenario(acts, lead_s=0.0, horizon_s=3.0), SteersOff()).passed
