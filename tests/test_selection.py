"""motionlm.selection: good driving without labels (rules), by label, and "auto"."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from motionlm.config import ConfigError, from_dict, to_dict
from motionlm.scene import AGENT_TYPES, DRIVER_LABELS, MAP_KINDS, ROLE_SDC, good_agents
from motionlm.selection import (
    RULES,
    WINDOW_FIRST_T0,
    WINDOW_MIN_FUTURE_S,
    WINDOW_STRIDE_STEPS,
    GoodDrivingConfig,
    box_overlaps,
    count_windows,
    dataset_selection,
    good_agents_by_rules,
    longest_run,
    rule_report,
    scene_mode,
    select_good,
)
from tests.fixtures import hand_scene, lane_lines, toy_scenes

LOGGED = DRIVER_LABELS.index("logged")
DT, T = 0.1, 60  # 6 s scenes
t = np.arange(T) * DT


def logged_scene(xy, agent_type=None, role=None, lanes=(0.0, 8.0), length=5.0, width=2.0):
    """A real-log-like scene: every driver "logged", heading from the motion, lane centres
    along x at `lanes` (y)."""
    xy = np.asarray(xy, np.float64)
    A = xy.shape[0]
    d = np.gradient(xy, DT, axis=1)
    moving = np.linalg.norm(d, axis=-1) > 0.1
    heading = np.where(moving, np.arctan2(d[..., 1], d[..., 0]), 0.0)
    return hand_scene(
        xy,
        lane_lines(lanes, -100, 400, 60) if lanes else np.zeros((0, 2, 2)),
        heading=heading,
        speed=np.linalg.norm(d, axis=-1),
        driver=np.full(A, LOGGED),
        agent_type=agent_type,
        role=role,
        length=length,
        width=width,
        road_kind=np.zeros(len(lanes), np.int8) if lanes else np.zeros(0, np.int8),
        dt=DT,
    )


def track(x, y):
    return np.stack([np.broadcast_to(x, (T,)), np.broadcast_to(y, (T,))], -1)


def braking_x(v0=15.0, decel=10.0, t_brake=2.0):
    """x(t) of a car at v0 that brakes at `decel` from t_brake until it stands."""
    tb = np.clip(t - t_brake, 0.0, v0 / decel)
    return v0 * np.minimum(t, t_brake) + v0 * tb - 0.5 * decel * tb**2


def test_smooth_car_passes_every_rule_and_a_hard_brake_fails_acceleration():
    smooth = track(15.0 * t + 0.25 * t**2, 0.0)  # 0.5 m/s^2
    brake = track(braking_x() + 200.0, 8.0)  # its own lane, far away
    sc = logged_scene([smooth, brake])
    rep = rule_report(sc, GoodDrivingConfig())
    assert set(rep) == set(RULES)
    assert all(bool(rep[r][0]) for r in RULES)
    assert not rep["acceleration"][1]
    # every other rule passes for the braking car: the failure is the brake alone
    assert all(bool(rep[r][1]) for r in RULES if r not in ("acceleration", "jerk"))
    assert good_agents_by_rules(sc, GoodDrivingConfig()).tolist() == [True, False]
    # a 5 m/s^2 brake is within the 6 m/s^2 default (its onset jerk is above 10 m/s^3)
    gentle = logged_scene([track(braking_x(decel=5.0), 0.0)])
    rep = rule_report(gentle, GoodDrivingConfig())
    assert rep["acceleration"].tolist() == [True]
    assert rule_report(gentle, GoodDrivingConfig(max_accel=4.0))["acceleration"].tolist() == [False]


def test_overlapping_boxes_fail_the_overlap_rule():
    a = track(15.0 * t, 0.0)
    b = track(15.0 * t + 3.0, 0.0)  # 3 m ahead, 5 m long cars: boxes overlap
    c = track(15.0 * t + 100.0, 0.0)  # far ahead
    rep = rule_report(logged_scene([a, b, c]), GoodDrivingConfig())
    assert rep["overlap"].tolist() == [False, False, True]
    assert rep["lane"].tolist() == [True, True, True]


def test_separating_axis_on_rotated_boxes():
    """A 5 x 2 m box at the origin and one turned 45 deg at (x, 0): its extent along x is
    2.5 cos 45 + 1 sin 45 = 2.475 m, so the boxes overlap below x = 4.975 m."""

    def hit(x, y=0.0, h=np.pi / 4):
        xy = np.array([[[0.0, 0.0]], [[x, y]]])
        heading = np.array([[0.0], [h]])
        out = box_overlaps(
            xy, heading, np.array([5.0, 5.0]), np.array([2.0, 2.0]), np.ones((2, 1), bool)
        )
        return out.tolist()

    assert hit(4.9) == [True, True]
    assert hit(5.0) == [False, False]
    # axis-aligned: overlap iff |dx| < 5 and |dy| < 2; circles overlap at (3.2, 2.1), boxes do not
    assert hit(3.2, 1.9, 0.0) == [True, True]
    assert hit(3.2, 2.1, 0.0) == [False, False]
    # an invalid step never overlaps
    xy = np.zeros((2, 2, 2))
    valid = np.array([[True, True], [False, False]])
    assert box_overlaps(xy, np.zeros((2, 2)), np.full(2, 5.0), np.full(2, 2.0), valid).tolist() == [
        False,
        False,
    ]


def test_off_lane_car_fails_and_maps_without_lanes_follow_no_lanes():
    on = track(15.0 * t, 2.0)  # 2 m from the y=0 centre line: within 2.5 m
    off = track(15.0 * t, -4.0)  # 4 m from it, 12 m from y=8
    rep = rule_report(logged_scene([on, off]), GoodDrivingConfig())
    assert rep["lane"].tolist() == [True, False]
    assert rule_report(logged_scene([on, off]), GoodDrivingConfig(max_lane_offset_m=4.5))[
        "lane"
    ].tolist() == [True, True]
    bare = logged_scene([on], lanes=())
    assert rule_report(bare, GoodDrivingConfig())["lane"].tolist() == [False]
    assert rule_report(bare, GoodDrivingConfig(no_lanes="skip"))["lane"].tolist() == [True]
    # boundaries are not lane centres
    sc = logged_scene([on])
    kind = np.full(sc.road.num_polylines, MAP_KINDS.index("boundary_solid"), np.int8)
    sc = sc.replace(road=dataclasses.replace(sc.road, kind=kind))
    assert rule_report(sc, GoodDrivingConfig())["lane"].tolist() == [False]


def test_types_roles_and_length():
    car = track(15.0 * t, 0.0)
    ped = track(1.4 * t + 120.0, 1.0)  # walking along the lane centre, ahead of the car
    truck = track(12.0 * t + 150.0, 8.0)
    types = [AGENT_TYPES.index(x) for x in ("car", "pedestrian", "truck")]
    sc = logged_scene([car, ped, truck], agent_type=types, role=[ROLE_SDC, 0, 0])
    assert select_good(sc, GoodDrivingConfig()).tolist() == [True, False, True]
    rep = rule_report(sc, GoodDrivingConfig())
    assert rep["type"].tolist() == [True, False, True]
    assert rep["overlap"].tolist() == [True, False, True]  # not computed for the pedestrian
    ped_ok = GoodDrivingConfig(types=("pedestrian",))
    assert select_good(sc, ped_ok).tolist() == [False, True, False]
    assert select_good(sc, GoodDrivingConfig(roles=("sdc",))).tolist() == [True, False, False]
    assert select_good(sc, GoodDrivingConfig(roles=("predict",))).tolist() == [False] * 3
    # 2.9 s of consecutive valid steps is too short for min_valid_s = 3
    valid = np.ones((3, T), bool)
    valid[0, 30:] = False  # steps 0..29: 2.9 s
    valid[2, 10] = False  # a gap: runs of 1.0 s and 4.8 s
    sc2 = sc.replace(tracks=dataclasses.replace(sc.tracks, valid=valid))
    assert rule_report(sc2, GoodDrivingConfig())["length"].tolist() == [False, True, True]
    assert longest_run(valid).tolist() == [30, 60, 49]


def test_auto_is_label_on_labelled_scenes_and_rules_on_logged_ones():
    scenes = toy_scenes(4, num_agents=6, seed=3)
    cfg = GoodDrivingConfig()
    for sc in scenes:
        assert scene_mode(sc, cfg) == "label"
        assert np.array_equal(select_good(sc, cfg), good_agents(sc))
        assert np.array_equal(select_good(sc, GoodDrivingConfig(mode="label")), good_agents(sc))
    n_good = sum(int(good_agents(sc).sum()) for sc in scenes)
    assert n_good > 0
    sc = logged_scene([track(15.0 * t, 0.0)])
    assert scene_mode(sc, cfg) == "rules"
    assert select_good(sc, cfg).tolist() == [True]
    assert select_good(sc, GoodDrivingConfig(mode="label")).tolist() == [False]  # "logged"


def test_config_is_strict_and_names_the_key():
    from motionlm.train.loop import TrainConfig

    with pytest.raises(
        ConfigError, match=r"good_driving\.max_acel.*did you mean 'good_driving\.max_accel'"
    ):
        from_dict(TrainConfig, {"good_driving": {"max_acel": 5.0}})
    with pytest.raises(ConfigError, match=r"good_driving\.types.*'bus'"):
        from_dict(TrainConfig, {"good_driving": {"types": ["car", "bus"]}})
    with pytest.raises(ConfigError, match=r"good_driving\.roles.*'driver'"):
        GoodDrivingConfig(roles=("driver",))
    with pytest.raises(ConfigError, match=r"good_driving\.mode"):
        from_dict(TrainConfig, {"good_driving": {"mode": "labels"}})
    with pytest.raises(ConfigError, match=r"good_driving\.max_accel' must be > 0"):
        GoodDrivingConfig(max_accel=0.0)
    cfg = from_dict(TrainConfig, {"good_driving": {"mode": "rules", "roles": ["sdc"]}})
    assert cfg.good_driving == GoodDrivingConfig(mode="rules", roles=("sdc",))
    d = to_dict(TrainConfig())["good_driving"]
    assert d["mode"] == "auto" and d["types"] == ["car", "truck"] and d["max_accel"] == 6.0
    assert from_dict(TrainConfig, to_dict(TrainConfig())) == TrainConfig()


def test_runs_recorded_without_the_key_resume_as_label(tmp_path):
    import json

    from motionlm.train.finetune import finetune_base
    from motionlm.train.pretrain import resolve_config

    run = tmp_path / "run"
    run.mkdir()
    saved = {"mode": "finetune", "init": None, "lr": 1e-4}  # written before good_driving
    (run / "config.json").write_text(json.dumps(saved))
    cfg = resolve_config(finetune_base(), None, [], run, True, "finetune")
    assert cfg.good_driving == GoodDrivingConfig(mode="label")
    assert cfg.lr == 1e-4
    fresh = resolve_config(finetune_base(), None, [], tmp_path / "new", False, "finetune")
    assert fresh.good_driving.mode == "auto"


def test_window_selection_auto_equals_label_on_highway_like_data(tmp_path):
    from motionlm.dataset import Dataset, write_dataset
    from motionlm.features import FeatureConfig
    from motionlm.train.data import Source, WindowIndex
    from motionlm.train.loop import TrainConfig

    ds = Dataset(write_dataset(tmp_path / "toy", toy_scenes(5, seed=1)))
    ft = TrainConfig.finetune_defaults()
    feat = FeatureConfig()

    def build(good_driving):
        src = Source(ds, centre="good", good_driving=good_driving)
        return WindowIndex.build([src], feat, ft.window_stride, ft.min_future_tokens, 0)

    old, auto = build(None), build(GoodDrivingConfig())
    for name in ("source", "scene", "t0", "centre"):
        assert np.array_equal(getattr(old, name), getattr(auto, name))
    assert len(old) > 50
    # the defaults data info counts windows with are fine-tuning's
    assert WINDOW_FIRST_T0 == ft.window_start_step
    assert WINDOW_STRIDE_STEPS == ft.window_stride
    assert WINDOW_MIN_FUTURE_S == ft.min_future_tokens * feat.token_dt
    sel = dataset_selection(ds)
    assert sel["windows"] == len(auto)
    assert sel["agents"] == int(ds.index.num_good.sum())
    assert (sel["scenes_label"], sel["scenes_rules"], sel["by_rule"]) == (5, 0, {})
    # rules mode on the same data (no fast path): every scene read
    rules = dataset_selection(ds, GoodDrivingConfig(mode="rules"))
    assert rules["scenes_rules"] == 5 and set(rules["by_rule"]) == set(RULES)


def test_window_selection_by_rules_on_logged_data(tmp_path):
    from motionlm.dataset import Dataset, summary, write_dataset
    from motionlm.features import FeatureConfig
    from motionlm.train.data import Source, WindowIndex

    T2 = 100
    t2 = np.arange(T2) * DT

    def tr(x, y):
        return np.stack([x, np.full(T2, y)], -1)

    xy = [tr(15.0 * t2, 0.0), tr(15.0 * t2 + 3.0, 8.0 + 0 * t2), tr(15.0 * t2 + 60.0, -4.0)]
    xy[1] = tr(15.0 * t2 + 3.0, 0.0)  # overlaps agent 0
    scenes = []
    for i, (a, b) in enumerate([(0, 2), (0, 1)]):
        sub = np.stack([xy[a], xy[b]])
        d = np.gradient(sub, DT, axis=1)
        scenes.append(
            hand_scene(
                sub,
                lane_lines((0.0, 8.0), -100, 2000, 200),
                heading=np.arctan2(d[..., 1], d[..., 0]),
                speed=15.0,
                driver=np.full(2, LOGGED),
                scene_id=f"log-{i}",
                dt=DT,
            )
        )
    ds = Dataset(write_dataset(tmp_path / "log", scenes))
    src = Source(ds, centre="good", good_driving=GoodDrivingConfig())
    ix = WindowIndex.build([src], FeatureConfig(), 10, 8, 0)
    # scene 0: agent 0 good, agent 1 4 m off the lane; scene 1: both overlap -> nothing
    assert set(zip(ix.scene.tolist(), ix.centre.tolist())) == {(0, 0)}
    assert len(ix) == count_windows(np.ones((1, T2), bool), np.ones(1, bool), DT) == 6
    s = summary(ds)["good_driving"]
    assert (s["agents"], s["windows"], s["scenes_rules"]) == (1, 6, 2)
    assert s["by_rule"]["lane"]["agents"] == 3 and s["by_rule"]["overlap"]["agents"] == 2
    # label mode: "logged" drivers are never good -> the index refuses with the mode named
    from motionlm.train.data import WindowError

    with pytest.raises(WindowError, match=r"good_driving\.mode 'label'"):
        WindowIndex.build(
            [Source(ds, centre="good", good_driving=GoodDrivingConfig(mode="label"))],
            FeatureConfig(),
            10,
            8,
            0,
        )
