"""Training windows and batches: enumeration, good-driving filter, split, resumable sharding."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from motionlm.dataset import Dataset, write_dataset
from motionlm.features import AGENT_FEATURES, FeatureConfig
from motionlm.scene import DRIVER_LABELS
from motionlm.tokenizer import build_tokenizer
from motionlm.train.data import (
    Source,
    StepBatchSampler,
    WindowData,
    WindowError,
    WindowIndex,
    encode_batch,
    interaction_mask,
    make_loader,
    oversample,
)
from tests.fixtures import toy_scenes

FEAT = FeatureConfig(num_context=6, num_polylines=4)


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "toy"
    write_dataset(root, toy_scenes(6, num_agents=5, num_steps=120, seed=3), shard_size=4)
    return Dataset(root)


def test_window_enumeration_counts(ds):
    # history 10, 8 future tokens = 40 steps -> t0 in 10, 20, ..., 70 (< 120 - 40).
    index = WindowIndex.build([Source(ds)], FEAT, window_stride=10, min_future_tokens=8)
    expected = 0
    for i in range(len(ds)):
        v = ds[i].tracks.valid
        t0 = np.arange(10, 80, 10)
        expected += int((v[:, t0] & v[:, t0 + 40]).sum())
    assert len(index) == expected
    assert set(np.unique(index.t0)) == set(range(10, 80, 10))
    # Every centre agent is valid at t0.
    for r in range(0, len(index), 7):
        assert ds[int(index.scene[r])].tracks.valid[index.centre[r], index.t0[r]]


def test_good_filter_excludes_bad_labels_and_crashes(ds):
    all_ix = WindowIndex.build([Source(ds, centre="all")], FEAT)
    good_ix = WindowIndex.build([Source(ds, centre="good")], FEAT)
    assert 0 < len(good_ix) < len(all_ix)
    for r in range(len(good_ix)):
        sc = ds[int(good_ix.scene[r])]
        a = int(good_ix.centre[r])
        assert DRIVER_LABELS[sc.tracks.driver[a]] == "expert"
        assert not sc.tracks.crashed[a].any()
    # "ego" takes only the ego of each scene.
    ego_ix = WindowIndex.build([Source(ds, centre="ego")], FEAT)
    assert np.all(ego_ix.centre == 0)


def test_empty_good_selection_is_a_clear_error(tmp_path):
    scenes = toy_scenes(2, num_agents=3, num_steps=80, seed=1)
    bad = []
    for sc in scenes:
        tr = sc.tracks
        driver = np.full_like(tr.driver, DRIVER_LABELS.index("reckless"))
        bad.append(sc.replace(tracks=tr.__class__(**{**tr.__dict__, "driver": driver})))
    write_dataset(tmp_path / "bad", bad)
    with pytest.raises(WindowError, match=r"no good-driving windows in .*bad.*labels \['expert'\]"):
        WindowIndex.build([Source(Dataset(tmp_path / "bad"), centre="good")], FEAT)


def test_dt_mismatch_is_refused(ds):
    with pytest.raises(WindowError, match=r"dataset dt=0.1 does not match features.dt=0.05"):
        WindowIndex.build([Source(ds)], FeatureConfig(dt=0.05, token_dt=0.5))


def test_split_is_by_scene_and_deterministic(ds):
    index = WindowIndex.build([Source(ds)], FEAT)
    tr, va = index.split(0.3, seed=0)
    _tr2, va2 = index.split(0.3, seed=0)
    assert len(tr) + len(va) == len(index)
    assert len(va) > 0 and len(tr) > 0
    assert set(tr.scene.tolist()).isdisjoint(va.scene.tolist())
    np.testing.assert_array_equal(va.scene, va2.scene)
    _, va3 = index.split(0.3, seed=5)
    # Another seed gives another split (6 scenes: the chance of equality is small, fixed here).
    assert set(va3.scene.tolist()) != set(va.scene.tolist())


def test_sampler_resume_and_sharding_are_exact():
    full = StepBatchSampler(10, batch_size=4, seed=7, max_steps=8)
    batches = list(full)
    assert len(batches) == 8 and all(len(b) == 4 for b in batches)
    # Epochs: the first 10 samples are a permutation of range(10), and so are the next 10.
    stream = [i for b in batches for i in b]
    assert sorted(stream[:10]) == list(range(10)) and sorted(stream[10:20]) == list(range(10))
    assert stream[:10] != stream[10:20]
    # Resume at step 5 continues with exactly the same batches.
    resumed = list(StepBatchSampler(10, batch_size=4, seed=7, start_step=5, max_steps=8))
    assert resumed == batches[5:]
    assert [full.batch_at(k) for k in range(8)] == batches
    # Two ranks: each takes a contiguous half of every global batch.
    r0 = list(StepBatchSampler(10, 4, 7, rank=0, world_size=2, max_steps=8))
    r1 = list(StepBatchSampler(10, 4, 7, rank=1, world_size=2, max_steps=8))
    assert [a + b for a, b in zip(r0, r1)] == batches
    with pytest.raises(WindowError, match="divisible"):
        StepBatchSampler(10, 5, 0, world_size=2)


def test_batches_tokens_and_worker_equivalence(ds):
    tok = build_tokenizer({"kind": "verlet"})
    index = WindowIndex.build([Source(ds)], FEAT)
    rows = list(range(0, 12))
    in_worker = WindowData(index, FEAT, tok)[rows]
    main = WindowData(index, FEAT, None)[rows]
    assert "tokens" not in main
    encode_batch(tok, main, FEAT.num_modeled)
    B, A, T = 12, FEAT.num_modeled, FEAT.future_tokens
    assert in_worker["tokens"].shape == (B, A, T)
    assert in_worker["agent_feat"].shape == (
        B,
        FEAT.num_context,
        FEAT.history_steps + 1,
        AGENT_FEATURES,
    )
    torch.testing.assert_close(in_worker["tokens"], main["tokens"])
    torch.testing.assert_close(in_worker["token_valid"], main["token_valid"])
    # Centre agent (slot 0) has at least min_future_tokens valid tokens in every window.
    assert bool((in_worker["token_valid"][:, 0].sum(-1) >= 8).all())
    # Decoding the tokens reconstructs the logged futures within the tokenizer's resolution.
    from motionlm.tokenizer import StartState

    start = StartState(
        in_worker["start_xy"][:, :A], in_worker["start_heading"][:, :A], in_worker["prev_xy"][:, :A]
    )
    xy, _ = tok.decode(in_worker["tokens"], start)
    v = in_worker["token_valid"]
    err = (xy - in_worker["future_xy"]).norm(dim=-1)[v]
    assert float(err.max()) < 0.2


def test_loader_with_worker_matches_in_process(ds):
    tok = build_tokenizer({"kind": "verlet"})
    index = WindowIndex.build([Source(ds)], FEAT)
    data = WindowData(index, FEAT, tok)
    a = list(make_loader(data, StepBatchSampler(len(data), 8, 1, max_steps=3), num_workers=0))
    b = list(make_loader(data, StepBatchSampler(len(data), 8, 1, max_steps=3), num_workers=1))
    assert len(a) == len(b) == 3
    for x, y in zip(a, b):
        torch.testing.assert_close(x["row"], y["row"])
        torch.testing.assert_close(x["tokens"], y["tokens"])
        torch.testing.assert_close(x["agent_feat"], y["agent_feat"])


def test_interaction_mask_matches_a_direct_computation(ds):
    """Braking (>= 3 m/s within 3 s) or a sideways move (>= 1.5 m) of the centre agent."""
    index = WindowIndex.build([Source(ds)], FEAT, window_stride=10, min_future_tokens=8)
    got = interaction_mask(index, FEAT)
    want = np.zeros(len(index), bool)
    for r in range(len(index)):
        tr = ds[int(index.scene[r])].tracks
        a, t0 = int(index.centre[r]), int(index.t0[r])
        slow = lat = 0.0
        for t in range(t0 + 1, min(t0 + 30, tr.num_steps - 1) + 1):
            if not tr.valid[a, t]:
                continue
            slow = max(slow, float(tr.speed[a, t0] - tr.speed[a, t]))
            d = tr.xy[a, t] - tr.xy[a, t0]
            h = tr.heading[a, t0]
            lat = max(lat, abs(float(-np.sin(h) * d[0] + np.cos(h) * d[1])))
        want[r] = slow >= 3.0 or lat >= 1.5
    np.testing.assert_array_equal(got, want)
    assert 0 < got.sum() < len(index)  # the toy lane changes are interactions, cruising is not


def test_oversample_repeats_only_the_masked_rows(ds):
    index = WindowIndex.build([Source(ds)], FEAT, window_stride=10, min_future_tokens=8)
    hot = interaction_mask(index, FEAT)
    big = oversample(index, hot, 3)
    assert len(big) == len(index) + 2 * int(hot.sum())
    np.testing.assert_array_equal(big.t0[: len(index)], index.t0)  # original order first
    rows = np.stack([big.scene, big.t0, big.centre], 1)
    _, counts = np.unique(rows, axis=0, return_counts=True)
    assert sorted(set(counts.tolist())) == [1, 3]
    assert oversample(index, hot, 1) is index
    with pytest.raises(WindowError, match="oversample factor"):
        oversample(index, hot, 0)


def test_first_t0_adds_partial_history_windows(ds):
    """first_t0=0: windows from the scene start, the missing history masked (closed loop's
    first second)."""
    full = WindowIndex.build([Source(ds)], FEAT, window_stride=10, min_future_tokens=8)
    early = WindowIndex.build([Source(ds)], FEAT, window_stride=10, min_future_tokens=8, first_t0=0)
    assert set(np.unique(early.t0)) == set(range(0, 80, 10))
    assert len(early) > len(full) and (early.t0 == 0).any()
    data = WindowData(early.subset(early.t0 == 0), FEAT)
    b = data.windows(range(min(4, len(data))))
    # Only the current step (the last of H) is valid at t0 = 0.
    assert not b["agent_valid"][:, :, :-1].any() and b["agent_valid"][:, 0, -1].all()
    with pytest.raises(WindowError, match="first_t0"):
        WindowIndex.build([Source(ds)], FEAT, first_t0=-1)


def test_ego_history_dropout_keeps_only_the_centre_agents_current_state(ds):
    """ego_history_dropout=p: a fixed hash of (row, seed) picks ~p of the rows; in those the
    centre agent (slot 0) keeps only its state at t0, everything else is untouched; the same
    rows give the same batch (exact resume); p outside [0, 1) is refused."""
    index = WindowIndex.build([Source(ds)], FEAT, window_stride=10, min_future_tokens=8)
    rows = list(range(len(index)))
    plain = WindowData(index, FEAT).windows(rows)
    data = WindowData(index, FEAT, ego_history_dropout=0.5, seed=1)
    b = data.windows(rows)
    dropped = ~b["agent_valid"][:, 0, :-1].any(axis=1) & plain["agent_valid"][:, 0, :-1].any(axis=1)
    assert 0.3 < dropped.mean() < 0.7
    assert not b["agent_feat"][dropped, 0, :-1].any()
    np.testing.assert_array_equal(b["agent_feat"][:, 0, -1], plain["agent_feat"][:, 0, -1])
    np.testing.assert_array_equal(b["agent_feat"][:, 1:], plain["agent_feat"][:, 1:])
    np.testing.assert_array_equal(b["agent_feat"][~dropped], plain["agent_feat"][~dropped])
    for key in ("start_xy", "prev_xy", "map_feat"):
        np.testing.assert_array_equal(b[key], plain[key])
    again = data.windows(rows[::-1])  # same rows in another order: the same decisions
    np.testing.assert_array_equal(again["agent_valid"][::-1], b["agent_valid"])
    other = WindowData(index, FEAT, ego_history_dropout=0.5, seed=2).windows(rows)
    assert not np.array_equal(other["agent_valid"], b["agent_valid"])
    with pytest.raises(WindowError, match="ego_history_dropout"):
        WindowData(index, FEAT, ego_history_dropout=1.0)


def test_perturb_centre_moves_the_world_and_blends_the_target_back(ds):
    """perturb_centre(w, lateral, yaw): the centre agent's history and start are untouched,
    every other position moves rigidly (distances kept), and its target future starts as its
    own logged motion and ends, from blend_s on, exactly on its logged path seen from the
    perturbed pose, whose offset at t0 is the perturbation itself."""
    from motionlm.features import make_window
    from motionlm.train.data import _rigid, perturb_centre

    sc = ds[0]
    w = make_window(sc, 30, 0, FEAT)
    p = perturb_centre(w, 0.8, 0.02, 2.0, FEAT.token_dt)
    np.testing.assert_array_equal(p.agent_feat[0], w.agent_feat[0])
    assert p.start_xy[0].tolist() == w.start_xy[0].tolist() and p.start_heading[0] == 0.0
    ok = w.agent_valid[:, -1] & (np.arange(len(w.agent_valid)) > 0)  # the other agents
    d0 = np.linalg.norm(w.agent_feat[ok, -1, None, :2] - w.agent_feat[None, ok, -1, :2], axis=-1)
    d1 = np.linalg.norm(p.agent_feat[ok, -1, None, :2] - p.agent_feat[None, ok, -1, :2], axis=-1)
    np.testing.assert_allclose(d1, d0, atol=1e-4)  # a rigid motion of the world
    np.testing.assert_allclose(
        p.agent_feat[ok, -1, :2], _rigid(w.agent_feat[ok, -1, :2], 0.8, 0.02), atol=1e-5
    )
    speeds = np.linalg.norm(p.agent_feat[ok, -1, 4:6], axis=-1)
    np.testing.assert_allclose(speeds, np.linalg.norm(w.agent_feat[ok, -1, 4:6], axis=-1), 1e-5)
    # the old origin, seen from 0.8 m left turned 0.02 rad left: 0.8 m right, a bit behind
    np.testing.assert_allclose(_rigid(np.zeros(2), 0.8, 0.02), [-0.016, -0.8], atol=2e-3)
    k = int(2.0 / FEAT.token_dt)  # token index of blend_s
    logged = _rigid(w.future_xy[0], 0.8, 0.02)
    np.testing.assert_allclose(p.future_xy[0, k - 1 :], logged[k - 1 :], atol=1e-5)
    first = p.future_xy[0, 0] - w.future_xy[0, 0]  # 0.5 s in: mostly still its own motion
    assert np.linalg.norm(first) < 0.2 * np.linalg.norm(logged[0] - w.future_xy[0, 0])
    np.testing.assert_allclose(p.future_xy[1:], _rigid(w.future_xy[1:], 0.8, 0.02), atol=1e-5)
    assert perturb_centre(w, 0.0, 0.0, 2.0, 0.5) is w


def test_ego_perturb_share_is_a_fixed_hash_and_validated(ds):
    from motionlm.train.data import PerturbConfig

    index = WindowIndex.build([Source(ds)], FEAT, window_stride=10, min_future_tokens=8)
    rows = list(range(len(index)))
    plain = WindowData(index, FEAT).windows(rows)
    data = WindowData(index, FEAT, seed=1, perturb=PerturbConfig(share=0.5))
    b = data.windows(rows)
    moved = ~np.all(np.isclose(b["map_feat"], plain["map_feat"]), axis=(1, 2, 3))
    assert 0.25 < moved.mean() < 0.75
    np.testing.assert_array_equal(b["agent_feat"][:, 0], plain["agent_feat"][:, 0])
    np.testing.assert_array_equal(b["map_feat"][~moved], plain["map_feat"][~moved])
    again = data.windows(rows[::-1])
    np.testing.assert_array_equal(again["future_xy"][::-1], b["future_xy"])
    with pytest.raises(WindowError, match="share"):
        PerturbConfig(share=1.5)
    with pytest.raises(WindowError, match="blend_s"):
        PerturbConfig(share=0.5, blend_s=0.0)
