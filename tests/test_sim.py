"""motionlm.sim: make_env conventions and errors, expert, drivers, recorder, road map."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from motionlm.scene import DRIVER_LABELS, MAP_KINDS
from motionlm.sim import (
    DriverMix,
    DriverMixError,
    EnvConfigError,
    Expert,
    SceneRecorder,
    drive,
    env_action,
    make_env,
    parse_mix,
    road_map,
)
from motionlm.sim.drivers import NoisyVehicle, RecklessVehicle

SMALL = {"vehicles_count": 8, "duration": 3}


def _positions(env) -> np.ndarray:
    return np.array([v.position for v in env.unwrapped.road.vehicles])


# ------------------------------------------------------------------ make_env


def test_make_env_conventions() -> None:
    env = make_env("highway", SMALL)
    cfg = env.unwrapped.config
    assert cfg["simulation_frequency"] == cfg["policy_frequency"] == 10
    at = env.unwrapped.action_type
    assert tuple(at.acceleration_range) == (-6.0, 6.0)
    assert np.allclose(at.steering_range, (-np.pi / 3, np.pi / 3))
    env.reset(seed=0)
    assert env.unwrapped.vehicle.target_speed == 30.0
    assert env.unwrapped.motionlm_name == "highway-v0"
    # default highway config is 30 NPCs, 40 s
    assert make_env("highway-v0").unwrapped.config["vehicles_count"] == 30


def test_env_action_maps_physical_to_unit_box() -> None:
    env = make_env("highway", SMALL)
    assert np.allclose(env_action(env, [6.0, np.pi / 3]), [1.0, 1.0])
    assert np.allclose(env_action(env, [-3.0, 0.0]), [-0.5, 0.0])
    assert np.allclose(env_action(env, [100.0, -10.0]), [1.0, -1.0])


def test_make_env_errors_name_the_problem() -> None:
    with pytest.raises(EnvConfigError, match="known envs"):
        make_env("parking")
    with pytest.raises(EnvConfigError, match="RegulatedRoad"):
        make_env("intersection-v0")
    with pytest.raises(EnvConfigError, match=r"'vehicle_count'.*did you mean 'vehicles_count'"):
        make_env("highway", {"vehicle_count": 3})
    with pytest.raises(EnvConfigError, match="policy_frequency"):
        make_env("highway", {"policy_frequency": 5})


def test_reset_is_bit_identical_and_steps_are_counted() -> None:
    env = make_env("highway", SMALL, mix=DriverMix())
    env.reset(seed=7)
    a = _positions(env)
    labels_a = [type(v).__name__ for v in env.unwrapped.road.vehicles]
    n = 0
    done = False
    ex = Expert(env)
    while not done:
        _, _, term, trunc, _ = ex.step_env(env)
        n += 1
        done = term or trunc
    end_a = _positions(env)
    assert n == 30  # 3 s at 10 Hz exactly (env.time would truncate late)
    env.reset(seed=7)
    assert np.array_equal(a, _positions(env))
    assert labels_a == [type(v).__name__ for v in env.unwrapped.road.vehicles]
    drive(env, Expert(env))
    assert np.array_equal(end_a, _positions(env))


@pytest.mark.parametrize("name", ["merge", "roundabout"])
def test_merge_and_roundabout_accept_2d_actions(name: str) -> None:
    env = make_env(name, {"duration": 2})
    env.reset(seed=1)
    x0 = env.unwrapped.vehicle.position.copy()
    out = drive(env, Expert(env))
    assert out["steps"] == 20
    assert not out["crashed"]
    assert np.linalg.norm(env.unwrapped.vehicle.position - x0) > 5.0  # it moved


# ------------------------------------------------------------------ expert


def test_expert_does_not_crash_on_short_seeds() -> None:
    env = make_env("highway", {"vehicles_count": 20, "duration": 8})
    for seed in range(3):
        env.reset(seed=seed)
        out = drive(env, Expert(env))
        assert not out["crashed"], seed
        assert out["steps"] == 80
        assert out["progress_m"] > 150.0  # ~ 25 m/s average


def test_expert_act_is_physical_and_leaves_road_intact() -> None:
    env = make_env("highway", SMALL)
    env.reset(seed=2)
    u = env.unwrapped
    before = list(u.road.vehicles)
    a = Expert(env).act(u.vehicle)
    assert a.shape == (2,)
    assert -6.0 <= a[0] <= 6.0 and abs(a[1]) <= np.pi / 3
    assert all(x is y for x, y in zip(before, u.road.vehicles))
    # free road: IDM's free-flow term, 3 * (1 - (25 / 30)^4), on a straight lane centre
    empty = make_env("highway", {"vehicles_count": 0})
    empty.reset(seed=0)
    a = Expert(empty).act(empty.unwrapped.vehicle)
    np.testing.assert_allclose(a, [3.0 * (1 - (25.0 / 30.0) ** 4), 0.0], atol=1e-9)


def _continuation_vs_real(vehicles: int) -> tuple[np.ndarray, np.ndarray, bool, bool]:
    env = make_env("highway", {"vehicles_count": vehicles, "duration": 5})
    env.reset(seed=4)
    ex = Expert(env)
    for _ in range(5):
        ex.step_env(env)
    snap = _positions(env)
    rng_state = copy.deepcopy(env.unwrapped.np_random.bit_generator.state)
    xy, heading, speed = ex.continuation(env, 20)
    assert xy.shape == (20, 2) and heading.shape == (20,) and speed.shape == (20,)
    untouched = np.array_equal(snap, _positions(env))
    same_rng = env.unwrapped.np_random.bit_generator.state == rng_state
    real = []
    for _ in range(20):
        ex.step_env(env)
        real.append(env.unwrapped.vehicle.position.copy())
    return np.array(real), xy, untouched, same_rng


def test_continuation_matches_driving_and_does_not_disturb_env() -> None:
    # all 5 NPCs within simplify()'s 200 m: the continuation is what the expert then does
    real, xy, untouched, same_rng = _continuation_vs_real(5)
    assert untouched and same_rng
    assert np.abs(real - xy).max() < 1e-6
    assert np.all(np.diff(xy[:, 0]) > 1.5)  # moving forward > 15 m/s
    # with NPCs beyond 200 m (dropped by simplify) it stays close over 2 s
    real, xy, untouched, same_rng = _continuation_vs_real(10)
    assert untouched and same_rng
    assert np.abs(real - xy).max() < 0.5


# ------------------------------------------------------------------ drivers


def test_driver_population_labels_and_instance_params() -> None:
    env = make_env("highway", {"vehicles_count": 40, "duration": 2}, mix=DriverMix())
    env.reset(seed=0)
    npcs = env.unwrapped.road.vehicles[1:]
    labels = [v.motionlm_driver for v in npcs]
    assert set(labels) <= set(DRIVER_LABELS)
    assert len(set(labels)) >= 4
    reckless = [v for v in npcs if isinstance(v, RecklessVehicle)]
    noisy = [v for v in npcs if isinstance(v, NoisyVehicle)]
    assert reckless and noisy
    assert all(v.POLITENESS < 0 and "POLITENESS" in v.__dict__ for v in reckless)
    assert RecklessVehicle.POLITENESS == -0.5  # the class attribute is untouched
    assert len({v.POLITENESS for v in reckless}) == len(reckless)  # randomised per instance
    only = make_env("highway", {"vehicles_count": 10}, mix=parse_mix("reckless=1"))
    only.reset(seed=0)
    assert {v.motionlm_driver for v in only.unwrapped.road.vehicles[1:]} == {"reckless"}


def test_parse_mix_errors() -> None:
    assert parse_mix("expert=0.5,idm=0.5").probs == {"expert": 0.5, "idm": 0.5}
    with pytest.raises(DriverMixError, match="unknown label 'bad'"):
        parse_mix("bad=1")
    with pytest.raises(DriverMixError, match="label=probability"):
        parse_mix("expert")
    with pytest.raises(DriverMixError, match="sum to 0"):
        parse_mix("expert=0")


# ------------------------------------------------------------------ recorder


def test_recorder_track_ids_and_validity_when_vehicles_change() -> None:
    env = make_env("highway", SMALL, mix=DriverMix())
    env.reset(seed=3)
    rec = SceneRecorder(env)
    ex = Expert(env)
    road = env.unwrapped.road
    for t in range(10):
        if t == 4:
            gone = road.vehicles.pop(3)  # a vehicle leaves at step 5
        if t == 6:
            road.vehicles.append(gone)  # ... and comes back (same track id)
        ex.step_env(env)
        rec.record()
    sc = rec.scene("rec-test", seed=3)
    tr = sc.tracks
    assert tr.num_steps == 11 and tr.num_agents == 9
    assert sc.ego == 0 and DRIVER_LABELS[tr.driver[0]] == "expert"
    assert list(tr.track_id) == list(range(9))
    k = int(np.flatnonzero(tr.track_id == gone.motionlm_track_id)[0])
    assert tr.valid[k].tolist() == [True] * 5 + [False] * 2 + [True] * 4
    assert np.all(tr.xy[k, 5:7] == 0)
    assert tr.valid.sum() == 9 * 11 - 2
    # recorded positions are the simulator's at the last step
    np.testing.assert_allclose(tr.xy[0, -1], env.unwrapped.vehicle.position, atol=1e-4)
    assert np.all(np.abs(tr.heading) <= np.pi)


def test_recent_scene_is_last_steps() -> None:
    env = make_env("highway", SMALL)
    env.reset(seed=5)
    rec = SceneRecorder(env, ego_label="learner")
    ex = Expert(env)
    for _ in range(15):
        ex.step_env(env)
        rec.record()
    full = rec.scene("f")
    recent = rec.recent_scene(10)
    assert recent.tracks.num_steps == 11
    assert DRIVER_LABELS[recent.tracks.driver[recent.ego]] == "learner"
    np.testing.assert_array_equal(recent.tracks.xy, full.tracks.xy[:, -11:])
    recent.validate()
    with pytest.raises(ValueError, match="history_capacity"):
        rec.recent_scene(100)


# ------------------------------------------------------------------ road map


def test_road_map_highway_kinds_and_shapes() -> None:
    env = make_env("highway", {"lanes_count": 3, "vehicles_count": 2})
    env.reset(seed=0)
    rm = road_map(env, x_range=(0.0, 90.0), spacing=5.0, points=10)
    # 3 centre lines + 2 solid edges + 2 striped dividers; 90 m = 19 points -> 2 pieces of
    # 10 points sharing point 9
    kinds = np.bincount(rm.kind, minlength=len(MAP_KINDS))
    assert kinds.tolist() == [3 * 2, 2 * 2, 2 * 2] + [0] * (len(MAP_KINDS) - 3)
    assert rm.points.shape == (14, 10, 2) and rm.valid.shape == (14, 10)
    assert rm.valid.all()
    np.testing.assert_allclose(rm.points[0, -1], rm.points[1, 0])
    assert np.all(rm.points[rm.valid][:, 0] <= 90.0)
    # consecutive pieces share their end point, spacing is 5 m
    seg = np.linalg.norm(np.diff(rm.points[0][rm.valid[0]], axis=0), axis=1)
    np.testing.assert_allclose(seg, 5.0, atol=1e-4)
    assert np.all(rm.speed_limit == 30.0)
    solid_y = np.unique(np.round(rm.points[rm.kind == 1][..., 1][rm.valid[rm.kind == 1]], 3))
    assert solid_y.tolist() == [-2.0, 10.0]  # edges of lanes at y = 0, 4, 8
    # Cropping kept lines (the recorder's per-episode cache) gives the same map.
    from motionlm.sim.roadmap import road_lines

    lines = road_lines(env, spacing=5.0)
    for x_range in ((0.0, 90.0), (37.0, 212.0), None):
        a = road_map(env, x_range=x_range, spacing=5.0, points=10)
        b = road_map(env, x_range=x_range, spacing=5.0, points=10, lines=lines)
        for f in ("points", "valid", "kind", "speed_limit"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), (x_range, f)


def test_road_map_curved_lanes() -> None:
    env = make_env("roundabout")
    env.reset(seed=0)
    rm = road_map(env, spacing=2.0, points=8)
    assert rm.num_polylines > 50
    assert rm.points.shape[1:] == (8, 2)
    assert set(np.unique(rm.kind).tolist()) == {0, 1, 2}
    # points of the ring lie on the circles (radius 20 +- lane widths)
    p = rm.points[rm.valid]
    r = np.linalg.norm(p, axis=1)
    assert (np.abs(r - 20.0) < 0.1).sum() > 50


def test_expert_yields_at_roundabout_entry() -> None:
    # seeds where plain IDM (lane-only perception) drives into the ring traffic
    env = make_env("roundabout", {"duration": 5})
    for seed in (0, 1):
        env.reset(seed=seed)
        assert drive(env, Expert(env, yield_horizon=0.0))["crashed"], seed
        env.reset(seed=seed)
        out = drive(env, Expert(env))
        assert not out["crashed"] and out["steps"] == 50, seed


def test_roundabout_route_runs_from_the_ego_lane_round_the_ring_and_out_the_north_exit() -> None:
    """The route progress is measured along (eval.metrics.path_progress): from the start of
    the ego's entry lane, round the ring's east side and out of the north exit to the end of
    its road, each point on a lane centre; the straight highway has none."""
    env = make_env("roundabout", {"duration": 2})
    env.reset(seed=930000)
    u = env.unwrapped
    route = u.episode_extras()["route_path"]
    step = np.linalg.norm(np.diff(route, axis=0), axis=-1)
    # 1 m apart (up to 1.06 m on a sine lane) but at the ring's entry and exit joints:
    # highway-env's entry lane ends 5.6 m before the outer ring lane starts, and so on out
    assert (step > 1.1).sum() == 2 and step.max() < 6.0
    assert route[0] == pytest.approx(u.vehicle.lane.position(0.0, 0.0))
    assert route[-1] == pytest.approx([2.0, -170.0])  # the north exit road's end
    r = np.linalg.norm(route, axis=-1)
    ring = route[r < 30.0]
    assert (ring[:, 0] > -1.0).all()  # round the east side (x > 0) only, a part turn
    assert 300.0 < step.sum() < 400.0
    hw = make_env("highway", {"duration": 2, "vehicles_count": 1})
    hw.reset(seed=0)
    assert hw.unwrapped.episode_extras() == {}


def test_expert_yields_to_a_ring_car_that_would_reach_its_flank() -> None:
    """Seeds where the entry met a ring car side-on: the yield check counted only conflicts
    ahead of the ego (the ring car was beside it at the overlap), so the expert entered at
    13 m/s and was hit at 2 s. Counting crossing cars that reach the flank, it waits."""
    env = make_env("roundabout", {"duration": 4})
    for seed in (600002, 600006):
        env.reset(seed=seed)
        out = drive(env, Expert(env))
        assert not out["crashed"] and out["steps"] == 40, seed


def test_expert_brakes_to_a_stop_and_never_reverses() -> None:
    """Stopped 1 m behind a stopped car, IDM asks for a brake that would reverse the car
    (highway-env lets speeds go to -40 m/s); the expert's command stops at zero speed."""
    env = make_env("highway", {"vehicles_count": 1, "duration": 3, "lanes_count": 2})
    env.reset(seed=0)
    u = env.unwrapped
    ego = u.vehicle
    other = next(v for v in u.road.vehicles if v is not ego)
    other.position = ego.position + np.array([ego.LENGTH + 1.0, 0.0])
    other.lane_index, other.lane = ego.lane_index, ego.lane
    other.speed = other.target_speed = 0.0
    ego.speed = 0.5
    expert = Expert(env)
    acc = expert.act(ego)[0]
    assert acc == pytest.approx(-0.5 / expert.dt) and acc > -6.0
    for _ in range(10):
        env.step(env_action(env, expert.act(u.vehicle)))
        assert u.vehicle.speed >= -1e-9


def test_drivable_area_is_the_union_of_lanes_with_joints_and_map_ends() -> None:
    """highway-env's `on_road` asks only the current lane: at a roundabout's entry joint and
    past the end of an exit road (where the map ends) it says off-road; the recorder's
    `on_drivable_area` asks every lane. Beside the highway's outer lane both say off-road."""
    from motionlm.sim.recorder import JUNCTION_MARGIN_M, on_drivable_area

    env = make_env("roundabout", {"duration": 2})
    env.reset(seed=0)
    veh = env.unwrapped.vehicle
    net = veh.road.network
    entry = net.get_lane(("ses", "se", 0))  # the entry curve that joins the ring
    veh.lane_index, veh.lane = ("ses", "se", 0), entry
    for lateral, expected in ((entry.width / 2 + 0.2, True), (entry.width / 2 + 3.0, False)):
        veh.position = entry.position(entry.length - 1.0, lateral)
        assert not veh.on_road and on_drivable_area(veh) is expected, lateral
    end = net.get_lane(("nxs", "nxr", 0))  # the north exit road: no lane leaves its end
    veh.lane_index, veh.lane = ("nxs", "nxr", 0), end
    veh.position = end.position(end.length + 50.0, 0.0)
    assert not veh.on_road and on_drivable_area(veh)
    hw = make_env("highway", {"vehicles_count": 1, "duration": 2, "lanes_count": 2})
    hw.reset(seed=0)
    car = hw.unwrapped.vehicle  # lane centres y = 0 and 4, 4 m wide: the road is y in [-2, 6]
    for y, expected in ((-2.0 - JUNCTION_MARGIN_M / 2, False), (5.9, True), (6.1, False)):
        car.position = np.array([car.position[0] + 100.0, y])
        assert on_drivable_area(car) is expected, y
