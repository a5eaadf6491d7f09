"""The open-loop probes: window edits are exact, the IDM reference brakes as IDM does, and the
probes run end to end on a checkpoint, through the library and through `motionlm probe`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from motionlm.checkpoint import load_pretrained
from motionlm.cli import main as cli_main
from motionlm.dataset import write_dataset
from motionlm.eval import probes
from motionlm.features import make_window
from tests.fixtures import toy_scenes

CKPT = Path(__file__).parent / "data" / "checkpoint_v1"


@pytest.fixture(scope="module")
def pre():
    return load_pretrained(CKPT)


@pytest.fixture(scope="module")
def window(pre):
    sc = toy_scenes(1, num_agents=5, num_steps=200, seed=3)[0]
    return make_window(sc, 60, 0, pre.features)


def test_idm_reference_brakes_harder_when_closer_and_faster():
    dv = {(g, c): probes.idm_speed_change(25.0, g, c) for g in (5.0, 40.0) for c in (0.0, 8.0)}
    assert dv[(5.0, 8.0)] < dv[(40.0, 8.0)] < 0.0
    assert dv[(5.0, 8.0)] < dv[(5.0, 0.0)]
    # at 5 m the desired gap (10 m + 1.5 s x 25 m/s) is far away: full braking, clipped at -6
    assert dv[(5.0, 8.0)] < -5.0
    assert -0.01 < probes.idm_speed_change(25.0, 1000.0, 0.0) <= 0.0  # free road: no change


def test_with_lead_places_a_consistent_lead(window, pre):
    dt = pre.features.dt
    w = probes.with_lead(window, gap=10.0, closing=4.0, dt=dt, slot=1)
    v_ego = float(np.linalg.norm(window.agent_feat[0, -1, 4:6]))
    ego_len = float(window.agent_feat[0, -1, 6])
    lead = w.agent_feat[1]  # (H, F)
    assert lead[-1, 0] - 0.5 * (ego_len + 5.0) == pytest.approx(10.0, abs=1e-5)
    np.testing.assert_allclose(lead[:, 4], v_ego - 4.0, atol=1e-5)
    np.testing.assert_allclose(np.diff(lead[:, 0]), (v_ego - 4.0) * dt, atol=1e-4)
    np.testing.assert_allclose(lead[:, 1], 0.0)
    assert w.agent_valid[1].all() and w.start_valid[1]
    assert w.start_xy[1, 0] == pytest.approx(lead[-1, 0])
    # the ego and the other agents are untouched
    np.testing.assert_array_equal(w.agent_feat[0], window.agent_feat[0])
    np.testing.assert_array_equal(w.agent_feat[2:], window.agent_feat[2:])


def test_shifted_moves_the_world_not_the_ego(window, pre):
    w = probes.shifted(window, d=0.5, u=0.2, dt=pre.features.dt)
    np.testing.assert_allclose(w.agent_feat[1:, :, 1], window.agent_feat[1:, :, 1] - 0.5, atol=1e-6)
    np.testing.assert_allclose(w.map_feat[:, :, 1], window.map_feat[:, :, 1] - 0.5, atol=1e-6)
    np.testing.assert_allclose(w.agent_feat[1:, :, 0], window.agent_feat[1:, :, 0])
    v = float(np.linalg.norm(window.agent_feat[0, -1, 4:6]))
    assert w.start_heading[0] == pytest.approx(np.arctan2(0.2, v), abs=1e-6)
    np.testing.assert_allclose(w.agent_feat[0, :, 5], 0.2 * v / np.hypot(v, 0.2), atol=1e-5)
    np.testing.assert_allclose(w.agent_feat[0, -1, :2], 0.0, atol=1e-6)


def test_constant_history_is_exactly_constant(window, pre):
    dt = pre.features.dt
    w = probes.constant_history(window, dt)
    h = w.agent_feat[0]
    np.testing.assert_allclose(h[:, 4:6], np.broadcast_to(h[-1, 4:6], (len(h), 2)))
    np.testing.assert_allclose(
        np.diff(h[:, :2], axis=0), np.broadcast_to(h[-1, 4:6] * dt, (len(h) - 1, 2)), atol=1e-5
    )
    np.testing.assert_array_equal(h[-1], window.agent_feat[0, -1])


def test_open_road_windows_have_no_car_ahead_in_lane(pre):
    scenes = toy_scenes(6, num_agents=5, num_steps=200, seed=1)
    assert probes.held_out_scenes(500) == list(range(440, 500, 3))
    wins = []
    for sc in scenes:
        wins += [
            make_window(sc, t0, sc.ego, pre.features) for t0 in probes.WINDOW_T0 if t0 + 40 < 200
        ]

    got = probes.open_road_windows(scenes, pre.features, scenes=range(6))
    assert 0 < len(got) < len(wins)  # the filter keeps some windows and drops others
    for w in got:
        cur, ok = w.agent_feat[1:, -1], w.agent_valid[1:, -1]
        assert not (ok & (cur[:, 0] > 0) & (cur[:, 0] < 60) & (np.abs(cur[:, 1]) < 2)).any()


def test_probes_run_on_a_checkpoint(pre, window):
    gp = probes.gap_probe(pre, [window], gaps=(5.0, 40.0), closing=(8.0,), rollouts=4)
    assert set(gp["cells"]) == {(5.0, 8.0), (40.0, 8.0)} and gp["windows"] == 1
    assert all(np.isfinite(c["model"]) for c in gp["cells"].values()) and np.isfinite(gp["no_lead"])
    assert gp["cells"][(5.0, 8.0)]["idm"] < gp["cells"][(40.0, 8.0)]["idm"]
    lp = probes.lane_probe(pre, [window], offsets=(0.0, 1.0), drifts=(0.0,), rollouts=4)
    assert set(lp) == {(0.0, 0.0), (1.0, 0.0)} and all(len(v) == 3 for v in lp.values())
    ob = probes.open_road_brake(pre, [window], rollouts=4)
    assert ob["windows"] == 1.0 and 0.0 <= ob["brake_share_logged"] <= 1.0
    # same seed, same answer
    assert probes.open_road_brake(pre, [window], rollouts=4) == ob
    with pytest.raises(ValueError, match="no open-road"):
        probes.gap_probe(pre, [])


@pytest.fixture(scope="module")
def probe_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("probe") / "toy"
    write_dataset(root, toy_scenes(3, num_agents=5, num_steps=200, seed=1))
    return root


@pytest.mark.parametrize("kind", probes.PROBES)
def test_probe_command_prints_a_table_and_writes_finite_json(kind, probe_data, tmp_path, capsys):
    out = tmp_path / f"{kind}.json"
    argv = ["probe", kind, "--model", str(CKPT), "--data", str(probe_data), "--rollouts", "2"]
    assert cli_main([*argv, "--scenes", "all", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"{kind} probe: ") and f"wrote {out}" in text
    got = json.loads(out.read_text())
    assert got["probe"] == kind and got["rollouts"] == 2 and got["windows"] >= 1
    assert got["model"] == str(CKPT) and got["data"] == str(probe_data)
    numbers = {
        "gap": ["no_lead", *(f"cells.{k}" for k in ("gap", "closing", "model", "idm"))],
        "lane": [
            f"cells.{k}" for k in ("offset", "drift", "lateral_2s", "lateral_4s", "lateral_8s")
        ],
        "brake": [
            "logged_history",
            "constant_history",
            "brake_share_logged",
            "brake_share_constant",
        ],
    }[kind]
    for key in ["mean_speed", *numbers]:
        if key.startswith("cells."):
            values = [c[key.removeprefix("cells.")] for c in got["cells"]]
        else:
            values = [got[key]]
        assert values and all(np.isfinite(v) for v in values), key
    if kind == "gap":
        assert len(got["cells"]) == len(probes.GAPS) * len(probes.CLOSING)
    if kind == "lane":
        assert len(got["cells"]) == len(probes.OFFSETS) * len(probes.DRIFTS)


def test_probe_command_errors(probe_data, capsys):
    argv = ["probe", "gap", "--model", str(CKPT), "--data", str(probe_data)]
    # Three scenes have no held-out tail: the error says how to pick scenes.
    assert cli_main(argv) == 2
    assert "try --scenes all" in capsys.readouterr().err
    assert cli_main([*argv, "--scenes", "0-7"]) == 2
    assert "scenes 0..2" in capsys.readouterr().err
