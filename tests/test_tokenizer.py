"""Verlet tokenizer, the shared interface, the factory, stats and the CLI, on tiny data."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from motionlm.features import FeatureConfig, make_window
from motionlm.tokenizer import (
    StartState,
    TokenizerError,
    TokenizerMismatchError,
    VerletConfig,
    VerletTokenizer,
    build_tokenizer,
    load_tokenizer,
    save_tokenizer,
)
from motionlm.tokenizer.base import rotate_back
from motionlm.tokenizer.stats import local_actions, reconstruction_stats, windows_to_batch
from tests.fixtures import synthetic_futures, synthetic_scene

TOK = VerletTokenizer()
W = TOK.cfg.bin_width  # 0.2 m


def straight(n: int, T: int, speed: float, heading: float = 0.0) -> tuple[torch.Tensor, StartState]:
    """n agents at `speed` m/s along `heading`, from the origin, 2 Hz."""
    u = torch.tensor([math.cos(heading), math.sin(heading)])
    k = torch.arange(1, T + 1, dtype=torch.float32)[:, None]
    xy = (k * speed * 0.5 * u).expand(n, T, 2).clone()
    start = StartState(
        xy=torch.zeros(n, 2),
        heading=torch.full((n,), heading),
        prev_xy=(-speed * 0.5 * u).expand(n, 2).clone(),
    )
    return xy, start


def test_defaults_and_presets():
    assert (
        TOK.vocab_size == 19 * 31
        and TOK.centre_token == 9 * 31 + 15
        and TOK.kind == "verlet"
        and TOK.token_dt == 0.5
    )
    assert W == pytest.approx(0.2)
    m = VerletTokenizer(VerletConfig.preset("motionlm"))
    assert m.vocab_size == 169 and m.cfg.bin_width == pytest.approx(36 / 127)
    with pytest.raises(TokenizerError, match="unknown Verlet preset"):
        VerletConfig.preset("nope")
    with pytest.raises(TokenizerError, match="verlet_bins"):
        VerletConfig(verlet_bins=4)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    max_acc=st.floats(0.0, 5.0),
    max_yaw=st.floats(0.0, 0.15),
)
def test_error_within_half_bin_at_every_horizon(seed, max_acc, max_yaw):
    b = synthetic_futures(64, seed=seed, max_acc=max_acc, max_yaw_rate=max_yaw)
    enc = TOK.encode(b.future_xy, b.future_valid, b.start)
    assert not enc.clipped.any()
    xy, _ = TOK.decode(enc.tokens, b.start, enc.valid)
    c, s = torch.cos(b.start.heading)[:, None], torch.sin(b.start.heading)[:, None]
    err = rotate_back(xy - b.future_xy, c, s)  # per-axis error in each agent's t0 frame
    assert float(err.abs().max()) <= W / 2 + 1e-3
    # Does not grow: the last step is bounded like the first.
    assert float(err[:, -1].abs().max()) <= W / 2 + 1e-3


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), heading=st.floats(-math.pi, math.pi))
def test_exact_round_trip_of_token_built_trajectories(seed, heading):
    g = torch.Generator().manual_seed(seed)
    n, T = 16, 16
    # Changes within +-3 bins per axis keep the delta grid away from saturation.
    change = torch.randint(-3, 4, (n, T, 2), generator=g)
    tokens = (change[..., 0] + 9) * 31 + (change[..., 1] + 15)
    speed = 5 + 25 * torch.rand(n, generator=g)
    start = StartState(
        xy=torch.randn(n, 2, generator=g) * 30,
        heading=torch.full((n,), heading),
        prev_xy=torch.zeros(n, 2),
    )
    back = torch.stack([torch.cos(start.heading), torch.sin(start.heading)], -1) * speed[:, None]
    start = StartState(xy=start.xy, heading=start.heading, prev_xy=start.xy - 0.5 * back)
    xy, _ = TOK.decode(tokens, start)
    enc = TOK.encode(xy, torch.ones(n, T, dtype=torch.bool), start)
    assert torch.equal(enc.tokens, tokens)
    assert not enc.clipped.any()


def test_centre_token_is_constant_velocity_and_heading_follows_motion():
    xy, start = straight(2, 16, speed=20.0, heading=0.3)
    enc = TOK.encode(xy, torch.ones(2, 16, dtype=torch.bool), start)
    assert (enc.tokens == TOK.centre_token).all()
    dec, heading = TOK.decode(enc.tokens, start)
    assert float((dec - xy).norm(dim=-1).max()) < 0.15
    # Heading from the quantised delta direction: within atan(0.1 / 10) of 0.3.
    assert float((heading - 0.3).abs().max()) < 0.011


def test_stopped_agent_holds_its_start_heading():
    xy = torch.full((1, 8, 2), 0.0)
    start = StartState(xy=torch.zeros(1, 2), heading=torch.tensor([1.2]), prev_xy=torch.zeros(1, 2))
    enc = TOK.encode(xy, torch.ones(1, 8, dtype=torch.bool), start)
    dec, heading = TOK.decode(enc.tokens, start)
    assert float(dec.abs().max()) == 0.0
    assert torch.allclose(heading, torch.tensor(1.2))


def test_clipping_is_counted_not_wrapped():
    xy, start = straight(1, 8, speed=20.0)
    xy[0, 4:, 0] += 5.0  # a 5 m jump at step 4: a change of 25 bins, the range is 9
    enc = TOK.encode(xy, torch.ones(1, 8, dtype=torch.bool), start)
    # Step 4 falls short (clipped), step 5 catches up, 6-7 must brake back to 10 m per step
    # faster than 1.8 m per step allows (clipped again): counted each time.
    assert enc.clipped[0].tolist() == [False, False, False, False, True, False, True, True]
    dec, _ = TOK.decode(enc.tokens, start)
    # Clipped to the largest forward change (+9 bins = 1.8 m), never wrapped backwards.
    assert float(dec[0, 4, 0] - dec[0, 3, 0]) == pytest.approx(10.0 + 9 * W, abs=1e-4)
    # Lateral changes reach +-15 bins (3 m): a 2.5 m sidestep is not clipped, 4 m is.
    side, s1 = straight(2, 4, speed=20.0)
    side[0, 2:, 1] += 2.5
    side[1, 2:, 1] += 4.0
    enc = TOK.encode(side, torch.ones(2, 4, dtype=torch.bool), s1)
    assert not enc.clipped[0, 2] and enc.clipped[1, 2]
    # The absolute delta range: 60 m/s = 30 m per step > 22 m.
    fast, s2 = straight(1, 4, speed=60.0)
    enc = TOK.encode(fast, torch.ones(1, 4, dtype=torch.bool), s2)
    assert enc.clipped.all()
    dec, _ = TOK.decode(enc.tokens, s2)
    assert float(dec[0, -1, 0] - dec[0, -2, 0]) == pytest.approx(22.0, abs=1e-4)


def test_masks_prefix_and_constant_velocity_after_disappearance():
    xy, start = straight(3, 6, speed=10.0)
    valid = torch.ones(3, 6, dtype=torch.bool)
    valid[0, 2] = False  # a gap: everything after is masked too
    valid[1] = False  # never valid
    xy[0, 2] = float("nan")  # NaN at an invalid step is ignored
    enc = TOK.encode(xy, valid, start)
    assert enc.valid[0].tolist() == [True, True, False, False, False, False]
    assert not enc.valid[1].any() and enc.valid[2].all()
    assert (enc.tokens[~enc.valid] == 0).all() and not enc.clipped[~enc.valid].any()
    dec, heading = TOK.decode(enc.tokens, start, enc.valid)
    # Coasting at the last delta (5 m per step) and the held heading.
    np.testing.assert_allclose(dec[0, :, 0].numpy(), [5, 10, 15, 20, 25, 30], atol=1e-4)
    np.testing.assert_allclose(dec[1, :, 0].numpy(), [5, 10, 15, 20, 25, 30], atol=1e-4)
    assert float(heading.abs().max()) < 1e-6


def test_batching_over_leading_dims_matches_one_by_one():
    b = synthetic_futures(12, seed=3)
    shaped = lambda t: t.reshape(3, 4, *t.shape[1:])  # noqa: E731
    start = StartState(shaped(b.start.xy), shaped(b.start.heading), shaped(b.start.prev_xy))
    valid = b.future_valid.clone()
    valid[5, 9:] = False
    enc = TOK.encode(shaped(b.future_xy), shaped(valid), start)
    dec, hd = TOK.decode(enc.tokens, start, enc.valid)
    for i in range(12):
        one = StartState(b.start.xy[i], b.start.heading[i], b.start.prev_xy[i])
        e1 = TOK.encode(b.future_xy[i], valid[i], one)
        d1, h1 = TOK.decode(e1.tokens, one, e1.valid)
        assert torch.equal(enc.tokens.reshape(12, -1)[i], e1.tokens)
        torch.testing.assert_close(dec.reshape(12, 16, 2)[i], d1)
        torch.testing.assert_close(hd.reshape(12, 16)[i], h1)


def test_single_step_api_agrees_with_decode_and_encode():
    b = synthetic_futures(32, seed=7)
    enc = TOK.encode(b.future_xy, b.future_valid, b.start)
    dec, hd = TOK.decode(enc.tokens, b.start)
    state = TOK.init_state(b.start)
    for k in range(16):
        cand = TOK.candidates_xy(state)
        assert cand.shape == (32, TOK.vocab_size, 2)
        tok = TOK.best_token(state, b.future_xy[:, k])
        assert torch.equal(tok, enc.tokens[:, k])
        # The greedy token is the nearest candidate.
        d = (cand - b.future_xy[:, k, None]).norm(dim=-1)
        torch.testing.assert_close(d.gather(1, tok[:, None])[:, 0], d.min(1).values)
        nxt = cand[torch.arange(32), tok]
        state = TOK.step(state, tok)
        torch.testing.assert_close(state.xy, nxt)
        torch.testing.assert_close(state.xy, dec[:, k])
        torch.testing.assert_close(state.heading, hd[:, k])


def test_bad_inputs_raise_clear_errors():
    xy, start = straight(2, 4, speed=10.0)
    valid = torch.ones(2, 4, dtype=torch.bool)
    bad = xy.clone()
    bad[1, 2, 0] = float("nan")
    with pytest.raises(TokenizerError, match="non-finite value at valid index"):
        TOK.encode(bad, valid, start)
    with pytest.raises(TokenizerError, match="future_valid"):
        TOK.encode(xy, valid[:, :3], start)
    with pytest.raises(TokenizerError, match="batch shape"):
        TOK.encode(xy[:1], valid[:1], start)
    nan_start = StartState(start.xy, start.heading * float("nan"), start.prev_xy)
    with pytest.raises(TokenizerError, match=r"StartState.heading has non-finite"):
        TOK.encode(xy, valid, nan_start)
    with pytest.raises(TokenizerError, match=r"token ids must be in 0\.\.588"):
        TOK.decode(torch.full((2, 4), 589), start)
    with pytest.raises(TokenizerError, match="must be integers"):
        TOK.decode(torch.zeros(2, 4), start)


def test_check_compatible_names_the_difference():
    TOK.check_compatible(TOK.to_dict(), dt=0.1)
    other = VerletTokenizer(VerletConfig.preset("motionlm")).to_dict()
    with pytest.raises(TokenizerMismatchError, match="vocabulary size"):
        TOK.check_compatible(other)
    with pytest.raises(TokenizerMismatchError, match="kind differs"):
        TOK.check_compatible({**TOK.to_dict(), "kind": "kdisks"})
    with pytest.raises(TokenizerMismatchError, match="token_dt"):
        TOK.check_compatible({**TOK.to_dict(), "token_dt": 0.4})
    with pytest.raises(TokenizerMismatchError, match="not a multiple of the dataset dt"):
        TOK.check_compatible(TOK.to_dict(), dt=0.3)


def test_factory_and_safetensors_round_trip(tmp_path):
    tok = build_tokenizer(
        {"kind": "verlet", "verlet_bins": 15, "verlet_bins_lateral": None, "delta_bins": 201}
    )
    assert tok.vocab_size == 225
    path = tmp_path / "tokenizer.safetensors"
    save_tokenizer(tok, path)
    back = load_tokenizer(path)
    assert back.to_dict() == tok.to_dict()
    torch.testing.assert_close(back.tensors()["delta_centres"], tok.tensors()["delta_centres"])
    b = synthetic_futures(8, seed=1)
    assert torch.equal(
        back.encode(b.future_xy, b.future_valid, b.start).tokens,
        tok.encode(b.future_xy, b.future_valid, b.start).tokens,
    )
    assert build_tokenizer(None).to_dict() == TOK.to_dict()
    with pytest.raises(TokenizerError, match="'kind'"):
        build_tokenizer({"kind": "bpe"})
    with pytest.raises(TokenizerMismatchError, match="'version'"):
        build_tokenizer({"kind": "verlet", "version": 99})
    with pytest.raises(ValueError, match="verlet_binz"):
        build_tokenizer({"kind": "verlet", "verlet_binz": 3})
    with pytest.raises(TokenizerMismatchError, match="delta_centres"):
        build_tokenizer(TOK.to_dict(), {"delta_centres": torch.zeros(5)})
    with pytest.raises(TokenizerError, match="does not exist"):
        load_tokenizer(tmp_path / "missing.safetensors")


# ---- windows, stats, CLI on hand-built scenes -------------------------------------------------


def test_stats_on_windows():
    cfg = FeatureConfig(num_modeled=2, num_context=3, num_polylines=2)
    scene = synthetic_scene()
    windows = [make_window(scene, t0, c, cfg) for t0 in (10, 30, 60) for c in range(3)]
    b = windows_to_batch(windows)
    assert b.future_xy.shape == (9, 2, 16, 2) and b.start.xy.shape == (9, 2, 2)
    # t0=60: steps 65..135, valid while < 120 -> 11 tokens.
    assert int(b.future_valid[6, 0].sum()) == 11
    rep = reconstruction_stats(TOK, windows)
    assert set(rep["horizons"]) == {"1s", "3s", "5s", "8s"}
    for h in rep["horizons"].values():
        assert h["max"] <= math.sqrt(2) * W / 2 + 1e-3 and 0 < h["ade"] <= h["max"]
    assert rep["share_clipped"] == 0.0 and rep["tokens"] == int(b.future_valid.sum())
    assert 0 < rep["usage"]["entropy_bits"] <= rep["usage"]["max_entropy_bits"]
    assert rep["usage"]["dead_tokens"] + rep["usage"]["used_tokens"] == 589
    acts = local_actions(windows)
    assert acts.shape == (int(b.future_valid.sum()), 3)
    # Forward steps of 7.5-17 m per 0.5 s, little sideways motion in the agent's own frame.
    assert float(acts[:, 0].min()) > 7.0 and float(acts[:, 0].max()) < 18.0
    assert float(acts[:, 1].abs().max()) < 0.6 and float(acts[:, 2].abs().max()) < 0.1


def test_cli_stats_on_a_written_dataset(tmp_path, capsys):
    from motionlm.cli.tokenizer import add_cli, run_cli
    from motionlm.dataset import write_dataset

    data = tmp_path / "data"
    write_dataset(data, [synthetic_scene(seed=s) for s in range(2)], shard_size=2)
    parser = argparse.ArgumentParser()
    add_cli(parser)
    out = tmp_path / "stats.json"
    args = parser.parse_args(
        ["stats", "--data", str(data), "--max-windows", "20", "--json", str(out)]
    )
    assert run_cli(args) == 0
    text = capsys.readouterr().out
    assert "verlet tokenizer, V=589" in text and "8s" in text
    rep = json.loads(out.read_text())
    assert rep["windows"] == 20 and rep["horizons"]["8s"]["max"] <= 0.1415
    args = parser.parse_args(["stats", "--data", str(data), "--kind", "kdisks"])
    with pytest.raises(Exception, match="needs --vocab"):
        run_cli(args)
