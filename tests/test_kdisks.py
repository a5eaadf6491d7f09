"""k-disks: fitting covers the data, greedy encode / decode, serialisation, mismatches."""

from __future__ import annotations

import argparse
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from motionlm.tokenizer import (
    KDisksConfig,
    KDisksTokenizer,
    StartState,
    TokenizerError,
    TokenizerMismatchError,
    build_tokenizer,
    fit_kdisks,
    load_tokenizer,
    save_tokenizer,
)
from motionlm.tokenizer.stats import reconstruction_stats
from tests.fixtures import future_actions, synthetic_futures, synthetic_scene


@pytest.fixture(scope="module")
def fitted() -> KDisksTokenizer:
    vocab, _ = fit_kdisks(future_actions(synthetic_futures(1024, seed=0)), 512, seed=0)
    return KDisksTokenizer(vocab)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 1000), size=st.integers(4, 64), hw=st.floats(0.5, 10.0))
def test_fit_covers_every_sample_within_r(seed, size, hw):
    g = torch.Generator().manual_seed(seed)
    samples = torch.randn(400, 3, generator=g) * torch.tensor([3.0, 0.5, 0.05])
    vocab, r = fit_kdisks(samples, size, seed=seed, heading_weight=hw, coverage=1.0)
    assert vocab.shape == (size, 3)
    scale = torch.tensor([1.0, 1.0, hw])
    d = torch.cdist((samples * scale).double(), (vocab * scale).double()).min(1).values
    assert float(d.max()) <= r + 1e-4
    # Tokens are data points (no refinement): each one is a sample.
    assert float(torch.cdist(vocab.double(), samples.double()).min(1).values.max()) < 1e-5


def test_fit_is_seeded_and_radius_shrinks_with_size():
    samples = future_actions(synthetic_futures(256, seed=2))
    v1, r1 = fit_kdisks(samples, 64, seed=3)
    v2, r2 = fit_kdisks(samples, 64, seed=3)
    assert torch.equal(v1, v2) and r1 == r2
    _, r_big = fit_kdisks(samples, 256, seed=3)
    assert r_big < r1
    with pytest.raises(TokenizerError, match=r"samples must be \(S, 3\)"):
        fit_kdisks(samples[:, :2], 8)
    bad = samples.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(TokenizerError, match="non-finite"):
        fit_kdisks(bad, 8)


def test_exact_round_trip_of_token_built_trajectories(fitted):
    g = torch.Generator().manual_seed(0)
    n, T = 32, 16
    tokens = torch.randint(fitted.vocab_size, (n, T), generator=g)
    start = StartState(
        xy=torch.randn(n, 2, generator=g) * 20,
        heading=(torch.rand(n, generator=g) * 2 - 1) * math.pi,
        prev_xy=torch.randn(n, 2, generator=g) * 20,
    )
    xy, heading = fitted.decode(tokens, start)
    enc = fitted.encode(xy, torch.ones(n, T, dtype=torch.bool), start, future_heading=heading)
    assert torch.equal(enc.tokens, tokens) and not enc.clipped.any()
    # Decoded heading is the start heading plus the tokens' heading changes, wrapped.
    want = start.heading[:, None] + torch.cumsum(fitted.vocab[tokens, 2], 1)
    dh = torch.remainder(heading - want + math.pi, 2 * math.pi) - math.pi
    assert float(dh.abs().max()) < 1e-5


def test_reconstruction_on_synthetic_highway(fitted):
    rep = reconstruction_stats(fitted, synthetic_futures(256, seed=1))
    h8 = rep["horizons"]["8s"]
    # 512 tokens fitted on 16k actions; the default 1024-2048 do better (see bench).
    assert h8["ade"] < 0.12 and rep["horizons"]["1s"]["ade"] < 0.1
    assert rep["share_clipped"] < 0.01
    assert rep["usage"]["used_tokens"] > 400


def test_single_step_api_and_candidates(fitted):
    b = synthetic_futures(16, seed=4)
    enc = fitted.encode(b.future_xy, b.future_valid, b.start, future_heading=b.future_heading)
    dec, hd = fitted.decode(enc.tokens, b.start)
    state = fitted.init_state(b.start)
    for k in range(16):
        cand = fitted.candidates_xy(state)  # (16, V, 2)
        assert cand.shape == (16, 512, 2)
        # Without a heading target best_token is the nearest candidate position.
        tok = fitted.best_token(state, b.future_xy[:, k])
        d = (cand - b.future_xy[:, k, None]).norm(dim=-1)
        assert torch.equal(tok, d.argmin(1))
        state = fitted.step(state, enc.tokens[:, k])
        torch.testing.assert_close(state.xy, cand[torch.arange(16), enc.tokens[:, k]])
        torch.testing.assert_close(state.xy, dec[:, k])
        torch.testing.assert_close(state.heading, hd[:, k])


def test_batching_and_masks(fitted):
    b = synthetic_futures(6, seed=5)
    valid = b.future_valid.clone()
    valid[2, 5] = False
    r = lambda t: t.reshape(2, 3, *t.shape[1:])  # noqa: E731
    start = StartState(r(b.start.xy), r(b.start.heading), r(b.start.prev_xy))
    enc = fitted.encode(r(b.future_xy), r(valid), start)
    assert enc.tokens.shape == (2, 3, 16)
    assert not enc.valid[0, 2, 5:].any() and enc.valid[0, 2, :5].all()
    assert (enc.tokens[~enc.valid] == 0).all()
    for i in range(6):
        one = StartState(b.start.xy[i], b.start.heading[i], b.start.prev_xy[i])
        assert torch.equal(
            enc.tokens.reshape(6, 16)[i], fitted.encode(b.future_xy[i], valid[i], one).tokens
        )
    # After the agent disappears the decoded state coasts at its last step, heading held.
    dec, hd = fitted.decode(enc.tokens, start, enc.valid)
    step = dec[0, 2, 4] - dec[0, 2, 3]
    torch.testing.assert_close(dec[0, 2, 5] - dec[0, 2, 4], step)
    torch.testing.assert_close(dec[0, 2, 15] - dec[0, 2, 14], step, atol=1e-4, rtol=0)
    assert torch.equal(hd[0, 2, 5:], hd[0, 2, 4].expand(11))


def test_serialisation_and_mismatches(fitted, tmp_path):
    path = tmp_path / "vocab.safetensors"
    save_tokenizer(fitted, path)
    back = load_tokenizer(path)
    assert back.kind == "kdisks" and back.to_dict() == fitted.to_dict()
    assert torch.equal(back.tensors()["vocab"], fitted.vocab)
    b = synthetic_futures(4, seed=9)
    assert torch.equal(
        back.encode(b.future_xy, b.future_valid, b.start).tokens,
        fitted.encode(b.future_xy, b.future_valid, b.start).tokens,
    )
    with pytest.raises(TokenizerError, match=r"needs tensors\['vocab'\]"):
        build_tokenizer(fitted.to_dict())
    other = fitted.vocab.clone()
    other[0, 0] += 0.01
    with pytest.raises(TokenizerMismatchError, match="vocab_sha256"):
        build_tokenizer(fitted.to_dict(), {"vocab": other})
    with pytest.raises(TokenizerMismatchError, match="vocabulary"):
        fitted.check_compatible(KDisksTokenizer(other).to_dict())
    with pytest.raises(TokenizerMismatchError, match="vocabulary size"):
        fitted.check_compatible(KDisksTokenizer(other[:100]).to_dict())
    with pytest.raises(TokenizerMismatchError, match="kind differs"):
        fitted.check_compatible({"kind": "verlet"})
    with pytest.raises(TokenizerMismatchError, match="size=3"):
        KDisksTokenizer(other, KDisksConfig(size=3))
    with pytest.raises(TokenizerError, match=r"\(V, 3\)"):
        KDisksTokenizer(other[:, :2])


def test_cli_fit_then_stats(tmp_path, capsys):
    from motionlm.cli.tokenizer import add_cli, run_cli
    from motionlm.dataset import write_dataset

    data = tmp_path / "data"
    write_dataset(data, [synthetic_scene(seed=s) for s in range(2)], shard_size=2)
    parser = argparse.ArgumentParser()
    add_cli(parser)
    out = tmp_path / "vocab.safetensors"
    args = parser.parse_args(
        ["fit", "--data", str(data), "--size", "32", "--out", str(out), "--max-windows", "40"]
    )
    assert run_cli(args) == 0
    assert "k-disks: 32 tokens" in capsys.readouterr().out
    tok = load_tokenizer(out)
    assert tok.vocab_size == 32
    args = parser.parse_args(
        ["stats", "--data", str(data), "--vocab", str(out), "--max-windows", "20"]
    )
    assert run_cli(args) == 0
    assert "kdisks tokenizer, V=32" in capsys.readouterr().out
