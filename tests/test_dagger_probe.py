"""The DAgger probe on a hand-built run whose labels, visited states and data are known."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from tests.fixtures import hand_scene, lane_lines

DT = 0.1
T = 80
HORIZON = 20  # label steps (2 s)
LANES = (0.0, 4.0)


def _scene(speed: float, scene_id: str):
    """Ego (agent 0) on lane y=0 at `speed`, agent 1 30 m ahead in the same lane."""
    t = np.arange(T) * DT
    xy = np.zeros((2, T, 2))
    xy[0, :, 0] = speed * t
    xy[1, :, 0] = 30.0 + speed * t
    road = lane_lines(LANES, -50, 50 + speed * T * DT + 60, 10)
    return hand_scene(xy, road, speed=speed, scene_id=scene_id, dt=DT)


def _label(scene, t0: int, kind: str, reason: str = "dagger"):
    """An expert continuation from the ego's state at t0: "brake" (-3 m/s within 1 s),
    "lane" (3.5 m to the side over the horizon) or "cruise"."""
    from motionlm.train.dagger.rollouts import Label

    x0, y0 = scene.tracks.xy[0, t0].astype(np.float64)
    v0 = float(scene.tracks.speed[0, t0])
    k = np.arange(1, HORIZON + 1)
    v = v0 - 3.0 * np.minimum(k / 10, 1.0) if kind == "brake" else np.full(HORIZON, v0)
    x = x0 + np.cumsum(v) * DT
    s = k / HORIZON
    y = y0 + (3.5 * s * s * (3 - 2 * s) if kind == "lane" else 0.0)
    xy = np.stack([x, np.broadcast_to(y, x.shape)], -1)
    return Label(step=t0, xy=xy, heading=np.zeros(HORIZON), speed=v, reason=reason)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """RUN/rounds/000 with 2 rollout scenes (ego at 20 and 30 m/s, conditions "a" and "b"),
    4 labels (brake + cruise in "a", brake + lane change in "b"), a good-driving dataset at
    18 / 20 / 22 m/s and a small random checkpoint as the init and the round's model."""
    import torch

    from motionlm.checkpoint import save_pretrained
    from motionlm.dataset import write_dataset
    from motionlm.features import FeatureConfig
    from motionlm.model import ModelConfig, MotionLM
    from motionlm.tokenizer import build_tokenizer
    from motionlm.train.dagger.labels import LABELS_FILE, save_labels

    root = tmp_path_factory.mktemp("probe")
    rdir = root / "run" / "rounds" / "000"
    scenes = [_scene(20.0, "r0"), _scene(30.0, "r1")]
    write_dataset(rdir, scenes)
    eps = [
        SimpleNamespace(
            seed=1, labels=[_label(scenes[0], 20, "brake"), _label(scenes[0], 30, "cruise")]
        ),
        SimpleNamespace(
            seed=2,
            labels=[_label(scenes[1], 20, "brake", "ttc"), _label(scenes[1], 30, "lane")],
        ),
    ]
    assert save_labels(rdir / LABELS_FILE, eps, 0, HORIZON, conditions=["a", "b"]) == 4
    data = write_dataset(root / "data", [_scene(v, f"d{v:g}") for v in (18.0, 20.0, 22.0)])
    torch.manual_seed(0)
    feat = FeatureConfig(future_tokens=8)
    tok = build_tokenizer({"kind": "verlet"})
    model = MotionLM(ModelConfig.for_features(feat, tok.vocab_size, d_model=32, num_latents=8))
    ckpt = save_pretrained(root / "init" / "pretrained_model", model, tok, feat)
    (root / "run" / "config.json").write_text(json.dumps({"init": str(ckpt)}))
    (rdir / "DONE").write_text(json.dumps({"checkpoint": str(ckpt)}))
    return root, data, ckpt


@pytest.fixture(scope="module")
def report(tiny_run):
    from motionlm.train.dagger.probe import probe_run

    root, data, _ = tiny_run
    return probe_run(root / "run", data, models=("init", "round"))


def test_label_content_counts_braking_lane_changes_and_reasons(report):
    g = report["rounds"][0]["groups"]
    assert set(g) == {"all", "a", "b"}
    lab = g["all"]["labels"]
    assert lab["labels"] == 4
    assert lab["braking_share"] == 0.5  # 2 of 4 brake by 3 m/s within 1 s
    assert lab["lane_change_share"] == 0.25  # the 3.5 m move is a lane change
    assert lab["speeding_share"] == 0.0 and lab["cruise_share"] == 0.25
    assert lab["mean_abs_lateral_m"] == pytest.approx(3.5 / 4, abs=1e-5)
    assert lab["reasons"] == {"dagger": 0.75, "ttc": 0.25}
    assert g["a"]["labels"]["cruise_share"] == 0.5 and g["a"]["labels"]["lane_change_share"] == 0
    assert g["b"]["labels"]["lane_change_share"] == 0.5
    assert g["b"]["labels"]["reasons"] == {"dagger": 0.5, "ttc": 0.5}


def test_classify_thresholds_are_strict():
    from motionlm.train.dagger.probe import classify_labels

    S = 30
    speed = np.stack([np.full(S, 18.5), np.full(S, 17.9), np.full(S, 22.1), np.full(S, 20.0)])
    speed[3, 20:] = 10.0  # braking after 2 s (step t0 + 21 on) does not count
    xy = np.zeros((4, S, 2))
    xy[:, :, 0] = np.arange(1, S + 1)
    xy[0, -1, 1] = 2.0  # exactly 2 m: not a lane change
    xy[1, -1, 1] = -2.1  # either side counts
    kinds = classify_labels(
        np.full(4, 20.0), np.zeros((4, 2)), np.zeros(4), speed, xy, np.ones((4, S), bool), DT
    )
    assert kinds.braking.tolist() == [False, True, False, False]
    assert kinds.speeding.tolist() == [False, False, True, False]
    assert kinds.lane_change.tolist() == [False, True, False, False]
    assert kinds.cruise.tolist() == [True, False, False, True]
    assert kinds.lateral_end.tolist() == pytest.approx([2.0, 2.1, 0.0, 0.0])


def test_visited_speed_beyond_the_data_p99_counts_as_outside(report):
    states = report["rounds"][0]["groups"]["all"]["states"]
    sp = states["speed"]
    assert sp["data_p1"] == pytest.approx(18.0) and sp["data_p99"] == pytest.approx(22.0)
    assert sp["outside_share"] == 0.5  # the 30 m/s scene's states, half of them
    assert sp["mean"] == pytest.approx(25.0) and sp["p50"] == pytest.approx(25.0)
    groups = report["rounds"][0]["groups"]
    assert groups["a"]["states"]["speed"]["outside_share"] == 0.0
    assert groups["b"]["states"]["speed"]["outside_share"] == 1.0
    gap = states["lead_gap"]  # 30 m centre to centre, two 5 m cars
    assert gap["with_lead_share"] == 1.0 and gap["p50"] == pytest.approx(25.0)
    assert gap["outside_share"] == 0.0
    assert states["lane_offset"]["mean"] == pytest.approx(0.0, abs=1e-6)
    assert report["data_states"]["speed"]["n"] == 3 * 2 * T // 5  # 3 scenes, 2 agents, 0.5 s


def test_lane_offset_and_heading_error_to_the_nearest_lane_centre():
    from motionlm.train.dagger.probe import lane_offsets

    xy = np.zeros((1, 10, 2))
    xy[0, :, 0] = np.arange(10)
    xy[0, :, 1] = 2.5  # 1.5 m from the lane at y = 4
    heading = np.full((1, 10), 0.1)
    sc = hand_scene(xy, lane_lines(LANES, -10, 50, 10), heading=heading)
    off, err = lane_offsets(sc, 0, np.arange(0, 10, 3))
    assert off == pytest.approx([1.5] * 4, abs=1e-5)
    assert err == pytest.approx([0.1] * 4, abs=1e-6)
    # A lane running the other way is not the one a car is on.
    back = lane_lines((2.0,), 50, -10, 10)  # 0.5 m away, opposite direction
    sc2 = hand_scene(xy, np.concatenate([lane_lines(LANES, -10, 50, 10), back]), heading=heading)
    off2, _ = lane_offsets(sc2, 0, np.arange(0, 10, 3))
    assert off2 == pytest.approx([1.5] * 4, abs=1e-5)


def test_labelled_nll_equals_the_training_loss_on_one_batch(tiny_run, report):
    import torch

    from motionlm.checkpoint import load_pretrained
    from motionlm.train.dagger.probe import ProbeConfig, labelled_index
    from motionlm.train.data import WindowData
    from motionlm.train.step import StepSettings, TrainStep

    root, _, ckpt = tiny_run
    pre = load_pretrained(ckpt)
    ix = labelled_index(root / "run" / "rounds" / "000", pre, HORIZON, ProbeConfig())
    assert len(ix) == 4  # one window per label, one batch
    batch = WindowData(ix, pre.features, pre.tokenizer)[list(range(4))]
    settings = StepSettings(num_modeled=pre.features.num_modeled, loss_agents="centre")
    step = TrainStep(pre.model, pre.model, None, None, pre.tokenizer, settings, torch.device("cpu"))
    with torch.no_grad():
        _, stats = step.loss(batch)
    direct = float(stats[0] / stats[1])
    m = report["rounds"][0]["models"]
    lab = m["init"]["groups"]["all"]["labelled"]
    assert lab["windows"] == 4 and lab["tokens"] == float(stats[1]) == 16.0  # 4 tokens each
    assert lab["nll"] == pytest.approx(direct, rel=1e-5)
    assert m["round"]["groups"]["all"]["labelled"]["nll"] == pytest.approx(direct, rel=1e-5)
    # The split by kind: 2 braking windows, 1 lane change, 1 cruise, token-weighted.
    bk = m["init"]["groups"]["all"]["by_kind"]
    assert [bk[k]["windows"] for k in ("braking", "speeding", "lane_change", "cruise")] == [
        2,
        0,
        1,
        1,
    ]
    assert bk["speeding"]["nll"] is None
    # Good-data windows: the same count, a finite NLL on windows like its training data.
    d = m["init"]["data"]
    assert d["windows"] == 4 and np.isfinite(d["nll"]) and d["nll"] > 0


def test_cli_writes_probe_md_and_json(tiny_run, tmp_path):
    from motionlm.cli import main

    root, data, ckpt = tiny_run
    out = tmp_path / "probe"
    rc = main(
        [
            "dagger-probe",
            str(root / "run"),
            "--data",
            str(data),
            "--model",
            str(ckpt),
            "--max-windows",
            "2",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    md = (out / "probe.md").read_text()
    assert "## Round 000" in md and "| all | 4 | 0.50 |" in md
    assert "outside" in md and "Fit: mean ego token NLL" in md
    rep = json.loads((out / "probe.json").read_text())
    nll = rep["rounds"][0]["models"][str(ckpt)]
    assert nll["groups"]["all"]["labelled"]["windows"] == 2 and nll["data"]["windows"] == 2


def test_a_directory_without_rounds_is_named(tmp_path):
    from motionlm.train.dagger.probe import ProbeError, probe_run

    with pytest.raises(ProbeError, match="not a DAgger run"):
        probe_run(tmp_path)


def test_direction_shares_of_a_hand_built_distribution():
    from motionlm.train.dagger.probe import direction_shares

    probs = np.array([[0.5, 0.3, 0.2], [0.0, 1.0, 0.0]])
    toward = np.array([[1, 0, -2], [3, 0, -1]])
    d = direction_shares(probs, toward)
    assert d["back"] == pytest.approx(0.25) and d["straight"] == pytest.approx(0.65)
    assert d["away"] == pytest.approx(0.10)
    assert d["bins_toward"] == pytest.approx((0.5 - 0.4 + 0.0) / 2)
    assert direction_shares(np.zeros((0, 3)), np.zeros((0, 3)))["back"] is None


def test_signed_heading_error_keeps_its_sign():
    from motionlm.train.dagger.probe import lane_offsets

    xy = np.zeros((1, 10, 2))
    xy[0, :, 0] = np.arange(10)
    for h in (0.03, -0.03):
        sc = hand_scene(xy, lane_lines(LANES, -10, 50, 10), heading=np.full((1, 10), h))
        _, err = lane_offsets(sc, 0, np.arange(0, 10, 3), signed=True)
        assert err == pytest.approx([h] * 4, abs=1e-6)
        _, aerr = lane_offsets(sc, 0, np.arange(0, 10, 3))
        assert aerr == pytest.approx([abs(h)] * 4, abs=1e-6)


def _labelled_round(rdir, root, labels, seed: int):
    """Save `labels` as the round's labels file (one episode, condition "a") and a small
    random Verlet checkpoint (torch seed `seed`) as the init; returns the checkpoint path."""
    import torch

    from motionlm.checkpoint import save_pretrained
    from motionlm.features import FeatureConfig
    from motionlm.model import ModelConfig, MotionLM
    from motionlm.tokenizer import build_tokenizer
    from motionlm.train.dagger.labels import LABELS_FILE, save_labels

    ep = SimpleNamespace(seed=1, labels=labels)
    assert save_labels(rdir / LABELS_FILE, [ep], 0, HORIZON, conditions=["a"]) == len(labels)
    torch.manual_seed(seed)
    feat = FeatureConfig(future_tokens=8)
    tok = build_tokenizer({"kind": "verlet"})
    model = MotionLM(ModelConfig.for_features(feat, tok.vocab_size, d_model=32, num_latents=8))
    return save_pretrained(root / "init" / "pretrained_model", model, tok, feat)


@pytest.fixture(scope="module")
def drift_run(tmp_path_factory):
    """A round whose ego holds a 0.02 rad heading error off lane y = 0 (20 m/s, drifting 0.4
    m/s to +y); two labels at that drift turn back to the lane, one cruise label at t0 = 5 has
    no heading error (the first 5 steps run straight along the lane)."""

    from motionlm.dataset import write_dataset
    from motionlm.train.dagger.rollouts import Label

    v, e = 20.0, 0.02
    t = np.arange(T) * DT
    xy = np.zeros((2, T, 2))
    heading = np.zeros((2, T))
    xy[0, :, 0] = v * t
    xy[0, 6:, 1] = v * np.sin(e) * (t[6:] - t[5])  # straight until step 5, then drifting
    heading[0, 6:] = e
    xy[1, :, 0] = 60.0 + v * t
    road = lane_lines(LANES, -50, 50 + v * T * DT + 60, 10)
    scene = hand_scene(xy, road, speed=v, heading=heading, scene_id="drift", dt=DT)
    root = tmp_path_factory.mktemp("recovery")
    rdir = root / "run" / "rounds" / "000"
    write_dataset(rdir, [scene])
    k = np.arange(1, HORIZON + 1)

    def back(t0: int) -> Label:
        x0, y0 = xy[0, t0]
        s = np.minimum(k / 10, 1.0)  # back on the lane centre 1 s later
        lab = np.stack([x0 + v * k * DT, y0 * (1 - s) ** 2], -1)
        return Label(
            step=t0, xy=lab, heading=np.zeros(HORIZON), speed=np.full(HORIZON, v), reason="dagger"
        )

    cruise = Label(
        step=5,
        xy=np.stack([xy[0, 5, 0] + v * k * DT, np.zeros(HORIZON)], -1),
        heading=np.zeros(HORIZON),
        speed=np.full(HORIZON, v),
        reason="dagger",
    )
    return rdir, _labelled_round(rdir, root, [back(30), back(45), cruise], seed=1)


def test_recovery_reads_the_expert_turning_back_and_the_model_mass(drift_run):
    from motionlm.checkpoint import load_pretrained
    from motionlm.train.dagger.probe import (
        ProbeConfig,
        labelled_index,
        recovery_fit,
        round_label_kinds,
    )

    rdir, ckpt = drift_run
    pre = load_pretrained(ckpt)
    ix = labelled_index(rdir, pre, HORIZON, ProbeConfig())
    herr = round_label_kinds(rdir)[0].heading_error
    rec = recovery_fit(pre, ix, herr, ProbeConfig(top_p=0.5))
    assert rec["windows"] == 3 and rec["states"] == 2  # the cruise label is not a drift
    assert rec["expert"]["back"] == 1.0 and rec["expert"]["straight"] == 0.0
    # The label turns 0.4 m/s sideways into 0.8 m/s back within 0.5 s: >= 2 bins of 0.2 m.
    assert rec["expert"]["bins_toward"] >= 2.0
    m = rec["model"]
    assert m["back"] + m["straight"] + m["away"] == pytest.approx(1.0, abs=1e-5)
    assert 0.0 < rec["p_expert_token"] < 1.0
    # The nucleus at top-p 1 is the raw distribution; a narrow band finds no drift states.
    full = recovery_fit(pre, ix, herr, ProbeConfig(top_p=1.0))
    assert full["model_top_p"]["back"] == pytest.approx(m["back"], abs=1e-6)
    none = recovery_fit(pre, ix, herr, ProbeConfig(recovery_heading_rad=(0.03, 0.05)))
    assert none["states"] == 0 and none["expert"]["back"] is None


def test_recovery_band_and_top_p_are_checked():
    from motionlm.train.dagger.probe import ProbeConfig, ProbeError

    with pytest.raises(ProbeError, match="recovery_heading_rad"):
        ProbeConfig(recovery_heading_rad=(0.05, 0.01))
    with pytest.raises(ProbeError, match="top_p"):
        ProbeConfig(top_p=0.0)


def _edged_road(ys_centre=(0.0, 4.0), x0=-50.0, x1=200.0):
    """Two lanes (centres y = 0, 4) between solid edge lines at y = -2 and 6, a striped
    divider at y = 2: highway-env's layout, which stores no road_edge polylines."""
    from motionlm.scene import MAP_KINDS

    ys = (-2.0, *ys_centre, 2.0, 6.0)
    kinds = [MAP_KINDS.index(k) for k in ("boundary_solid", "centre", "centre")]
    kinds += [MAP_KINDS.index("boundary_striped"), MAP_KINDS.index("boundary_solid")]
    return lane_lines(ys, x0, x1, 26), np.asarray(kinds, np.int64)


def test_edge_offsets_measure_both_sides_in_the_agents_frame():
    from motionlm.train.dagger.probe import edge_offsets

    pts, kinds = _edged_road()
    xy = np.zeros((1, 10, 2))
    xy[0, :, 0] = 50.0 + np.arange(10)
    xy[0, :, 1] = 4.0  # the outer lane on the +y side: its edge 2 m away, the other 6 m
    sc = hand_scene(xy, pts, road_kind=kinds)
    plus, minus = edge_offsets(sc, 0, np.arange(0, 10, 3))
    assert plus == pytest.approx([2.0] * 4, abs=1e-4)
    assert minus == pytest.approx([6.0] * 4, abs=1e-4)
    # Driving the other way (heading pi), the frame's +y is the world's -y.
    back = hand_scene(xy, pts, road_kind=kinds, heading=np.full((1, 10), np.pi))
    plus, minus = edge_offsets(back, 0, np.array([0, 5]))
    assert plus == pytest.approx([6.0, 6.0], abs=1e-4)
    assert minus == pytest.approx([2.0, 2.0], abs=1e-4)


@pytest.fixture(scope="module")
def edge_run(tmp_path_factory):
    """A round whose ego cruises at 20 m/s in the outer lane y = 4 (its +y edge 2 m away):
    one label changes lanes away from the edge (to y = 0), one cruises on."""

    from motionlm.dataset import write_dataset
    from motionlm.train.dagger.rollouts import Label

    v = 20.0
    t = np.arange(T) * DT
    xy = np.zeros((2, T, 2))
    xy[0, :, 0], xy[0, :, 1] = v * t, 4.0
    xy[1, :, 0], xy[1, :, 1] = 60.0 + v * t, 0.0
    pts, kinds = _edged_road(x1=50 + v * T * DT + 60)
    scene = hand_scene(xy, pts, road_kind=kinds, speed=v, scene_id="edge", dt=DT)
    root = tmp_path_factory.mktemp("edges")
    rdir = root / "run" / "rounds" / "000"
    write_dataset(rdir, [scene])
    k = np.arange(1, HORIZON + 1)
    s = k / HORIZON

    def label(t0: int, dy: float) -> Label:
        lab = np.stack([xy[0, t0, 0] + v * k * DT, 4.0 + dy * s * s * (3 - 2 * s)], -1)
        return Label(
            step=t0, xy=lab, heading=np.zeros(HORIZON), speed=np.full(HORIZON, v), reason="dagger"
        )

    return rdir, _labelled_round(rdir, root, [label(30, -4.0), label(45, 0.0)], seed=2)


def test_edge_fit_reads_the_outer_lane_side_and_the_label_moving_away(edge_run):
    from motionlm.checkpoint import load_pretrained
    from motionlm.train.dagger.probe import (
        ProbeConfig,
        edge_fit,
        edge_plans,
        labelled_index,
        round_label_kinds,
    )

    rdir, ckpt = edge_run
    pre = load_pretrained(ckpt)
    kinds = round_label_kinds(rdir)[0]
    assert kinds.edge_plus == pytest.approx([2.0, 2.0], abs=1e-3)
    assert kinds.edge_minus == pytest.approx([6.0, 6.0], abs=1e-3)
    assert kinds.lane_offset == pytest.approx([0.0, 0.0], abs=1e-3)
    ix = labelled_index(rdir, pre, HORIZON, ProbeConfig())
    ed = edge_fit(pre, ix, kinds, ProbeConfig())
    plus = ed["plus"]["all"]
    assert plus["states"] == 2 and ed["minus"]["all"]["states"] == 0
    assert ed["plus"]["centred"]["states"] == 2  # on the lane centre, heading along it
    # The lane change's first token moves away from the edge (-y); the cruise holds.
    assert plus["expert"]["back"] == 0.5
    assert plus["expert"]["straight"] == 0.5
    assert plus["expert"]["away"] == 0.0
    assert plus["expert"]["bins_toward"] > 0.0
    m = plus["model"]
    assert m["back"] + m["straight"] + m["away"] == pytest.approx(1.0, abs=1e-5)
    assert ed["minus"]["all"]["expert"]["back"] is None
    # Sampled plans: neither label moves toward the +y edge; 16 plans per state.
    plans = plus["plans_to_edge"]
    assert plans["expert"] == 0.0 and plans["rollouts"] == 16
    assert 0.0 <= plans["model"] <= 1.0
    # Seen from the other side, the lane change (4 m toward -y within 2 s) heads for an edge.
    rows = np.arange(len(ix))
    other = edge_plans(pre, ix, rows, -1.0, ProbeConfig())
    assert other["expert"] == 0.5
    assert edge_plans(pre, ix, rows, -1.0, ProbeConfig())["model"] == other["model"]  # seeded
    assert edge_plans(pre, ix, rows, -1.0, ProbeConfig(edge_rollouts=0))["model"] is None
    # A 1.5 m reach leaves no state in an outer lane.
    none = edge_fit(pre, ix, kinds, ProbeConfig(edge_near_m=1.5))
    assert none["plus"]["all"]["states"] == 0


def test_edge_reach_is_checked():
    from motionlm.train.dagger.probe import ProbeConfig, ProbeError

    with pytest.raises(ProbeError, match="edge_near_m"):
        ProbeConfig(edge_near_m=0.0)
