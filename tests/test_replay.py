"""The log replay (`motionlm.sim.replay`) and `motionlm eval --env replay` on the real fixtures
and on hand-built scenes with known collisions, red lights and IDM followers."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from motionlm.agent.controller import VehicleState, bicycle_step, to_env_action
from motionlm.realdata import list_records, read_record
from motionlm.scene import (
    AGENT_TYPES,
    DRIVER_LABELS,
    MAP_KINDS,
    ROLE_SDC,
    SIGNAL_STATES,
    AgentTracks,
    RoadMap,
    Scene,
    TrafficSignals,
)
from motionlm.sim.replay import ReplayEnv, ReplayError, RoadGeometry
from tests.realdata_paths import AV2_DIR, WOMD_FILE


@pytest.fixture(scope="module")
def real_scenes() -> dict[str, Scene]:
    return {
        "womd": read_record(list_records("womd", [str(WOMD_FILE)])[0]),
        "av2": read_record(list_records("av2", [str(AV2_DIR)])[0]),
    }


def straight_scene(others: list[dict], T: int = 40, cs: int = 5, signals=None) -> Scene:
    """A straight road along +x (lane centre y=0, edges y=+-4), the ego (agent 0, the SDC)
    driving at 10 m/s from x=0, and `others`: {"xy": (T, 2) or (2,), "speed": float}."""
    A = 1 + len(others)
    t = np.arange(T) * 0.1
    xy = np.zeros((A, T, 2), np.float32)
    speed = np.zeros((A, T), np.float32)
    xy[0, :, 0] = 10.0 * t
    speed[0] = 10.0
    for k, o in enumerate(others, start=1):
        xy[k] = np.broadcast_to(np.asarray(o["xy"], np.float32), (T, 2))
        speed[k] = o.get("speed", 0.0)
    xs = np.linspace(-50, 450, 101, dtype=np.float32)
    pieces, kinds, fids = [], [], []
    for y, kind in ((0.0, "centre"), (4.0, "road_edge"), (-4.0, "road_edge")):
        for j in range(0, 100, 9):
            seg = xs[j : j + 10]
            p = np.zeros((10, 2), np.float32)
            p[: len(seg), 0], p[: len(seg), 1] = seg, y
            v = np.arange(10) < len(seg)
            pieces.append((p, v))
            kinds.append(MAP_KINDS.index(kind))
            fids.append(7 if kind == "centre" else 100 + int(y))
    road = RoadMap(
        points=np.stack([p for p, _ in pieces]),
        valid=np.stack([v for _, v in pieces]),
        kind=np.array(kinds, np.int8),
        speed_limit=np.full(len(pieces), 15.0, np.float32),
        feature_id=np.array(fids, np.int64),
    )
    tracks = AgentTracks(
        xy=xy,
        heading=np.zeros((A, T), np.float32),
        speed=speed,
        valid=np.ones((A, T), bool),
        crashed=np.zeros((A, T), bool),
        on_road=np.ones((A, T), bool),
        length=np.full(A, 4.0, np.float32),
        width=np.full(A, 2.0, np.float32),
        agent_type=np.full(A, AGENT_TYPES.index("car"), np.int8),
        driver=np.full(A, DRIVER_LABELS.index("logged"), np.int8),
        track_id=np.arange(A, dtype=np.int32) + 10,
        role=np.array([ROLE_SDC] + [0] * (A - 1), np.uint8),
    )
    return Scene("hand", "womd", 0, 0.1, 0, tracks, road, current_step=cs, signals=signals)


def drive(env: ReplayEnv, control=(0.0, 0.0), steps: int | None = None, rec=None) -> list[dict]:
    """Step with a constant control to the end (or `steps`), recording into `rec`."""
    infos = []
    a = to_env_action(*control)
    done = False
    while not done and (steps is None or len(infos) < steps):
        _, _, term, trunc, info = env.step(a)
        if rec is not None:
            rec.record()
        infos.append(info)
        done = term or trunc
    return infos


def test_replay_imports_no_highway_env():
    code = "import sys, motionlm.sim.replay; assert 'highway_env' not in sys.modules"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_bicycle_matches_controller():
    sc = straight_scene([])
    env = ReplayEnv([sc])
    env.reset(seed=0)
    assert env.unwrapped is env and env.step_count == 5 and env.config["policy_frequency"] == 10
    state = VehicleState(env.vehicle.position.copy(), env.vehicle.heading, env.vehicle.speed)
    for acc, steer in ((2.0, 0.1), (-1.0, -0.3), (0.5, 0.0)):
        env.step(to_env_action(acc, steer))
        state = bicycle_step(state, acc, steer, 0.1, 5.0)
        np.testing.assert_allclose(env.vehicle.position, state.xy, atol=1e-5)
        assert env.vehicle.heading == pytest.approx(state.heading, abs=1e-6)
        assert env.vehicle.speed == pytest.approx(state.speed, abs=1e-5)
    assert env.step_count == 8


def test_collision_with_a_standing_car_at_the_right_step():
    # A car (4 m long) stands at x=30.5; the ego (x = step number, 10 m/s) overlaps it once
    # its front x + 2 passes the car's rear 28.5: first at step 27.
    sc = straight_scene([{"xy": [30.5, 0.0]}])
    env = ReplayEnv([sc], ego_control="log")
    env.reset(seed=0)
    rec = env.make_recorder()
    drive(env, rec=rec)
    scene = rec.scene("x")
    crashed = scene.tracks.crashed[0]
    assert int(np.argmax(crashed)) == 27
    assert crashed[27:].all() and not crashed[:27].any()  # sticky


def test_scene_choice_and_errors(tmp_path, real_scenes):
    env = ReplayEnv([real_scenes["womd"], real_scenes["av2"]])
    env.reset(seed=3)
    assert env.scene.env == "av2" and env.step_count == 49 and env.max_steps == 109
    env.reset(seed=3, options={"scene": 0})
    assert env.scene.env == "womd" and env.step_count == 10
    with pytest.raises(ReplayError, match="no agent with track id 999"):
        ReplayEnv([real_scenes["womd"]], ego="track:999").reset(seed=0)
    with pytest.raises(ReplayError, match="does not exist"):
        ReplayEnv.from_dirs([str(tmp_path / "nope")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReplayError, match="not a converted dataset"):
        ReplayEnv.from_dirs([str(tmp_path / "empty")])


@pytest.mark.parametrize("fmt", ["womd", "av2"])
def test_logged_ego_scores_clean(fmt, real_scenes):
    sc = real_scenes[fmt]
    env = ReplayEnv([sc], ego_control="log")
    env.reset(seed=0)
    rec = env.make_recorder()
    n = len(drive(env, rec=rec))
    out = rec.scene("x", seed=0)
    assert n == sc.tracks.num_steps - 1 - sc.current_step  # WOMD 80, AV2 60
    assert out.env == "replay" and out.current_step == sc.current_step
    assert (out.tracks.num_steps == sc.tracks.num_steps and out.signals is not None) or fmt == "av2"
    e = out.ego
    assert not out.tracks.crashed[e].any() and out.tracks.on_road[e].all()
    assert not env.red_light.any()
    np.testing.assert_allclose(out.tracks.xy[e], sc.tracks.xy[e], atol=1e-4)
    assert out.tracks.role[e] & ROLE_SDC and out.road is sc.road


def test_driving_sideways_off_the_womd_road(real_scenes):
    sc = real_scenes["womd"]

    def sideways(turn: float) -> str:
        env = ReplayEnv([sc])
        env.reset(seed=0)
        env.vehicle.heading += turn  # 90 degrees off its heading, 10 m/s, wheels straight
        env.vehicle.speed = 10.0
        return "".join("." if i["on_road"] else "X" for i in drive(env, steps=40))

    # Right: 11 m across its road's lanes, then past the road edge for good.
    assert sideways(-math.pi / 2) == "." * 11 + "X" * 29
    # Left: over the median (off-road), across the opposing lanes, then off the far edge.
    assert sideways(math.pi / 2) == "..XXXXXX....." + "X" * 27


def test_av2_seam_between_drivable_areas_is_not_an_edge(real_scenes):
    sc = real_scenes["av2"]
    g = RoadGeometry.of(sc)
    assert len(g.areas) == 2
    tr, e = sc.tracks, sc.ego
    args = float(tr.length[e]), float(tr.width[e])
    assert not any(g.off_road(tr.xy[e, t], float(tr.heading[e, t]), *args) for t in range(49, 110))
    # The ego's box moved sideways in 0.5 m steps at step 90: off the area 5 m to its right
    # and 7 m to its left (the junction widens the area there).
    h = float(tr.heading[e, 90])

    def sweep(side: int) -> str:
        n = np.array([math.cos(h + side * math.pi / 2), math.sin(h + side * math.pi / 2)])
        shifts = np.arange(0, 12, 0.5)
        return "".join("X" if g.off_road(tr.xy[e, 90] + k * n, h, *args) else "." for k in shifts)

    assert sweep(-1) == "." * 10 + "X" * 14
    assert sweep(+1) == "." * 14 + "X" * 10


def test_red_light_on_a_hand_built_scene():
    T = 40
    state = np.full((1, T), SIGNAL_STATES.index("stop"), np.int8)
    state[0, 30:] = SIGNAL_STATES.index("go")
    sig = TrafficSignals(np.array([7]), np.array([[20.0, 0.0]], np.float32), state)
    sc = straight_scene([], signals=sig)
    env = ReplayEnv([sc], ego_control="log")
    env.reset(seed=0)
    drive(env)
    # The ego's centre passes x=20 between steps 19 and 20 (x = t): still red.
    assert np.flatnonzero(env.red_light).tolist() == [20]
    # Green from step 30: a signal at x=35 (crossed at step 35) is no violation.
    sc2 = straight_scene([], signals=TrafficSignals(sig.lane_id, np.array([[35.0, 0.0]]), state))
    env2 = ReplayEnv([sc2], ego_control="log")
    env2.reset(seed=0)
    drive(env2)
    assert not env2.red_light.any()


def test_idm_follower_brakes_behind_a_stopped_ego():
    # Agent 1 follows the ego 20 m behind at the same 10 m/s along the same lane. When the
    # ego stops, the logged follower would run into it; with others="idm" it brakes.
    T = 40
    t = np.arange(T) * 0.1
    follower = np.stack([10.0 * t - 20.0, np.zeros(T)], -1)
    sc = straight_scene([{"xy": follower, "speed": 10.0}], T=T)
    logged = ReplayEnv([sc], others="log")
    logged.reset(seed=0)
    ego_crash_log = [i["crashed"] for i in drive(logged, (-4.0, 0.0))]
    assert any(ego_crash_log)  # the log's follower drives through the stopped ego
    env = ReplayEnv([sc], others="idm")
    env.reset(seed=0)
    infos = drive(env, (-4.0, 0.0))
    assert env.idm_agents == [1]
    assert not any(i["crashed"] for i in infos)
    gap = env.xy[0, -1, 0] - env.xy[1, -1, 0] - 4.0
    assert env.speed[1, -1] < 2.5 and gap > 2.0  # slowed to a crawl a few metres behind
    # With the ego on its log no follower switches.
    env.ego_control = "log"
    env.reset(seed=0)
    drive(env)
    assert env.idm_agents == []


def _convert(tmp_path, cli_main):
    import os
    import shutil

    src = tmp_path / "womd_src"
    src.mkdir()
    os.symlink(WOMD_FILE, src / "a.tfrecord")
    shutil.copytree(AV2_DIR, tmp_path / "av2_src" / "s0")
    womd, av2 = tmp_path / "womd", tmp_path / "av2"
    assert cli_main(["data", "convert", "--format", "womd", str(src), "--out", str(womd)]) == 0
    assert cli_main(["data", "convert", "--format", "av2", str(tmp_path / "av2_src"),
                     "--out", str(av2)]) == 0  # fmt: skip
    return womd, av2


def test_cli_replay_logged_cv_idm_with_rerun_and_workers(tmp_path):
    from motionlm.cli import main as cli_main
    from tests.test_viz import read_rows

    womd, av2 = _convert(tmp_path, cli_main)
    out = tmp_path / "ev"
    rrd = tmp_path / "ep.rrd"
    argv = ["eval", "--env", "replay", "--data", str(womd), str(av2), "--model", "logged"]
    argv += ["--episodes", "2", "--baselines", "constant-velocity,idm", "--rrd", str(rrd)]
    assert cli_main([*argv, "--out", str(out)]) == 0
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert [r["scene"][:8] for r in rows] == ["637f20ca", "0a1e6f0a"]
    assert [r["steps"] for r in rows] == [80, 60]
    for r in rows:  # the logged plan: no collision, no off-road, within cm of the log
        assert r["collision"] == 0 and r["offroad"] == 0 and r["red_light"] == 0
        assert r["log_divergence_m"] < 0.2
    assert rows[1]["progress_m"] == pytest.approx(37.5, abs=0.5)  # AV2's logged route
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["baselines"]) == {"constant-velocity", "idm"}
    assert m["config"]["env"] == "replay" and (out / "report.md").is_file()
    cv = [json.loads(x) for x in (out / "constant-velocity" / "episodes.jsonl").open()]
    assert cv[1]["log_divergence_m"] > 5.0  # AV2's ego turns; straight on diverges
    rec_rows, static = read_rows(rrd)
    assert rec_rows["/world/agents"] == 91 and static["/world/map/road_edge"]
    # Workers: identical episodes.
    one, two = tmp_path / "w1", tmp_path / "w2"
    base = ["eval", "--env", "replay", "--data", str(womd), str(av2), "--model", "idm"]
    base += ["--episodes", "3", "--others", "idm"]
    assert cli_main([*base, "--out", str(one)]) == 0
    assert cli_main([*base, "--workers", "2", "--out", str(two)]) == 0

    def strip(p):
        drop = ("wall_s", "policy_s", "policy_ms_per_replan")
        return [{k: v for k, v in json.loads(x).items() if k not in drop} for x in p.open()]

    assert strip(one / "episodes.jsonl") == strip(two / "episodes.jsonl")
    # Errors name the dir.
    with pytest.raises(ReplayError, match="does not exist"):
        from motionlm.eval.closed_loop import evaluate

        evaluate("logged", 1, env="replay", env_overrides={"data": [str(tmp_path / "x")]},
                 out_dir=tmp_path / "bad")  # fmt: skip


def test_tiny_model_on_replay_through_the_cli(tmp_path):
    from motionlm.cli import main as cli_main
    from tests.test_export import _tiny_checkpoint

    womd, av2 = _convert(tmp_path, cli_main)
    ckpt = _tiny_checkpoint(tmp_path)
    out = tmp_path / "m"
    argv = ["eval", "--env", "replay", "--data", str(womd), str(av2), "--model", str(ckpt)]
    argv += ["--episodes", "2", "--rollouts", "2", "--plan-tokens", "2", "--out", str(out)]
    assert cli_main(argv) == 0
    rows = [json.loads(x) for x in (out / "episodes.jsonl").open()]
    assert [r["steps"] for r in rows] == [80, 60]
    assert all(math.isfinite(r["log_divergence_m"]) for r in rows)
    assert all(math.isfinite(r["policy_ms_per_replan"]) for r in rows)
    # Sim agents through the same CLI: the model drives every agent, 4 joint rollouts per
    # scene, the baselines beside it; the rollout files and the realism table.
    sa = tmp_path / "sa"
    argv = ["eval", "--env", "replay", "--agents", "model", "--data", str(womd), str(av2)]
    argv += ["--model", str(ckpt), "--episodes", "2", "--rollouts", "4", "--seed", "3"]
    assert cli_main([*argv, "--baselines", "logged,constant-velocity", "--out", str(sa)]) == 0
    res = {
        name: json.loads((sa / sub / "realism.json").read_text())
        for name, sub in (("model", ""), ("logged", "logged"), ("cv", "constant-velocity"))
    }
    assert [r["num_simulated"] for r in res["model"]["scenes"]] == [50, 25]
    assert res["model"]["config"]["num_rollouts"] == 4 and res["model"]["config"]["seed"] == 3
    assert sorted(p.name[:8] for p in (sa / "rollouts").glob("*.npz")) == ["0a1e6f0a", "637f20ca"]
    meta = {n: r["mean"]["metametric"] for n, r in res.items()}
    assert all(0.0 < v < 1.0 for v in meta.values())
    # The log is the ceiling; a random-weight model is below constant velocity.
    assert meta["logged"] > meta["cv"] > meta["model"], meta
    assert cli_main(["eval", "--agents", "model", "--model", "logged", "--out", str(sa)]) == 2


def test_logged_plan_holds_a_standing_ego_still(tmp_path):
    """The WOMD fixture's SDC stands at a red light for the whole log: its path has no
    direction of its own. The logged plan must keep it standing (no creeping sideways, no
    oscillating brake commands that grow replan after replan)."""
    from motionlm.agent.policy import load_policy
    from motionlm.eval.closed_loop import run_episode
    from motionlm.realdata import list_records, read_record

    scene = read_record(list_records("womd", [WOMD_FILE])[0])
    env = ReplayEnv([scene])
    row, ep = run_episode(load_policy("logged"), "replay", 0, env=env)
    tr, e, cs = ep.scene.tracks, ep.scene.ego, ep.scene.current_step
    moved = np.linalg.norm(tr.xy[e, cs:] - tr.xy[e, cs], axis=-1)
    assert row["steps"] == 80 and float(moved.max()) < 0.05
    assert row["hard_brake"] == 0 and row["mean_abs_jerk"] < 0.1
    assert float(np.abs(ep.controls[: row["steps"], 0]).max()) < 0.1
