"""Local WOSAC-style realism: hand-built features and estimators, the log beats a baseline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from motionlm.agent.sim_agents import constant_velocity_rollouts, logged_rollouts
from motionlm.eval.motion_metrics import box_corners
from motionlm.eval.realism import (
    FeatureSpec,
    box_signed_distance,
    histogram_log_likelihood,
    interaction_features,
    kinematic_features,
    road_edge_distance,
    scene_realism,
)
from motionlm.realdata import list_records, read_record
from tests.realdata_paths import AV2_DIR, WOMD_FILE


def test_kinematics_of_a_known_motion():
    t = 0.1 * np.arange(20)
    x = 3.0 * t + 0.5 * 2.0 * t**2  # 3 m/s, +2 m/s^2
    h = 0.2 * t  # 0.2 rad/s
    f = kinematic_features(x[None], np.zeros((1, 20)), h[None], 0.1)
    assert np.isnan(f["linear_speed"][0, 0]) and np.isnan(f["linear_acceleration"][0, 1])
    assert f["linear_speed"][0, 1] == pytest.approx(3.1)  # mean speed over the first 0.1 s
    assert np.allclose(f["linear_acceleration"][0, 2:], 2.0)
    assert np.allclose(f["angular_speed"][0, 1:], 0.2) and np.allclose(
        f["angular_acceleration"][0, 2:], 0
    )


def test_box_distance_and_collision():
    a = box_corners(np.zeros(2), 0.0, 4.0, 2.0)
    gap = box_corners(np.array([7.0, 0.0]), 0.0, 4.0, 2.0)  # 3 m bumper gap
    over = box_corners(np.array([3.5, 0.0]), 0.0, 4.0, 2.0)  # 0.5 m overlap
    diag = box_corners(np.array([4.0, 4.0]), 0.0, 2.0, 2.0)  # corner (1, 1) to (3, 3)
    assert box_signed_distance(a, gap) == pytest.approx(3.0)
    assert box_signed_distance(a, over) == pytest.approx(-0.5)
    assert box_signed_distance(a, diag) == pytest.approx(math.hypot(1.0, 2.0))
    # Two cars meeting head-on: a collision once they overlap, time to collision before it.
    x = np.array([[0.0, 1.0, 2.0, 3.0], [10.0, 9.0, 8.0, 5.0]])
    y = np.zeros_like(x)
    h = np.array([[0.0] * 4, [0.0] * 4])  # same heading: the second one is ahead
    f = interaction_features(
        x, y, h, np.ones_like(x, bool), np.full(2, 4.0), np.full(2, 2.0), np.array([0]), 0.1
    )
    assert np.allclose(f["distance_to_nearest_object"][0], [6.0, 4.0, 2.0, -2.0])
    assert f["collision"][0].tolist() == [False, False, False, True]
    # At step 1: gap 4 m, closing (10 - -10) = 20 m/s -> 0.2 s; at step 3 overlapping -> 0.
    assert f["time_to_collision"][0, 1] == pytest.approx(0.2) and f["time_to_collision"][0, 3] == 0


def test_road_edge_distance_sign():
    # An edge along +x with the road on its left (y > 0): a box at y = -3 is off-road.
    a, b = np.array([[-50.0, 0.0]]), np.array([[50.0, 0.0]])
    off = box_corners(np.array([0.0, -3.0]), 0.0, 4.0, 2.0)
    on = box_corners(np.array([0.0, 3.0]), 0.0, 4.0, 2.0)
    assert road_edge_distance(off, a, b) == pytest.approx(4.0)  # most off-road corner
    assert road_edge_distance(on, a, b) == pytest.approx(-2.0)
    ring = [np.array([[-10.0, -10], [10, -10], [10, 10], [-10, 10], [-10, -10]])]
    inside = box_corners(np.array([0.0, 0.0]), 0.0, 4.0, 2.0)
    sa, sb = ring[0][:-1], ring[0][1:]
    assert road_edge_distance(inside, sa, sb, ring) == pytest.approx(-8.0)


def test_histogram_likelihood_hand_case():
    spec = FeatureSpec(0.0, 4.0, 4, 1.0, pseudocount=0.5)
    sim = np.array([[0.5, 0.5, 1.5, 3.9, np.nan, 9.0]])  # counts 2, 1, 0, 2 (9 clips into the top)
    ll = histogram_log_likelihood(np.array([[0.2, 2.5, -1.0]]), sim, spec)
    # + 0.5 each -> 2.5, 1.5, 0.5, 2.5 of 7
    assert np.allclose(np.exp(ll), [[2.5 / 7, 0.5 / 7, 2.5 / 7]])


@pytest.mark.parametrize("fmt", ["womd", "av2"])
def test_log_scores_above_constant_velocity(fmt):
    path = WOMD_FILE if fmt == "womd" else AV2_DIR
    sc = read_record(list_records(fmt, [str(path)])[0])
    log = scene_realism(sc, logged_rollouts(sc, 8))
    cv = scene_realism(sc, constant_velocity_rollouts(sc, 8))
    print(
        fmt, "logged", round(log["metametric"], 4), "constant velocity", round(cv["metametric"], 4)
    )
    assert log["metametric"] > cv["metametric"] + 0.2
    assert log["ade"] == 0 and cv["ade"] > 1.0
    assert log["likelihood"]["collision_indication"] == pytest.approx(8.1 / 8.2)


def test_evaluate_sim_agents_writes_files(tmp_path):
    import json

    from motionlm.eval.sim_agents import evaluate_sim_agents

    res = evaluate_sim_agents("logged", [AV2_DIR], tmp_path, num_rollouts=2, progress=False)
    assert (tmp_path / "realism.md").is_file() and (tmp_path / "rollouts").is_dir()
    saved = json.loads((tmp_path / "realism.json").read_text())
    assert saved["mean"]["num_scenes"] == 1 and saved["scenes"][0]["num_simulated"] == 25
    assert res["mean"]["metametric"] == pytest.approx(saved["scenes"][0]["metametric"])
