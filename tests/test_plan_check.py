"""The `checked` plan choice: overlap times on hand-built futures, and the policy's choice."""

from __future__ import annotations

import numpy as np
import pytest

from motionlm.agent.plan_check import CheckConfig, first_overlap_step, safe_rollouts
from motionlm.agent.policy import ModelPolicy
from motionlm.features import FeatureConfig

DT, T, A, N, H = 0.5, 16, 4, 16, 11
t = DT * np.arange(1, T + 1)


def straight_road(lead_gap: float | None = 30.0, lead_speed: float = 10.0):
    """Window features: the ego at the origin at 20 m/s, modeled agents 1-3 far off to the
    side, a context car (slot 5) `lead_gap` m ahead (centre to centre) at `lead_speed`."""
    f = np.zeros((N, H, 8), np.float32)
    v = np.zeros((N, H), bool)
    f[..., 2], f[..., 6], f[..., 7] = 1.0, 5.0, 2.0  # heading 0, 5 m x 2 m cars
    f[0, -1, 4] = 20.0
    v[0] = True
    for j in (1, 2, 3):
        f[j, -1, 1] = 100.0 + 10 * j
        v[j] = True
    if lead_gap is not None:
        f[5, -1, 0], f[5, -1, 4] = lead_gap, lead_speed
        v[5] = True
    xy = np.zeros((1, A, T, 2))
    xy[:, 1:, :, 1] = f[1:4, -1, 1][None, :, None]
    return f, v, xy


def test_overlap_with_a_constant_velocity_car_ahead_comes_when_the_boxes_touch():
    f, v, base = straight_road()
    xy = np.repeat(base, 3, axis=0)
    xy[0, 0, :, 0] = 20 * t  # keeps 20 m/s into a car 30 m ahead at 10 m/s
    xy[1, 0, :, 0] = np.minimum(20 * t, 10 * t + 15)  # settles 15 m behind it
    xy[2, 0, :, 0], xy[2, 0, :, 1] = 20 * t, 4.0  # the next lane: nobody there
    first = first_overlap_step(xy, f, v, DT)
    # Centre gap 30 - 10 t; discs 1.67 m from the centres, radius 1 + 0.3: touching below
    # 30 - 10 t = 2 * 1.67 + 2.6, i.e. t > 2.41 s: the first checked step after is 2.5 s.
    assert first.tolist() == [4, 6, 6]  # 6 = the 3 s horizon's steps: no overlap
    assert first_overlap_step(xy, f, v, DT, CheckConfig(horizon_s=2.0)).tolist() == [4, 4, 4]
    assert first_overlap_step(xy, f, v, DT, CheckConfig(margin_m=2.0))[1] == 6  # still free


def test_modeled_agents_move_as_the_rollout_predicts_and_padding_is_ignored():
    f, v, base = straight_road(lead_gap=None)
    xy = np.repeat(base, 2, axis=0)
    xy[:, 0, :, 0] = 20 * t
    xy[0, 1, :, 0], xy[0, 1, :, 1] = 20 * t + 3.0, 0.0  # rollout 0: agent 1 cuts in, 3 m ahead
    first = first_overlap_step(xy, f, v, DT)
    assert first.tolist() == [0, 6]  # the same car, elsewhere in rollout 1
    v[1] = False  # a padded slot never collides, wherever its numbers put it
    assert first_overlap_step(xy, f, v, DT).tolist() == [6, 6]


def test_safe_rollouts_keeps_the_free_ones_else_the_latest_overlap():
    assert safe_rollouts(np.array([6, 2, 6]), 6).tolist() == [True, False, True]
    assert safe_rollouts(np.array([1, 3, 3, 0]), 6).tolist() == [False, True, True, False]
    with pytest.raises(ValueError, match="horizon_s"):
        CheckConfig(horizon_s=0.0)


def _two_cluster_factory(seed: int):
    """10 rollouts whose agent 1 sits on the ego's path at 1 s, 6 slower ones without it."""

    def plan_fn(batch):
        v = float(np.hypot(*batch["agent_feat"][0, 0, -1, 4:6]))
        xy = np.zeros((16, A, T, 2))
        xy[:, 1:, :, 1] = 50.0  # modeled agents far to the side ...
        xy[:10, 0, :, 0] = v * t
        xy[:10, 1, :, 0], xy[:10, 1, :, 1] = v * 1.0, 0.0  # ... except a stopped car in 10
        xy[10:, 0, :, 0] = 0.5 * v * t
        return xy.astype(np.float32), np.zeros((16, A, T), np.int64)

    return plan_fn


@pytest.mark.parametrize("choice", ["mode", "checked"])
def test_checked_policy_avoids_the_colliding_majority(choice):
    from motionlm.sim.env import make_env

    env = make_env("highway", {"vehicles_count": 4, "duration": 2})
    env.reset(seed=100001)
    p = ModelPolicy(
        plan_fn_factory=_two_cluster_factory,
        features=FeatureConfig(),
        plan_choice=choice,
        name=choice,
    )
    p.reset(env, 100001)
    p.act(env)
    plan = p.last_plan
    v = env.unwrapped.vehicle
    travelled = float(np.linalg.norm(plan["chosen"][-1] - v.position))
    full = v.speed * T * DT
    if choice == "mode":  # the majority cluster (which the check would drop)
        assert travelled == pytest.approx(full, rel=0.02) and plan["kept"].all()
    else:
        assert travelled == pytest.approx(0.5 * full, rel=0.02)
        assert plan["kept"].tolist() == [False] * 10 + [True] * 6
        assert (plan["assignment"][:10] == -1).all() and (plan["assignment"][10:] >= 0).all()


def _lane_road(centres_y=(0.0, 4.0)):
    """A RoadMap with two lane centres along x and a road edge (not a centre) at y = -6."""
    from motionlm.scene import MAP_KINDS, RoadMap

    x = np.linspace(-50.0, 150.0, 10)
    ys = [*centres_y, -6.0]
    pts = np.stack([np.stack([x, np.full(10, y)], -1) for y in ys]).astype(np.float32)
    kind = [MAP_KINDS.index("centre")] * len(centres_y) + [MAP_KINDS.index("boundary_solid")]
    return RoadMap(
        points=pts,
        valid=np.ones((len(ys), 10), bool),
        kind=np.array(kind, np.int8),
        speed_limit=np.full(len(ys), 30.0, np.float32),
    )


def test_leaving_the_lanes_is_flagged_from_the_lane_centres():
    from motionlm.agent.plan_check import lane_centre_segments, leaves_road

    a, b = lane_centre_segments(_lane_road(), np.zeros(3))
    assert len(a) == 2 * 9  # the two centres' segments, not the edge
    ego = np.zeros((4, T, 2))
    ego[..., 0] = 20 * t
    ego[1, :, 1] = 2.0  # on the lane line between the two lanes: still on the road
    ego[2, :, 1] = np.minimum(t, 3.0) * 2.2  # drifts off the left lane (y > 6) by t = 3 s
    ego[3, :, 1] = -2.5  # right of the right lane
    assert leaves_road(ego, a, b, DT).tolist() == [False, False, True, True]
    assert not leaves_road(ego, a, b, DT, CheckConfig(horizon_s=2.5))[2]  # y = 5.5 at 2.5 s
    assert not leaves_road(ego, a, b, DT, CheckConfig(lane_half_width_m=None)).any()
    assert not leaves_road(ego, a[:0], b[:0], DT).any()  # no map: no check
    # In another frame (origin 10 m up, turned 90 degrees) the same points are judged alike.
    origin = np.array([0.0, 10.0, np.pi / 2])
    a2, b2 = lane_centre_segments(_lane_road(), origin)
    from motionlm.features import to_frame

    ego2 = to_frame(ego, origin)
    assert leaves_road(ego2, a2, b2, DT).tolist() == [False, False, True, True]
    # The tiers: collision-free and on the road; else collision-free; else latest overlap.
    assert safe_rollouts(np.array([6, 6, 2]), 6, np.array([True, False, False])).tolist() == [
        False,
        True,
        False,
    ]
    assert safe_rollouts(np.array([6, 2]), 6, np.array([True, False])).tolist() == [True, False]


def test_a_straight_plan_on_a_real_highway_stays_on_the_road():
    from motionlm.agent.plan_check import lane_centre_segments, leaves_road
    from motionlm.features import make_window
    from motionlm.sim.env import make_env
    from motionlm.sim.recorder import SceneRecorder

    cfg = FeatureConfig()
    env = make_env("highway", {"vehicles_count": 10, "duration": 2})
    for seed in (100000, 100001, 100002):
        env.reset(seed=seed)
        rec = SceneRecorder(env, ego_label="learner")
        rec.record()
        scene = rec.recent_scene(cfg.history_steps)
        w = make_window(scene, scene.tracks.num_steps - 1, scene.ego, cfg)
        speed = float(np.hypot(*w.agent_feat[0, -1, 4:6]))
        ego = np.zeros((2, T, 2))
        ego[:, :, 0] = speed * t
        ego[1, :, 1] = 8.0  # two lanes over from wherever the ego is: off a 4-lane road
        a, b = lane_centre_segments(scene.road, w.origin)
        off = leaves_road(ego, a, b, DT)
        lane = env.unwrapped.vehicle.lane_index[2]
        assert not off[0], seed
        if lane >= 2:  # two lanes to the left of lanes 2 and 3 is off the road
            assert off[1], seed


def test_brake_plan_stops_at_the_kinematic_distance_along_the_heading():
    from motionlm.agent.plan_check import brake_plan

    last = np.array([1.0, 2.0, 0.0, 1.0, 0.0, 20.0, 5.0, 2.0])  # heading +y at 20 m/s
    b = brake_plan(last, T, DT, 5.0)
    s = b[:, 1] - 2.0
    assert np.allclose(b[:, 0], 1.0)
    assert s[1] == pytest.approx(20 * 1.0 - 2.5 * 1.0)  # t = 1 s: 17.5 m
    assert s[7:] == pytest.approx(np.full(T - 7, 40.0))  # stopped after 4 s, 40 m on
    with pytest.raises(ValueError, match="decel"):
        brake_plan(last, T, DT, -1.0)


def test_braking_overlaps_later_than_driving_on_only_where_it_can_stop_short():
    from motionlm.agent.plan_check import brake_first_overlap, brake_plan

    for gap, lead_v, want_brake, want_drive in ((30.0, 10.0, 6, 4), (20.0, 0.0, 1, 1)):
        f, v, base = straight_road(lead_gap=gap, lead_speed=lead_v)
        xy = np.repeat(base, 2, axis=0)
        xy[:, 0, :, 0] = 20 * t  # every proposal keeps 20 m/s
        assert first_overlap_step(xy, f, v, DT).tolist() == [want_drive] * 2
        b = brake_plan(f[0, -1], T, DT, 5.0)
        # 30 m ahead at 10 m/s: the gap 30 - 10 t + 2.5 t^2 never falls below the 5.9 m
        # of touching discs. A stopped car 20 m ahead: braking covers 14.1 m by 0.86 s.
        assert brake_first_overlap(xy, b, f, v, DT) == want_brake


def _factory(fill):
    """A plan_fn factory: 16 rollouts, modeled agents 1-3 50 m aside, then `fill(xy, speed)`
    (the ego's speed) sets the paths that matter."""

    def factory(seed: int):
        def plan_fn(batch):
            speed = float(np.hypot(*batch["agent_feat"][0, 0, -1, 4:6]))
            xy = np.zeros((16, A, T, 2))
            xy[:, 1:, :, 1] = 50.0
            xy[:, 0, :, 0] = speed * t
            fill(xy, speed)
            return xy.astype(np.float32), np.zeros((16, A, T), np.int64)

        return plan_fn

    return factory


def _stopped_car(xy, speed):  # every rollout keeps its speed into agent 1, stopped 2 s ahead
    xy[:, 1, :, 0], xy[:, 1, :, 1] = 2.0 * speed, 0.0


def _drifting(xy, speed):  # every rollout free, drifting 6 m/s aside: off a 4-lane road by 3 s
    xy[:, 0, :, 1] = 6.0 * t * np.where(np.arange(16) % 2, 1.0, -1.0)[:, None]


_stopped_car_factory = _factory(_stopped_car)


def _first_plan(fill, brake, shift_y=0.0):
    """The checked policy's first plan (with `check_brake=brake`) on a 1-car highway, and the
    ego's (ahead, aside) displacement to its end; `shift_y` moves the ego sideways first."""
    from motionlm.sim.env import make_env

    env = make_env("highway", {"vehicles_count": 1, "duration": 2})
    env.reset(seed=100001)
    env.unwrapped.vehicle.position = env.unwrapped.vehicle.position + np.array([0.0, shift_y])
    p = ModelPolicy(
        plan_fn_factory=_factory(fill),
        features=FeatureConfig(),
        plan_choice="checked",
        check_brake=brake,
    )
    p.reset(env, 100001)
    p.act(env)
    v = env.unwrapped.vehicle
    return p.last_plan, p.last_plan["chosen"][-1] - v.position, float(v.speed)


@pytest.mark.parametrize("brake", [None, 5.0])
def test_checked_policy_brakes_when_every_proposal_runs_into_a_car(brake):
    plan, (ahead, side), speed = _first_plan(_stopped_car, brake)
    assert plan["free"] == 0 and plan["fallback"] == (brake is not None)
    if brake is None:  # the latest-overlapping proposal: on at full speed
        assert np.hypot(ahead, side) == pytest.approx(speed * T * DT, rel=0.02)
    else:  # stops v^2 / (2 a) ahead (5 s at 5 m/s^2 from highway-env's 25 m/s), one lane over
        assert ahead == pytest.approx(speed**2 / (2 * brake), rel=0.02)
        assert abs(side) == pytest.approx(4.0, abs=0.1)  # the car ahead is in its own lane


def test_check_brake_needs_the_checked_choice_and_a_feasible_deceleration():
    from motionlm.agent.policy import PolicyError

    for choice, a in (("mode", 5.0), ("checked", 0.0), ("checked", 9.0)):
        with pytest.raises(PolicyError, match="check_brake"):
            ModelPolicy(
                plan_fn_factory=_stopped_car_factory,
                features=FeatureConfig(),
                plan_choice=choice,
                check_brake=a,
            )


def test_braking_others_checks_a_lead_that_keeps_braking_as_its_history_shows():
    from motionlm.agent.plan_check import braking_decel

    f, v, base = straight_road(lead_gap=12.0, lead_speed=22.0)
    f[5, -3, 4], f[5, -2, 4] = 23.2, 22.6  # the lead has slowed 6 m/s^2 over 0.2 s
    dec = braking_decel(f, v, 0.1)
    assert dec[5] == pytest.approx(6.0) and dec[0] == 0.0  # the ego's history: 0 -> 20 m/s
    assert braking_decel(f, v, 0.1, frames=1)[5] == pytest.approx(6.0)
    v1 = v.copy()
    v1[5, :-1] = False  # one valid frame: nothing to read a deceleration from
    assert braking_decel(f, v1, 0.1)[5] == 0.0
    xy = base.copy()
    xy[0, 0, :, 0] = 20 * t  # the ego keeps 20 m/s behind a 22 m/s lead 12 m ahead
    assert first_overlap_step(xy, f, v, DT).tolist() == [6]  # at constant velocity: free
    # Braking on: gap 12 + 2 t - 3 t^2 falls below the 5.9 m of touching discs at 1.79 s.
    cfg = CheckConfig(braking_others=True)
    assert first_overlap_step(xy, f, v, DT, cfg, hist_dt=0.1).tolist() == [3]
    with pytest.raises(ValueError, match="accel_frames"):
        CheckConfig(accel_frames=0)


def test_brake_plan_moves_one_lane_sideways_on_a_smoothstep():
    from motionlm.agent.plan_check import BRAKE_SHIFT_S, brake_plan

    last = np.array([0.0, 0.0, 1.0, 0.0, 20.0, 0.0, 5.0, 2.0])  # heading +x
    b = brake_plan(last, T, DT, 5.0, shift_m=4.0)
    side = b[:, 1]
    assert side[1] == pytest.approx(2.0)  # t = 1 s: half of BRAKE_SHIFT_S, half the shift
    assert side[round(BRAKE_SHIFT_S / DT) - 1 :] == pytest.approx(4.0)
    assert b[:, 0] == pytest.approx(brake_plan(last, T, DT, 5.0)[:, 0])  # the same braking
    assert brake_plan(last, T, DT, 5.0, shift_m=-4.0)[-1, 1] == pytest.approx(-4.0)


def test_brake_plans_follow_the_lane_into_lane_centres_whatever_the_heading():
    from motionlm.agent.plan_check import brake_plans, lane_axis, lane_centre_segments

    a, b = lane_centre_segments(_lane_road((0.0, 4.0)), np.zeros(3))
    # 0.8 m right of the lane at y = 0 (y = -0.8), heading 0.1 rad to the left of the lane.
    h = 0.1
    last = np.array([0.0, -0.8, np.cos(h), np.sin(h), 20 * np.cos(h), 20 * np.sin(h), 5.0, 2.0])
    d, off = lane_axis(last[:2], h, a, b)
    assert d == pytest.approx([1.0, 0.0]) and off == pytest.approx(-0.8)
    own, left, right = brake_plans(last, T, DT, 5.0, a, b)
    assert own[-1] == pytest.approx([40.0, 0.0])  # 20 m/s at 5 m/s^2 stops 40 m on, centred
    assert left[-1] == pytest.approx([40.0, 4.0]) and right[-1] == pytest.approx([40.0, -4.0])
    # Driving the other way, "left" is -y; without a map the heading is the direction.
    back = last.copy()
    back[2:6] = [-1.0, 0.0, -20.0, 0.0]
    assert brake_plans(back, T, DT, 5.0, a, b)[1][-1] == pytest.approx([-40.0, -4.0])
    no_map = brake_plans(last, T, DT, 5.0, a[:0], b[:0])[0]
    assert no_map[-1] == pytest.approx(last[:2] + 40.0 * np.array([np.cos(h), np.sin(h)]))


def _ring_road(radii=(20.0, 24.0), points=73):
    """A RoadMap of two concentric circular lane centres about the origin (a roundabout's ring),
    polylines every 5 degrees, counter-clockwise."""
    from motionlm.scene import MAP_KINDS, RoadMap

    ang = np.linspace(0.0, 2 * np.pi, points)
    pts = np.stack([np.stack([r * np.cos(ang), r * np.sin(ang)], -1) for r in radii])
    return RoadMap(
        points=pts.astype(np.float32),
        valid=np.ones((len(radii), points), bool),
        kind=np.full(len(radii), MAP_KINDS.index("centre"), np.int8),
        speed_limit=np.full(len(radii), 15.0, np.float32),
    )


def test_brake_plans_follow_a_curved_lane_where_a_straight_plan_leaves_the_road():
    from motionlm.agent.plan_check import (
        BRAKE_SHIFT_S,
        _braking_distance,
        brake_plan,
        brake_plans,
        lane_axis,
        lane_centre_segments,
        leaves_road,
    )

    a, b = lane_centre_segments(_ring_road(), np.zeros(3))
    # On the inner ring (r = 20 m) at angle 0, 0.5 m outside its centre, moving
    # counter-clockwise (+y) at 8 m/s.
    last = np.array([20.5, 0.0, 0.0, 1.0, 0.0, 8.0, 5.0, 2.0])
    d, off = lane_axis(last[:2], np.pi / 2, a, b)
    hold = brake_plans(last, T, DT, 0.0, a, b, lanes=(0,))[0]
    brake, left, right = brake_plans(last, T, DT, 3.0, a, b)
    r = np.linalg.norm(hold, axis=-1)
    # Polyline chords sag 0.08 m below the circle between points 5 degrees apart.
    assert r[round(BRAKE_SHIFT_S / DT) - 1 :] == pytest.approx(20.0, abs=0.1)  # into the centre
    angle = np.unwrap(np.arctan2(hold[:, 1], hold[:, 0]))
    assert angle[-1] * 20.0 == pytest.approx(8.0 * T * DT, rel=0.02)  # 64 m of arc
    stop = float(_braking_distance(np.asarray(8.0), np.asarray(3.0), np.asarray(10.0)))
    b_angle = np.unwrap(np.arctan2(brake[:, 1], brake[:, 0]))
    assert b_angle[-1] * 20.0 == pytest.approx(stop, rel=0.02)  # stops 10.7 m on, along the arc
    # Counter-clockwise, left is toward the centre: the other lanes 4 m in and out.
    assert np.linalg.norm(left[-1]) == pytest.approx(16.0, abs=0.1)
    assert np.linalg.norm(right[-1]) == pytest.approx(24.0, abs=0.1)
    assert not leaves_road(np.stack([hold, brake, right]), a, b, DT).any()
    straight = brake_plan(last, T, DT, 0.0, -off, d)  # the lane's tangent, as before
    assert leaves_road(straight[None], a, b, DT)[0]


@pytest.mark.parametrize("brake", [None, 5.0])
def test_checked_policy_keeps_its_lane_when_every_free_proposal_leaves_the_road(brake):
    plan, (ahead, side), speed = _first_plan(_drifting, brake)
    assert plan["free"] == 16 and plan["on_road"] == 0 and plan["fallback"] == (brake is not None)
    if brake is None:  # a drifting proposal: 48 m sideways by 8 s
        assert abs(side) == pytest.approx(48.0, abs=0.5)
    else:  # along its lane's centre (where highway-env spawns it) at the proposals' pace:
        # their path length, speed ahead and 6 m/s aside
        assert ahead == pytest.approx(np.hypot(speed, 6.0) * T * DT, rel=0.01)
        assert side == pytest.approx(0.0, abs=0.05)


def test_free_pace_is_the_median_path_length_of_the_plans():
    from motionlm.agent.plan_check import free_pace

    last = np.array([10.0, 5.0, 1.0, 0.0, 8.0, 0.0, 5.0, 2.0])
    xy = np.zeros((3, T, 2))
    for r, v in enumerate((6.0, 8.0, 20.0)):  # straight on at 6, 8, 20 m/s
        xy[r] = last[:2] + np.stack([v * t, 0 * t], -1)
    xy[2, :, 1] += 3.0 * t  # and the fastest drifting aside: longer still
    assert free_pace(xy, last) == pytest.approx(8.0 * t)
    ring = np.stack([20 * np.cos(t / 4), 20 * np.sin(t / 4)], -1)  # 5 m/s round a 20-m circle
    pace = free_pace(ring[None], np.array([20.0, 0.0, 0.0, 1.0, 0.0, 5.0, 5.0, 2.0]))
    assert pace == pytest.approx(5.0 * t, rel=1e-3)  # the arc, less the chords' sag


def test_checked_policy_steers_back_onto_the_road_from_just_off_it():
    """From 2.8 m outside the outer lane's centre (0.8 m past the check's 2 m), holding back into
    that lane counts as on the road once the move is done; proposals drifting further do not."""
    from motionlm.sim.env import make_env

    env = make_env("highway", {"vehicles_count": 1, "duration": 2})
    env.reset(seed=100001)
    y0 = float(env.unwrapped.vehicle.position[1])
    outer = max(float(la.position(0, 0)[1]) for la in env.unwrapped.road.network.lanes_list())
    plan, (ahead, side), speed = _first_plan(_drifting, 5.0, shift_y=outer + 2.8 - y0)
    assert plan["free"] == 16 and plan["on_road"] == 0 and plan["fallback"]
    assert side == pytest.approx(-2.8, abs=0.1)  # back to the centre of the lane it left
    assert ahead == pytest.approx(np.hypot(speed, 6.0) * T * DT, rel=0.01)  # at their pace


def test_lane_plans_take_the_routes_branch_at_a_fork_the_lane_carries_on_past():
    """A straight lane along x and an exit leaving it at 30 degrees from x = 40, starting 2.5 m
    to the left of its centre line (as highway-env's roundabout exits start off the ring's).
    The lane's own line carries on straight; with a route that takes the exit, the plan does."""
    from motionlm.agent.plan_check import lane_plans, route_path

    main = np.stack([np.linspace(0.0, 150.0, 151), np.zeros(151)], -1)
    k = np.linspace(0.0, 80.0, 81)
    exit_ = np.array([40.0, 2.5]) + k[:, None] * np.array([np.cos(np.pi / 6), np.sin(np.pi / 6)])
    a = np.concatenate([main[:-1], exit_[:-1]])
    b = np.concatenate([main[1:], exit_[1:]])
    last = np.array([20.0, 0.0, 1.0, 0.0, 10.0, 0.0, 5.0, 2.0])  # 10 m/s along +x
    pace = 10.0 * t  # 80 m
    lane = lane_plans(last, pace, DT, a, b, lanes=(0,))[0]
    assert lane[-1] == pytest.approx([100.0, 0.0], abs=0.1)
    route = np.concatenate([main[:41], exit_])
    along = lane_plans(last, pace, DT, a, b, lanes=(0,), route=route)[0]
    joint = float(np.linalg.norm(exit_[0] - main[40]))  # the 2.5 m step onto the exit
    end = exit_[0] + (80.0 - 20.0 - joint) * np.array([np.cos(np.pi / 6), np.sin(np.pi / 6)])
    assert along[-1] == pytest.approx(end, abs=0.1)
    # 80 m of route; the 5-m samples' chords cut the joint's corner by less than a metre
    steps = np.linalg.norm(np.diff(np.vstack([last[:2], along]), axis=0), axis=-1)
    assert 79.0 < steps.sum() <= 80.0
    # A route the ego is not on (7 m aside), or one it drives against, is not followed.
    assert route_path(np.array([20.0, 7.0]), 0.0, route, pace) is None
    assert route_path(np.array([20.0, 0.0]), np.pi, route, pace) is None
    centre, normal, off = route_path(np.array([20.0, -1.5]), 0.0, route, pace)
    assert centre[0] == pytest.approx([25.0, 0.0])  # 5 m on (pace 10 m/s x 0.5 s), on the route
    assert off == pytest.approx(-1.5) and normal[0] == pytest.approx([0.0, 1.0])


def _swerving(xy, speed):  # every rollout free, swerving 12 m/s aside: off a ring within 1 s
    xy[:, 0, :, 1] = 12.0 * t * np.where(np.arange(16) % 2, 1.0, -1.0)[:, None]


def test_checked_policy_leaves_the_roundabout_by_its_routes_exit():
    """On the ring's last metres before the north exit, with every proposal free but drifting
    off the road, the fallback follows the ego's route out of the exit; a policy that has no
    route follows the ring on."""
    from motionlm.sim.env import make_env

    env = make_env("roundabout", {"duration": 2})
    env.reset(seed=930000)
    u = env.unwrapped
    ring = u.road.network.get_lane(("ee", "nx", 1))
    v = u.vehicle
    v.lane_index, v.lane = ("ee", "nx", 1), ring
    v.position = ring.position(ring.length - 6.0, 0.0)
    v.heading, v.speed = ring.heading_at(ring.length - 6.0), 8.0
    ends = {}
    for with_route in (True, False):
        if not with_route:
            u._motionlm_route = None
        p = ModelPolicy(
            plan_fn_factory=_factory(_swerving),
            features=FeatureConfig(),
            plan_choice="checked",
            check_brake=5.0,
        )
        p.reset(env, 930000)
        p.act(env)
        plan = p.last_plan
        assert plan["free"] == 16 and plan["on_road"] == 0 and plan["fallback"]
        ends[with_route] = np.asarray(plan["chosen"])[-1]
    exit_road = ends[True]  # 8 s at 8 m/s: out along the exit's straight road
    assert abs(exit_road[0] - 2.0) < 1.0 and exit_road[1] < -42.5
    assert np.linalg.norm(ends[False]) == pytest.approx(24.0, abs=1.0)  # still on the ring


def test_other_cars_move_in_their_lanes_frame_round_a_ring_and_straight_on_a_straight_lane():
    from motionlm.agent.plan_check import follow_lanes, lane_centre_segments

    a, b = lane_centre_segments(_ring_road(), np.zeros(3))
    # On the outer ring (r = 24 m) at angle 0, 0.5 m outside its centre, counter-clockwise
    # (+y) at 10 m/s, drifting outwards at 0.2 m/s; and a car crossing the ring radially.
    p = np.array([[24.5, 0.0], [0.0, 22.0]])
    heading = np.array([np.pi / 2, np.pi / 2])
    disp = np.stack([np.stack([0.2 * t, 10.0 * t], -1), np.stack([0 * t, 10.0 * t], -1)])
    disp[1] = np.stack([0.0 * t, 10.0 * t], -1)
    xy, h, on = follow_lanes(p, heading, disp, a, b)
    assert on.tolist() == [True, False]  # the second points across its lanes: straight on
    assert xy[1] == pytest.approx(p[1] + disp[1]) and h[1] == pytest.approx(np.pi / 2)
    r = np.linalg.norm(xy[0], axis=-1)
    assert r == pytest.approx(24.5 + 0.2 * t, abs=0.1)  # round the ring at its offset + drift
    arc = np.unwrap(np.arctan2(xy[0, :, 1], xy[0, :, 0])) * 24.0
    assert arc[-1] == pytest.approx(10.0 * T * DT, rel=0.02)  # 80 m along the ring
    tangent = np.unwrap(np.arctan2(xy[0, :, 1], xy[0, :, 0])) + np.pi / 2
    assert np.abs(np.angle(np.exp(1j * (h[0] - tangent)))).max() < np.radians(6.0)  # turns
    # On straight lanes the lane frame is the straight motion itself.
    xs = np.linspace(-100.0, 300.0, 81)
    sa = np.concatenate([np.stack([xs[:-1], np.full(80, y)], -1) for y in (0.0, 4.0)])
    sb = np.concatenate([np.stack([xs[1:], np.full(80, y)], -1) for y in (0.0, 4.0)])
    q = np.array([[10.0, 1.2], [30.0, 3.7]])
    hd = np.array([0.05, -0.1])
    dq = np.stack([np.stack([25.0 * t, 1.0 * t], -1), np.stack([20.0 * t, -2.0 * t], -1)])
    xy, h, on = follow_lanes(q, hd, dq, sa, sb)
    assert on.all() and np.abs(xy - (q[:, None] + dq)).max() < 1e-9
    assert h == pytest.approx(np.broadcast_to(hd[:, None], h.shape))


def test_a_ring_car_is_checked_round_the_ring_not_off_it_along_its_tangent():
    """The ego waits at the ring's edge (on the outer lane, at 90 degrees); a context car on the
    outer lane at 30 degrees comes round counter-clockwise at 10 m/s and is on the ego within
    3 s. At constant velocity along its heading it runs off the ring and misses."""
    from motionlm.agent.plan_check import forecast_others, lane_centre_segments

    lanes = lane_centre_segments(_ring_road(), np.zeros(3))
    f = np.zeros((N, H, 8), np.float32)
    v = np.zeros((N, H), bool)
    f[..., 6], f[..., 7] = 5.0, 2.0
    f[0, -1, :4] = [0.0, 24.0, 0.0, -1.0]  # the ego, stopped, facing the centre
    v[0] = True
    th = np.radians(30.0)
    f[5, -1, :6] = [24 * np.cos(th), 24 * np.sin(th), -np.sin(th), np.cos(th), 0, 0]
    f[5, -1, 4:6] = 10.0 * f[5, -1, 2:4]
    v[5] = True
    xy = np.zeros((1, A, T, 2))
    xy[:, 0] = [0.0, 24.0]  # the ego's plan: stay
    xy[:, 1:, :, 0] = 200.0
    v[1:4] = False
    assert first_overlap_step(xy, f, v, DT).tolist() == [6]  # straight: free
    fc = forecast_others(f, v, A, 6, DT, lanes=lanes)
    assert (fc.cars == 5).sum() == 2  # the straight motion and, beside it, the lane-frame one
    first = first_overlap_step(xy, f, v, DT, forecast=fc)
    # Round the ring: 25.1 m of arc to the ego; its front disc (1.67 m ahead) comes within the
    # discs' reach (2 x 1.3 m) of the ego's middle one after 20.8 m, past 2.0 s: the 2.5-s step.
    assert first.tolist() == [4]
    off = forecast_others(f, v, A, 6, DT, CheckConfig(along_lanes=False), lanes=lanes)
    assert first_overlap_step(xy, f, v, DT, forecast=off).tolist() == [6]


def test_followers_are_the_cars_behind_in_the_egos_line_and_the_fallback_leaves_them_out():
    from motionlm.agent.plan_check import brake_first_overlap, brake_plan, followers

    f, v, base = straight_road(lead_gap=None)
    for slot, (x, y, h) in {5: (-9.0, 0.5, 0.0), 6: (-9.0, 4.0, 0.0), 7: (20.0, 0.0, 0.0)}.items():
        f[slot, -1, :6] = [x, y, np.cos(h), np.sin(h), 20.0 * np.cos(h), 0.0]
        v[slot] = True
    f[8, -1, :6] = [-9.0, 0.0, -1.0, 0.0, -20.0, 0.0]  # behind, the other way
    v[8] = True
    who = followers(f, v)
    assert np.flatnonzero(who).tolist() == [5]  # not the next lane's, the lead, the oncoming
    # Braking at 6 m/s^2 from 20 m/s with a car 9 m behind at 20 m/s: it drives into the ego.
    xy = np.repeat(base, 1, axis=0)
    b = brake_plan(f[0, -1].astype(np.float64), T, DT, 6.0)
    f[7, -1, 0] = 200.0  # the lead out of the way
    assert brake_first_overlap(xy, b, f, v, DT) < 6
    assert brake_first_overlap(xy, b, f, v, DT, ignore=who) == 6


def test_on_straight_lanes_the_forecast_is_the_straight_motion_alone():
    from motionlm.agent.plan_check import forecast_others

    f, v, _ = straight_road(lead_gap=30.0)
    f[5, -1, 5] = 1.0  # the lead drifting sideways, 1 m/s
    xs = np.linspace(-100.0, 300.0, 81)
    sa = np.concatenate([np.stack([xs[:-1], np.full(80, y)], -1) for y in (0.0, 4.0)])
    sb = np.concatenate([np.stack([xs[1:], np.full(80, y)], -1) for y in (0.0, 4.0)])
    cfg = CheckConfig(braking_others=True)
    with_lanes = forecast_others(f, v, A, 6, DT, cfg, lanes=(sa, sb))
    straight = forecast_others(f, v, A, 6, DT, cfg)
    assert len(with_lanes.cars) == len(straight.cars) == (N - A) + (N - 1)
    assert np.array_equal(with_lanes.xy, straight.xy)
