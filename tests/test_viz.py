"""Rerun recordings read back with RrdReader: entity paths, row counts, static map, y flip."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from motionlm.eval.metrics import EpisodeLog
from motionlm.eval.viz import box_corners, flip_y, new_recording, prob_colors, record_episode
from tests.fixtures import hand_scene, lane_lines

AV2_DIR = Path(__file__).parent / "data" / "av2"


def episode(T: int = 12, A: int = 3) -> EpisodeLog:
    t = np.arange(T) * 0.1
    xy = np.zeros((A, T, 2), np.float32)
    xy[:, :, 0] = 20.0 * t + 15.0 * np.arange(A)[:, None]
    xy[:, :, 1] = 4.0 * np.arange(A)[:, None]
    valid = np.ones((A, T), bool)
    valid[2, 8:] = False  # one agent leaves
    crashed = np.zeros((A, T), bool)
    crashed[0, 9:] = True
    on_road = np.ones((A, T), bool)
    on_road[0, 5] = False
    scene = hand_scene(
        xy,
        lane_lines((0.0, 2.0, -2.0), 0, 100, 6),
        speed=20.0,
        valid=valid,
        crashed=crashed,
        on_road=on_road,
        driver=np.array([6, 1, 5], np.int8),
        track_id=np.arange(A, dtype=np.int32) + 7,
        road_kind=np.array([0, 1, 2], np.int8),
        scene_id="v",
    )
    rng = np.random.default_rng(0)
    plans = tuple(
        {
            "step": s,
            "futures": xy[0, s] + rng.normal(size=(8, 4, 2)) + np.arange(1, 5)[:, None] * [10, 0],
            "assignment": np.arange(8) % 3,
            "mode_prob": np.array([0.5, 0.3, 0.2]),
            "chosen": xy[0, s] + np.arange(1, 5)[:, None] * np.array([10.0, 0.0]),
        }
        for s in (0, 5, 10)
    )
    return EpisodeLog(
        scene=scene,
        controls=np.zeros((T, 2)),
        replan_ms=np.ones(3),
        policy_ms=np.ones(T),
        policy="test",
        seed=1,
        plans=plans,
    )


def read_rows(path) -> tuple[Counter, dict[str, bool]]:
    from rerun.chunk import RrdReader

    rows: Counter = Counter()
    static: dict[str, bool] = {}
    for c in RrdReader(str(path)).stream().to_chunks():
        rows[c.entity_path] += c.num_rows
        static[c.entity_path] = c.is_static
    return rows, static


def test_episode_recording_layout(tmp_path):
    log = episode()
    path = tmp_path / "ep.rrd"
    rec = new_recording("ep-1", path)
    record_episode(rec, log)
    rec.disconnect()
    rows, static = read_rows(path)
    T = log.num_steps
    assert rows["/world/agents"] == T
    assert rows["/world/ego/history"] == T - 1  # needs two points
    assert rows["/world/plan/futures"] == 3 and rows["/world/plan/chosen"] == 3
    for kind in ("centre", "boundary_solid", "boundary_striped"):
        assert static[f"/world/map/{kind}"] and rows[f"/world/map/{kind}"] == 1
    assert rows["/metrics/speed"] == T
    assert rows["/metrics/acceleration"] == 8  # steps 1..8: the crash at step 9 ends it
    assert rows["/events"] == 2  # one crash, one off-road onset
    assert not static["/world/agents"]


def test_recording_is_deterministic(tmp_path):
    log = episode()
    paths = [tmp_path / "a.rrd", tmp_path / "b.rrd"]
    for p in paths:
        rec = new_recording("same", p)
        record_episode(rec, log)
        rec.disconnect()
    assert read_rows(paths[0]) == read_rows(paths[1])


def test_geometry_helpers():
    c = box_corners(np.array([10.0, 2.0]), np.array(np.pi / 2), np.array(4.0), np.array(2.0))
    assert c.shape == (5, 2)
    np.testing.assert_allclose(c[0], c[-1])
    np.testing.assert_allclose(c[:4].mean(0), [10.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(np.ptp(c[:, 1]), 4.0)  # length along y when heading is pi/2
    np.testing.assert_allclose(flip_y(np.array([[1.0, 2.0]])), [[1.0, -2.0]])
    col = prob_colors(np.array([0.1, 0.5]))
    assert col.shape == (2, 4) and col[1, 0] > col[0, 0] and col[1, 3] == 255


def test_viz_cli_records_a_dataset_scene(tmp_path):
    from motionlm.cli import main
    from motionlm.dataset import write_dataset

    scene = episode().scene
    write_dataset(tmp_path / "data", [scene, scene.replace(scene_id="v2")])
    rrd = tmp_path / "s.rrd"
    assert main(["viz", "--data", str(tmp_path / "data"), "--scene", "1", "--rrd", str(rrd)]) == 0
    rows, static = read_rows(rrd)
    assert rows["/world/agents"] == scene.tracks.num_steps and static["/world/map/centre"]
    assert "/world/plan/futures" not in rows
    assert main(["viz", "--data", str(tmp_path / "data"), "--scene", "5", "--rrd", str(rrd)]) == 2


def test_real_scene_recording_has_every_map_kind_logged_futures_and_sampled_modes(tmp_path):
    """The AV2 fixture in rerun: map by kind (no y flip for a y-up log), agents by type, the
    logged futures from the current step and a model's sampled joint modes."""
    import torch

    from motionlm.checkpoint import Pretrained
    from motionlm.eval.viz import save_scene, scene_predictions, y_down
    from motionlm.features import FeatureConfig
    from motionlm.model import ModelConfig, MotionLM
    from motionlm.realdata import list_records, read_record
    from motionlm.tokenizer import VerletTokenizer

    scene = read_record(list_records("av2", [str(AV2_DIR)])[0])
    assert not y_down(scene)
    feats = FeatureConfig(num_modeled=2, num_context=8, num_polylines=16, future_tokens=4)
    tok = VerletTokenizer()
    torch.manual_seed(0)
    model = MotionLM(
        ModelConfig.for_features(feats, tok.vocab_size, d_model=16, num_heads=2, num_latents=4)
    ).eval()
    pred = scene_predictions(scene, Pretrained(model, tok, feats, model.cfg), num_rollouts=8)
    assert int(pred["step"]) == scene.current_step == 49
    K = len(pred["prob"])
    assert 1 <= K <= 6 and abs(float(pred["prob"].sum()) - 1.0) < 1e-5
    assert pred["xy"].shape == (K, 2, 4, 2) and np.isfinite(pred["xy"]).all()
    path = save_scene(tmp_path / "av2.rrd", scene, pred)
    rows, static = read_rows(path)
    for kind in ("centre", "bike_lane", "boundary_solid", "boundary_striped", "road_edge"):
        assert static[f"/world/map/{kind}"], kind
    assert static["/world/map/crosswalk"] and static["/world/logged/futures"]
    assert rows["/world/agents"] == scene.tracks.num_steps
    assert sum(rows[f"/world/sampled/mode_{k}"] for k in range(K)) == K
