"""Export and the numpy runtime: sampling maths, the spec checks, the loop, parity with eager."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from motionlm.features import FeatureConfig
from motionlm.runtime import (
    EXPORT_FORMAT,
    FORMAT_VERSION,
    ExportedModel,
    ExportError,
    InputSpecError,
    cache_names,
    check_feeds,
    filter_logits,
    make_token_decoder,
    new_cache_names,
    parse_spec,
    read_spec,
    sample_tokens,
    sha256_file,
)

# torch.export / torch.onnx internals warn about their own deprecated pytree API.
pytestmark = pytest.mark.filterwarnings("ignore::FutureWarning")

# ------------------------------------------------------------------ sampling from logits


def test_greedy_is_argmax_and_temperature_zero_is_greedy():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(5, 7, 11)).astype(np.float32)
    want = logits.argmax(-1)
    assert np.array_equal(sample_tokens(logits, rng, greedy=True), want)
    assert np.array_equal(sample_tokens(logits, rng, temperature=0.0), want)
    assert sample_tokens(logits, rng).shape == (5, 7)


def test_top_k_and_top_p_never_sample_outside_the_kept_set():
    logits = np.log(np.array([[0.5, 0.3, 0.15, 0.05]] * 4000))
    rng = np.random.default_rng(1)
    tok = sample_tokens(logits, rng, top_p=0.78)  # nucleus = {0, 1}: 0.5 + 0.3 >= 0.78
    assert set(np.unique(tok)) == {0, 1}
    assert abs((tok == 0).mean() - 0.5 / 0.8) < 0.03
    tok = sample_tokens(logits, rng, top_k=3)
    assert set(np.unique(tok)) == {0, 1, 2}
    assert abs((tok == 2).mean() - 0.15 / 0.95) < 0.03
    p = filter_logits(logits[:1], top_p=0.81)
    np.testing.assert_allclose(p[0], [0.5 / 0.95, 0.3 / 0.95, 0.15 / 0.95, 0.0])
    p = filter_logits(logits[:1], top_p=1e-6)  # the most likely token is always kept
    np.testing.assert_allclose(p[0], [1.0, 0, 0, 0])


def test_blocked_search_equals_a_full_cumsum_search():
    """_first_above (block sums, then one block's cumsum) returns the first index whose
    inclusive cumulative weight exceeds the target, for V below, at and above a block
    multiple, targets at block edges and beyond the total (clamped)."""
    from motionlm.runtime.sampling import _first_above

    rng = np.random.default_rng(4)
    for V in (5, 32, 64, 589):
        w = rng.random((40, V)).astype(np.float32)
        w[:, rng.random(V) < 0.3] = 0.0  # zero-weight tokens are never returned
        w[:, 0] += 1e-3
        cs = np.cumsum(w.astype(np.float64), axis=-1)
        targets = np.concatenate(
            [
                rng.random((40, 1)) * cs[:, -1:],
                cs[:, min(31, V - 1)][:, None] + 1e-4,
                cs[:, -1:] * 2.0,
            ],
            axis=1,
        ).astype(np.float32)
        for j in range(targets.shape[1]):
            t = targets[:, j : j + 1]
            want = np.minimum((cs <= t).sum(-1), V - 1)
            got = _first_above(w, t)[:, 0]
            assert np.array_equal(got, want), (V, j)
            inside = t[:, 0] < cs[:, -1]
            assert (w[inside, got[inside]] > 0).all()
            # inclusive: the first index whose cumulative weight reaches the target
            want = np.minimum((cs < t).sum(-1), V - 1)
            assert np.array_equal(_first_above(w, t, inclusive=True)[:, 0], want), (V, j)


@pytest.mark.parametrize("rounds", [32, 0])
def test_rejection_sampled_nucleus_matches_the_sorted_filter(monkeypatch, rounds):
    """top_p >= 0.8 samples the nucleus by rejection (no sort): the tokens stay inside the
    sorted filter's nucleus, tied weights at the cut included, and their frequencies match
    its probabilities. rounds = 0 forces every row through the sort fallback."""
    import motionlm.runtime.sampling as sampling

    monkeypatch.setattr(sampling, "_REJECTION_ROUNDS", rounds)
    rng = np.random.default_rng(11)
    logits = rng.normal(size=(3, 40)).astype(np.float32) * 1.5
    logits[1, :10] = logits[1, 10]  # ties, some of them at the cut
    logits[2] = np.round(logits[2])  # many ties
    for top_p in (0.8, 0.9, 0.97):
        p = filter_logits(logits, top_p=top_p)
        tok = sample_tokens(np.repeat(logits, 20000, axis=0), rng, top_p=top_p).reshape(3, -1)
        for row in range(3):
            freq = np.bincount(tok[row], minlength=40) / tok.shape[1]
            assert set(np.nonzero(freq)[0]) <= set(np.nonzero(p[row])[0]), (top_p, row)
            assert 0.5 * np.abs(freq - p[row]).sum() < 0.03, (top_p, row)


def test_repeated_draws_equal_sampling_repeated_logits():
    """sample_tokens(..., repeats=R) filters each row once and draws R tokens: the same
    tokens, with the same generator, as sampling np.repeat(logits, R, axis=0)."""
    logits = np.random.default_rng(9).normal(size=(2, 3, 589)).astype(np.float32)
    for kw in ({"top_p": 0.9}, {"top_k": 20}, {"temperature": 0.7}, {"greedy": True}):
        a = sample_tokens(logits, np.random.default_rng(1), repeats=5, **kw)
        b = sample_tokens(np.repeat(logits, 5, axis=0), np.random.default_rng(1), **kw)
        assert a.shape == (10, 3) and np.array_equal(a, b), kw
    with pytest.raises(ValueError, match="repeats must be >= 1"):
        sample_tokens(logits, np.random.default_rng(1), repeats=0)
    with pytest.raises(ValueError, match=r"needs logits \(B, ..., V\)"):
        sample_tokens(logits[0, 0], np.random.default_rng(1), repeats=2)


def test_sampled_frequencies_match_the_nucleus_probabilities_on_a_large_vocabulary():
    """V = 589 (the default Verlet vocabulary): the empirical token frequencies of 40k draws
    match filter_logits' probabilities: total variation < 0.04 (sampling noise over the 165
    kept tokens is ~0.02; an off-by-one token index gives ~0.9)."""
    logits = np.random.default_rng(5).normal(size=(1, 589)).astype(np.float32) * 2.0
    p = filter_logits(logits, top_p=0.9)[0]
    tok = sample_tokens(np.repeat(logits, 40000, axis=0), np.random.default_rng(6), top_p=0.9)
    freq = np.bincount(tok, minlength=589) / tok.size
    assert set(np.nonzero(freq)[0]) <= set(np.nonzero(p)[0])
    assert 0.5 * np.abs(freq - p).sum() < 0.04
    assert 0.5 * np.abs(np.roll(freq, 1) - p).sum() > 0.5  # the check can fail


def test_sampling_frequencies_follow_the_temperature():
    logits = np.log(np.array([[0.6, 0.4]] * 20000))
    tok = sample_tokens(logits, np.random.default_rng(2), temperature=0.5)
    # p^(1/T) renormalised: 0.36 / (0.36 + 0.16)
    assert abs((tok == 0).mean() - 0.36 / 0.52) < 0.015


def test_sampling_is_reproducible_from_the_seed():
    logits = np.random.default_rng(3).normal(size=(64, 32))
    a = sample_tokens(logits, np.random.default_rng(7), top_p=0.9)
    b = sample_tokens(logits, np.random.default_rng(7), top_p=0.9)
    c = sample_tokens(logits, np.random.default_rng(8), top_p=0.9)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


@pytest.mark.parametrize(
    "kwargs,message",
    [({"temperature": -1.0}, "temperature"), ({"top_p": 0.0}, "top_p"), ({"top_k": -2}, "top_k")],
)
def test_bad_sampling_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        filter_logits(np.zeros((1, 4)), **kwargs)


# ------------------------------------------------------------------ a fake export (numpy graphs)

L_, H_, DH, D, V, A, T = 2, 2, 3, 4, 9, 3, 5
FAKE_TOKENIZER = {
    "kind": "verlet",
    "vocab_size": V,
    "delta_min": -2.0,
    "delta_max": 2.0,
    "delta_bins": 21,
    "verlet_bins": 3,
    "heading_min_step": 0.5,
}


def _t(name, dtype, *shape):
    return {"name": name, "dtype": dtype, "shape": list(shape)}


def fake_spec_dict() -> dict:
    fcfg = FeatureConfig(num_modeled=A, num_context=4, future_tokens=T, num_polylines=2)
    return {
        "format": EXPORT_FORMAT,
        "format_version": FORMAT_VERSION,
        "motionlm_version": "test",
        "backend": "numpy",
        "decoding": {
            "vocab_size": V,
            "bos_token": V,
            "num_layers": L_,
            "num_heads": H_,
            "head_dim": DH,
            "num_modeled": A,
            "future_tokens": T,
        },
        "feature_config": {k: getattr(fcfg, k) for k in fcfg.__dataclass_fields__},
        "tokenizer": {"config": FAKE_TOKENIZER, "tensors": {}},
        "files": {},
        "graphs": {
            "encoder": {
                "file": "enc",
                "inputs": [_t("agent_feat", "float32", "B", "N", "H", 8)],
                "outputs": [
                    _t("memory", "float32", "B", 2, D),
                    _t("agent_emb", "float32", "B", A, D),
                ],
            },
            "decoder_step": {
                "file": "dec",
                "inputs": [  # R rollouts of each of B scenes; the scene tensors per scene
                    _t("step_tokens", "int64", "B", "R", "A"),
                    _t("step", "int64"),
                    _t("memory", "float32", "B", 2, D),
                    _t("agent_emb", "float32", "B", "A", D),
                    *(_t(n, "float32", "B", "R", H_, "S", DH) for n in cache_names(L_)),
                ],
                "outputs": [  # rows: B * R
                    _t("logits", "float32", "B*R", "A", V),
                    *(_t(n, "float32", "B*R", H_, "S1", DH) for n in new_cache_names(L_)),
                ],
            },
        },
    }


def fake_model(seen: list | None = None) -> ExportedModel:
    """Graphs in numpy: logits depend on the scene, the previous tokens, the step and S."""

    def enc(f):
        x = f["agent_feat"].sum(axis=(1, 2, 3))  # (B,)
        return {
            "memory": np.tile(x[:, None, None], (1, 2, D)).astype(np.float32),
            "agent_emb": np.tile(x[:, None, None], (1, A, D)).astype(np.float32),
        }

    def dec(f):
        if seen is not None:
            seen.append((int(f["step"]), f["k_cache_0"].shape, len(f["memory"])))
        B, R = f["step_tokens"].shape[:2]
        S = f["k_cache_0"].shape[3]
        assert all(f[n].shape == f["k_cache_0"].shape for n in cache_names(L_))
        score = (
            f["memory"][:, None, 0, 0, None, None] * 0.37  # (B, 1, 1, 1): per scene
            + f["step_tokens"][..., None] * 1.3
            + np.arange(V) * (int(f["step"]) + 1)
            + np.arange(A)[:, None] * 2.1
            + S * 0.11
        )
        logits = np.sin(score).astype(np.float32).reshape(B * R, A, V)
        new = np.ones((B, R, H_, A, DH), np.float32)
        grown = [
            np.concatenate([f[n], new], axis=3).reshape(B * R, H_, S + A, DH)
            for n in cache_names(L_)
        ]
        return {"logits": logits, **dict(zip(new_cache_names(L_), grown))}

    spec = parse_spec(fake_spec_dict(), "fake")
    tokdec = make_token_decoder(FAKE_TOKENIZER, {"delta_centres": np.linspace(-2, 2, 21)})
    return ExportedModel(spec, {"encoder": enc, "decoder_step": dec}, tokdec)


def fake_batch(B: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "agent_feat": rng.normal(size=(B, 4, 11, 8)).astype(np.float32),
        "start_xy": rng.normal(size=(B, 4, 2)).astype(np.float32),
        "start_heading": rng.normal(size=(B, 4)).astype(np.float32),
        "prev_xy": rng.normal(size=(B, 4, 2)).astype(np.float32),
        "start_valid": rng.random((B, 4)) < 0.8,
    }


def test_loop_grows_the_cache_by_a_per_step_and_repeats_scenes_per_rollout():
    seen: list = []
    m = fake_model(seen)
    batch = fake_batch(B=2)
    pred = m.predict(batch, num_rollouts=3, greedy=True)
    assert pred.tokens.shape == (2, 3, A, T) and pred.xy.shape == (2, 3, A, T, 2)
    assert [s for s, _, _ in seen] == list(range(T))
    assert [shape[3] for _, shape, _ in seen] == [A * t for t in range(T)]
    # Step 0 (BOS, empty cache) is the same for every rollout: it runs once per scene and
    # is repeated; later steps run R = 3 rollouts of each scene, against the 2 scenes'
    # memory (not repeated).
    assert [shape[:2] for _, shape, _ in seen] == [(2, 1)] + [(2, 3)] * (T - 1)
    assert [scenes for _, _, scenes in seen] == [2] * T
    # Greedy: every rollout of a scene is the same, and equal to a one-scene run.
    assert (pred.tokens == pred.tokens[:, :1]).all()
    one = m.predict({k: v[1:] for k, v in batch.items()}, num_rollouts=1, greedy=True)
    assert np.array_equal(one.tokens[0, 0], pred.tokens[1, 0])
    # Decoded from each agent's own start state.
    st = {
        k: np.broadcast_to(batch[k][:, None, :A], (2, 3, *batch[k][:, :A].shape[1:]))
        for k in ("start_xy", "start_heading", "prev_xy")
    }
    xy, _ = m.token_decoder.decode(pred.tokens, st["start_xy"], st["start_heading"], st["prev_xy"])
    np.testing.assert_array_equal(pred.xy, xy)
    np.testing.assert_array_equal(pred.agent_valid, batch["start_valid"][:, :A])


def test_shorter_plans_are_the_prefix_of_full_ones():
    m = fake_model()
    batch = fake_batch(B=1)
    full = m.predict(batch, num_rollouts=2, greedy=True)
    short = m.predict(batch, num_rollouts=2, greedy=True, num_steps=2)
    assert short.tokens.shape == (1, 2, A, 2) and short.xy.shape == (1, 2, A, 2, 2)
    np.testing.assert_array_equal(short.tokens, full.tokens[..., :2])
    np.testing.assert_array_equal(short.xy, full.xy[..., :2, :])
    with pytest.raises(ValueError, match=r"num_steps must be in \[1, 5\]"):
        m.predict(batch, num_steps=6)


def test_sampled_rollouts_differ_and_repeat_with_the_seed():
    m = fake_model()
    batch = fake_batch(B=1)
    a = m.predict(batch, num_rollouts=8, seed=5).tokens
    b = m.predict(batch, num_rollouts=8, seed=np.random.default_rng(5)).tokens
    assert np.array_equal(a, b)
    assert len({r.tobytes() for r in a[0]}) > 1
    assert a.min() >= 0 and a.max() < V


# ------------------------------------------------------------------ spec checks


def test_wrong_input_shape_and_dtype_name_the_input():
    m = fake_model()
    bad = fake_batch()
    bad["agent_feat"] = bad["agent_feat"][..., :7]
    with pytest.raises(InputSpecError, match=r"'encoder' input 'agent_feat'.*axis 3 must be 8"):
        m.predict(bad)
    bad = fake_batch()
    bad["agent_feat"] = bad["agent_feat"][0]
    with pytest.raises(InputSpecError, match=r"input 'agent_feat'.*expected rank 4"):
        m.predict(bad)
    with pytest.raises(InputSpecError, match=r"input 'agent_feat' is missing"):
        m.predict({"start_xy": np.zeros((1, 4, 2))})
    bad = fake_batch()
    del bad["start_valid"]
    with pytest.raises(InputSpecError, match=r"predict: batch has no 'start_valid'"):
        m.predict(bad)
    g = m.spec.graphs["decoder_step"]
    with pytest.raises(InputSpecError, match=r"input 'step_tokens' has dtype float32"):
        check_feeds(g, {"step_tokens": np.zeros((2, A), np.float32)})
    feeds = {
        "step_tokens": np.zeros((2, 1, A), np.int64),
        "step": np.int64(0),
        "memory": np.zeros((3, 2, D), np.float32),
        "agent_emb": np.zeros((2, A, D), np.float32),
        **{n: np.zeros((2, 1, H_, 0, DH), np.float32) for n in cache_names(L_)},
    }
    with pytest.raises(InputSpecError, match=r"input 'memory'.*axis 0 \(B\) is 3 but B is 2"):
        check_feeds(g, feeds)
    feeds["memory"] = np.zeros((2, 2, D), np.float64)  # float64 is cast, not rejected
    assert check_feeds(g, feeds)["memory"].dtype == np.float32
    # The runtime's rows must be a whole number of rollouts per scene.
    caches = [np.zeros((2, H_, 0, DH), np.float32)] * L_
    scene = {"memory": np.zeros((3, 2, D), np.float32), "agent_emb": np.zeros((3, A, D))}
    with pytest.raises(InputSpecError, match=r"R rollouts of each of the 3 scenes of 'memory'"):
        m.decode_step(np.zeros((2, A), np.int64), 0, scene, caches, caches)


def _write_export_dir(tmp_path: Path) -> Path:
    d = tmp_path / "exp"
    d.mkdir()
    spec = fake_spec_dict()
    for name in ("enc", "dec"):
        (d / name).write_bytes(name.encode() * 10)
        spec["files"][name] = {"sha256": sha256_file(d / name), "bytes": 30}
    (d / "export.json").write_text(json.dumps(spec))
    return d


def test_export_dir_errors(tmp_path):
    with pytest.raises(ExportError, match="not a directory"):
        read_spec(tmp_path / "nope")
    with pytest.raises(ExportError, match=r"not a motionlm export: no export.json"):
        read_spec(tmp_path)
    d = _write_export_dir(tmp_path)
    assert read_spec(d).decoding.vocab_size == V
    data = json.loads((d / "export.json").read_text())
    (d / "export.json").write_text(json.dumps({**data, "format_version": 99}))
    with pytest.raises(ExportError, match=r"format_version 99 is not supported"):
        read_spec(d)
    (d / "export.json").write_text(json.dumps({**data, "format": "other"}))
    with pytest.raises(ExportError, match=r"key 'format'"):
        read_spec(d)
    (d / "export.json").write_text("{not json")
    with pytest.raises(ExportError, match="not valid JSON"):
        read_spec(d)
    (d / "export.json").write_text(json.dumps(data))
    (d / "dec").write_bytes(b"changed")
    with pytest.raises(ExportError, match=r"dec: sha256 does not match"):
        read_spec(d)
    (d / "dec").unlink()
    with pytest.raises(ExportError, match=r"listed file 'dec' is missing"):
        read_spec(d)
    del data["files"]["enc"]
    (d / "export.json").write_text(json.dumps(data))
    with pytest.raises(ExportError, match=r"\['enc'\] are used but not listed"):
        read_spec(d)


# ------------------------------------------------------------------ numpy tokenizer decode parity


def _random_start(rng: np.random.Generator, shape: tuple[int, ...]):
    xy = rng.uniform(-50, 50, (*shape, 2)).astype(np.float32)
    heading = rng.uniform(-np.pi, np.pi, shape).astype(np.float32)
    speed = rng.uniform(0, 35, shape)
    back = np.stack([np.cos(heading), np.sin(heading)], -1) * (0.5 * speed)[..., None]
    # Some lateral motion: an exact half-bin tie (zero lateral delta on a grid without a zero
    # bin, the "motionlm" preset) rounds by float noise in torch and numpy alike.
    prev = (xy - back + rng.normal(0, 0.3, back.shape)).astype(np.float32)
    return xy, heading, prev


def _numpy_tensors(tok) -> dict[str, np.ndarray]:
    return {k: v.numpy() for k, v in tok.tensors().items()}


@pytest.mark.parametrize("kind", ["verlet", "verlet-motionlm", "kdisks"])
def test_numpy_token_decode_matches_the_tokenizer(kind):
    import torch

    from motionlm.tokenizer import KDisksTokenizer, StartState, VerletConfig, VerletTokenizer

    rng = np.random.default_rng(0)
    if kind == "kdisks":
        vocab = np.concatenate(
            [
                rng.uniform(0, 18, (64, 1)),
                rng.normal(0, 0.5, (64, 1)),
                rng.normal(0, 0.05, (64, 1)),
            ],
            1,
        )
        tok = KDisksTokenizer(torch.tensor(vocab, dtype=torch.float32))
    elif kind == "verlet":
        tok = VerletTokenizer(VerletConfig())
    else:
        tok = VerletTokenizer(VerletConfig.preset("motionlm"))
    dec = make_token_decoder(tok.to_dict(), _numpy_tensors(tok))
    xy0, h0, prev = _random_start(rng, (3, 5, 4))
    tokens = rng.integers(0, tok.vocab_size, (3, 5, 4, 16))
    if kind.startswith("verlet"):  # mostly "repeat the last delta", as real driving is
        tokens[rng.random(tokens.shape) < 0.6] = tok.centre_token
    cases = [tokens]
    if kind.startswith("verlet"):  # only "repeat the last delta": the walk never clamps
        cases.append(np.full_like(tokens, tok.centre_token))
    for toks in cases:
        st = StartState.from_numpy(xy0, h0, prev)
        want_xy, want_h = tok.decode(torch.from_numpy(toks), st)
        got_xy, got_h = dec.decode(toks, xy0, h0, prev)
        assert got_xy.shape == (3, 5, 4, 16, 2) and got_h.shape == (3, 5, 4, 16)
        assert np.abs(got_xy - want_xy.numpy()).max() <= 1e-4
        dh = np.angle(np.exp(1j * (got_h.astype(np.float64) - want_h.numpy())))
        assert np.abs(dh).max() <= 1e-4


def test_token_decoder_config_errors():
    with pytest.raises(ExportError, match=r"kind.*'wavelet' has no numpy decoder"):
        make_token_decoder({"kind": "wavelet"}, {})
    with pytest.raises(ExportError, match="no 'delta_centres'"):
        make_token_decoder(FAKE_TOKENIZER, {})
    with pytest.raises(ExportError, match=r"'delta_centres' has shape \(5,\)"):
        make_token_decoder(FAKE_TOKENIZER, {"delta_centres": np.zeros(5)})
    with pytest.raises(ExportError, match="vocab_size=10, its tensors give 9"):
        make_token_decoder(
            {**FAKE_TOKENIZER, "vocab_size": 10}, {"delta_centres": np.linspace(-2, 2, 21)}
        )
    with pytest.raises(ExportError, match=r"'vocab' must be \(V, 3\)"):
        make_token_decoder({"kind": "kdisks"}, {"vocab": np.zeros((4, 2))})
    with pytest.raises(ExportError, match="does not match the config's vocab_sha256"):
        make_token_decoder(
            {"kind": "kdisks", "vocab_sha256": "0" * 64}, {"vocab": np.zeros((4, 3))}
        )
    m = fake_model()
    z = np.zeros((2, 2), np.float32)
    with pytest.raises(InputSpecError, match=r"token ids must be in 0..8"):
        m.decode_tokens(np.full((2, T), 9), z, z[:, 0], z)
    with pytest.raises(InputSpecError, match=r"start_heading has shape \(2, 2\)"):
        m.decode_tokens(np.zeros((2, T), np.int64), z, z, z)


# ------------------------------------------------------------------ a real (tiny) model exported

TINY_FEATURES = FeatureConfig(
    num_modeled=3, num_context=5, num_polylines=4, future_tokens=5, history_steps=3
)
TINY_MODEL = {
    "d_model": 16,
    "num_heads": 2,
    "enc_layers": 0,
    "dec_layers": 2,
    "num_latents": 4,
    "max_agents": 4,
}


def _tiny_checkpoint(root: Path) -> Path:
    import torch

    from motionlm.checkpoint import save_pretrained
    from motionlm.model import ModelConfig, MotionLM
    from motionlm.tokenizer import build_tokenizer

    torch.manual_seed(0)
    tok = build_tokenizer({"kind": "verlet"})
    cfg = ModelConfig.for_features(TINY_FEATURES, tok.vocab_size, **TINY_MODEL)
    model = MotionLM(cfg)
    # Scaled-up matrices: greedy tokens vary with step, agent and scene, which the float
    # parity tests need. The int8 tests use a trained model instead (`trained`).
    with torch.no_grad():
        for p in model.parameters():
            if p.ndim >= 2:
                torch.nn.init.normal_(p, std=2.0 / p.shape[-1] ** 0.5)
    return save_pretrained(root / "ckpt", model, tok, TINY_FEATURES)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(pretrained, onnx dir, pt2 dir): one torch.export trace shared by both formats."""
    from motionlm.checkpoint import load_pretrained
    from motionlm.export import export_model, trace_graphs

    root = tmp_path_factory.mktemp("export")
    pre = load_pretrained(_tiny_checkpoint(root))
    traced = trace_graphs(pre.model, pre.features)
    onnx_dir = export_model(pre, root / "onnx", "onnx", traced=traced)
    pt2_dir = export_model(pre, root / "pt2", "pt2", traced=traced, check=False)
    return pre, onnx_dir, pt2_dir


@pytest.fixture(scope="module")
def runtimes(exported):
    from motionlm.export import load_pt2
    from motionlm.runtime import load_exported

    _, onnx_dir, pt2_dir = exported
    return {"onnx": load_exported(onnx_dir), "pt2": load_pt2(pt2_dir)}


@pytest.mark.parametrize("backend", ["onnx", "pt2"])
def test_encoder_and_decoder_step_match_eager(exported, runtimes, backend):
    from motionlm.export import decoder_parity, encoder_parity, example_batch, example_step

    pre = exported[0]
    rt = runtimes[backend]
    enc = lambda f: rt.run_graph("encoder", f)  # noqa: E731 (checked against the spec)
    dec = lambda f: rt.run_graph("decoder_step", f)  # noqa: E731
    for B, P, seed in ((1, 3, 0), (2, 4, 1), (5, 7, 2)):  # P >= 3: MIN_MAP_POINTS
        batch = example_batch(pre.features, pre.model_cfg, B, P, seed)
        assert encoder_parity(pre.model, enc, batch) <= 1e-4, (B, P)
    A = pre.model_cfg.num_modeled
    # Empty cache (S = 0), prefilled caches (S > 0), other agent counts (A = 1, 2, 4), one or
    # several rollouts per scene (R; the eager reference copies each scene's memory R times).
    cases = ((1, A, 0, 1), (2, A, 2 * A, 1), (4, 2, 8, 1), (3, 1, 5, 1), (2, 4, 0, 1))
    cases += ((2, A, 2 * A, 3), (1, 1, 0, 4), (3, 2, 8, 2), (1, A, 0, 16))
    for k, (B, a, S, R) in enumerate(cases):
        ex = example_step(pre.model, B, a, S, seed=k, rollouts=R)
        assert decoder_parity(pre.model, dec, ex) <= 1e-4, (B, a, S, R)


def test_cache_chain_through_the_runtime_matches_eager(exported, runtimes):
    """T steps feeding the runtime's own cache back == eager decode_step on its own cache."""
    import torch

    from motionlm.export import example_batch
    from motionlm.model import ModelInputs

    pre, rt = exported[0], runtimes["onnx"]
    batch = example_batch(pre.features, pre.model_cfg, 2, 4, seed=3)
    scene = rt.encode(batch)
    inputs = ModelInputs.from_batch(batch)
    with torch.no_grad():
        memory, memory_valid, agent_emb = pre.model.encode(inputs)
    np.testing.assert_allclose(scene["memory"], memory.numpy(), atol=1e-5)
    d = rt.decoding
    k = v = np.zeros((d.num_layers, 2, d.num_heads, 0, d.head_dim), np.float32)
    ek, ev = torch.from_numpy(k), torch.from_numpy(v)
    tokens = np.random.default_rng(0).integers(0, d.vocab_size, (2, d.num_modeled, d.future_tokens))
    prev = np.full((2, d.num_modeled), d.bos_token)
    valid = inputs.start_valid[:, : d.num_modeled]
    for t in range(d.future_tokens):
        out = rt.decode_step(prev, t, scene, k, v)
        with torch.no_grad():
            el, ek, ev = pre.model.decode_step(
                torch.from_numpy(prev), t, agent_emb, memory, memory_valid, ek, ev, valid
            )
        assert np.abs(out.logits - el.numpy()).max() <= 1e-4, t
        assert len(out.k) == d.num_layers
        assert all(x.shape[2] == (t + 1) * d.num_modeled for x in (*out.k, *out.v))
        for got, want in zip((*out.k, *out.v), (*ek, *ev)):
            assert np.abs(got - want.numpy()).max() <= 1e-4, t
        k, v = out.k, out.v
        prev = tokens[:, :, t]


@pytest.mark.parametrize("backend", ["onnx", "pt2"])
def test_greedy_decoding_gives_the_eager_tokens(exported, runtimes, backend):
    import torch

    from motionlm.export import example_batch
    from motionlm.rollout import predict

    pre = exported[0]
    batch = example_batch(pre.features, pre.model_cfg, 3, 4, seed=4)
    want = predict(pre.model, pre.tokenizer, batch, 2, torch.Generator().manual_seed(0), 0.0)
    got = runtimes[backend].predict(batch, num_rollouts=2, greedy=True)
    assert np.array_equal(got.tokens, np.asarray(want.tokens)), backend
    assert len(np.unique(got.tokens)) > 3  # not a degenerate constant sequence
    assert np.abs(got.xy - np.asarray(want.xy)).max() <= 1e-3
    # One Prediction class for both: the same modeled-agent mask too.
    assert type(got) is type(want)
    assert got.agent_valid.dtype == np.bool_
    assert np.array_equal(got.agent_valid, want.agent_valid)
    # Sampling: same seed -> same tokens on both backends; another seed -> other tokens.
    a = runtimes["onnx"].predict(batch, 4, seed=1, top_p=0.9).tokens
    b = runtimes["pt2"].predict(batch, 4, seed=1, top_p=0.9).tokens
    assert np.array_equal(a, b)
    assert not np.array_equal(a, runtimes["onnx"].predict(batch, 4, seed=2, top_p=0.9).tokens)


def test_export_json_describes_the_files_and_graphs(exported):
    import onnxruntime as ort

    _, onnx_dir, pt2_dir = exported
    spec = read_spec(onnx_dir)
    assert spec.backend == "onnx" and read_spec(pt2_dir).backend == "pt2"
    data = json.loads((onnx_dir / "export.json").read_text())
    assert set(data["files"]) == {
        "encoder.onnx",
        "decoder_step.onnx",
        "tokenizer/delta_centres.npy",
    }
    assert all(v <= 1e-4 for v in data["parity"].values())
    assert data["decoding"]["bos_token"] == data["model_config"]["vocab_size"]
    for name, g in spec.graphs.items():
        sess = ort.InferenceSession(str(onnx_dir / g.file), providers=["CPUExecutionProvider"])
        assert [i.name for i in sess.get_inputs()] == [t.name for t in g.inputs], name
        assert [o.name for o in sess.get_outputs()] == [t.name for t in g.outputs], name
        k = next(i for i in sess.get_inputs() if i.name in ("agent_feat", "k_cache_0"))
        assert isinstance(k.shape[0], str)  # a symbolic batch dim


def test_export_json_records_the_package_versions(exported):
    from importlib.metadata import version

    _, onnx_dir, pt2_dir = exported
    for d in (onnx_dir, pt2_dir):
        made = json.loads((d / "export.json").read_text())["created_with"]
        assert {"torch", "onnx", "onnxscript", "onnxruntime", "numpy"} <= set(made), made
        for name in ("onnx", "onnxscript", "onnxruntime", "numpy"):
            assert made[name] == version(name), (d.name, name)
        assert read_spec(d).created_with == made
    from motionlm.runtime import package_version

    assert package_version("no-such-package-motionlm") is None


def _copy_with_created_with(src: Path, dst: Path, **versions) -> Path:
    """A copy of an export whose export.json records other package versions (None: the key
    removed). export.json is not among the sha256-listed files, so nothing else changes."""
    import shutil

    shutil.copytree(src, dst)
    data = json.loads((dst / "export.json").read_text())
    for name, v in versions.items():
        if v is None:
            data["created_with"].pop(name, None)
        else:
            data["created_with"][name] = v
    (dst / "export.json").write_text(json.dumps(data))
    return dst


def _version_warnings(caplog) -> list:
    return [
        r
        for r in caplog.records
        if r.name == "motionlm.runtime.versions" and r.levelname == "WARNING"
    ]


def test_loading_an_export_made_with_other_versions_logs_one_warning(exported, tmp_path, caplog):
    import logging
    from importlib.metadata import version

    from motionlm.runtime import load_exported, version_mismatches

    _, onnx_dir, _ = exported
    caplog.set_level(logging.DEBUG, logger="motionlm.runtime.versions")
    load_exported(onnx_dir)  # made here: the same versions
    assert not _version_warnings(caplog)
    assert version_mismatches(read_spec(onnx_dir)) == {}

    caplog.clear()
    other = _copy_with_created_with(onnx_dir, tmp_path / "other", onnxruntime="1.0.0", numpy="1.9")
    m = load_exported(other)
    assert m.predict is not None
    (rec,) = _version_warnings(caplog)
    msg = rec.getMessage()
    assert "\n" not in msg
    assert "onnxruntime 1.0.0" in msg and f"onnxruntime {version('onnxruntime')}" in msg
    assert "numpy 1.9" in msg and f"numpy {version('numpy')}" in msg
    assert "onnx " not in msg  # onnx is the same version
    assert set(version_mismatches(read_spec(other))) == {"onnxruntime", "numpy"}

    caplog.clear()  # an export written before the versions were recorded: no warning
    old = _copy_with_created_with(
        onnx_dir, tmp_path / "old", onnx=None, onnxscript=None, onnxruntime=None, numpy=None
    )
    assert set(read_spec(old).created_with) == {"torch", "onnx_opset"}
    load_exported(old)
    assert not _version_warnings(caplog)
    assert any(r.levelname == "DEBUG" and "records no" in r.getMessage() for r in caplog.records)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(pretrained, dataset dir, traced graphs): a TINY_FEATURES model with its default
    initialisation, trained for 150 steps on toy scenes. Its next-token distributions are
    neither uniform (as at initialisation) nor one-hot, so quantisation error shows in their
    TV."""
    from motionlm.checkpoint import load_pretrained
    from motionlm.config import apply_overrides
    from motionlm.dataset import write_dataset
    from motionlm.export import trace_graphs
    from motionlm.train.loop import TrainConfig, train
    from tests.fixtures import toy_scenes

    root = tmp_path_factory.mktemp("trained")
    data = write_dataset(root / "data", toy_scenes(3, num_steps=120, seed=1))
    f = TINY_FEATURES
    cfg = apply_overrides(
        TrainConfig(),
        [
            *(f"model.{k}={v}" for k, v in TINY_MODEL.items()),
            *(f"features.{k}={getattr(f, k)}" for k in ("num_modeled", "num_context")),
            *(f"features.{k}={getattr(f, k)}" for k in ("num_polylines", "future_tokens")),
            f"features.history_steps={f.history_steps}",
            f"min_future_tokens={f.future_tokens}",
            "max_steps=150",
            "batch_size=16",
            "lr=0.01",
            "warmup_steps=10",
            "val_fraction=0.0",
            "eval_every=0",
            "save_every=0",
            "log_every=50",
            "num_workers=0",
            "num_threads=1",
            "progress=false",
        ],
    )
    train(cfg, data, root / "run")
    pre = load_pretrained(root / "run")
    return pre, data, trace_graphs(pre.model, pre.features)


@pytest.fixture(scope="module")
def trained_exports(trained, tmp_path_factory):
    """(int8 dir, float32 dir): ONNX exports of `trained`, both checked on its dataset."""
    from motionlm.export import export_model

    pre, data, traced = trained
    root = tmp_path_factory.mktemp("trained_exports")
    q = export_model(pre, root / "int8", "onnx", traced=traced, quantize="int8", check_data=data)
    f32 = export_model(pre, root / "f32", "onnx", traced=traced, check_data=data)
    return q, f32


def _step0_probs(pre, batch) -> np.ndarray:
    """(B, A, V) eager next-token distributions at step 0."""
    import torch

    from motionlm.model import ModelInputs

    inputs = ModelInputs.from_batch(batch)
    model = pre.model.eval()
    with torch.no_grad():
        memory, memory_valid, agent_emb = model.encode(inputs)
        B, A = agent_emb.shape[:2]
        k, v = model.decoder.empty_cache(B, torch.device("cpu"), torch.float32)
        bos = torch.full((B, A), model.bos_id)
        valid = inputs.start_valid[:, :A]
        logits, _, _ = model.decode_step(bos, 0, agent_emb, memory, memory_valid, k, v, valid)
    return torch.softmax(logits.double(), -1).numpy()


def test_int8_export_quantises_exactly_what_export_json_says(trained, trained_exports, tmp_path):
    """The written decoder step runs MatMulInteger for exactly the nodes export.json lists;
    the logits head, the embedding tables and the attention MatMuls stay float; the weights
    are int8 in [-64, 64] with one scale per output column; the encoder has no integer op."""
    import shutil

    import onnx
    from onnx import numpy_helper

    from motionlm.export import INT8_OP_TYPES, quantized_node_names

    pre = trained[0]
    q, f32 = trained_exports
    spec = read_spec(q)
    assert spec.quantization == "int8" and spec.raw["quantized_graphs"] == ["decoder_step"]
    det = spec.quantization_details
    assert det["op_types"] == list(INT8_OP_TYPES) == ["MatMul"]
    assert set(det["graphs"]) == {"decoder_step"} and set(det["float_graphs"]) == {"encoder"}
    rec = det["graphs"]["decoder_step"]
    listed, kept = set(rec["quantized_nodes"]), set(rec["float_nodes"])
    assert listed and not listed & kept
    assert all(isinstance(why, str) and why for why in rec["float_nodes"].values())

    # The float graph, independently: its MatMuls with a constant weight, of which the one
    # with a (D, V) weight is the logits head; its Gathers of a constant table.
    fg = onnx.load(str(f32 / "decoder_step.onnx")).graph
    fw = {i.name: i for i in fg.initializer}
    const_mm = {n.name: n for n in fg.node if n.op_type == "MatMul" and n.input[1] in fw}
    D, V = pre.model_cfg.d_model, pre.model_cfg.vocab_size
    (head,) = [k for k, n in const_mm.items() if tuple(fw[n.input[1]].dims) == (D, V)]
    tables = {n.name for n in fg.node if n.op_type == "Gather" and n.input[0] in fw}
    attention = {n.name for n in fg.node if n.op_type == "MatMul" and n.name not in const_mm}
    assert len(tables) == 2 and len(attention) == 4 * pre.model_cfg.dec_layers
    assert listed == set(const_mm) - {head}
    assert kept == {head} | tables | attention
    assert rec["node_modules"][head] == "model.decoder.head"
    assert {rec["node_modules"][t] for t in tables} == {
        "model.decoder.tok_emb",
        "model.decoder.time_emb",
    }

    # The written int8 graph.
    qg = onnx.load(str(q / "decoder_step.onnx")).graph
    qw = {i.name: numpy_helper.to_array(i) for i in qg.initializer}
    ops = {n.name: n.op_type for n in qg.node}
    mmi = [n for n in qg.node if n.op_type == "MatMulInteger"]
    assert (
        {n.name.removesuffix("_quant") for n in mmi}
        == listed
        == quantized_node_names(onnx.load(str(q / "decoder_step.onnx")))
    )
    for n in mmi:
        w = qw[n.input[1]]
        src = numpy_helper.to_array(fw[const_mm[n.name.removesuffix("_quant")].input[1]])
        assert w.dtype == np.int8 and w.shape == src.shape, n.name
        assert -64 <= w.min() and w.max() <= 64 and w.max() > 32, n.name  # 7-bit, used
        assert qw[n.input[3]].shape == (src.shape[1],) and not qw[n.input[3]].any()  # sym.
    dq = {n.output[0] for n in qg.node if n.op_type == "DynamicQuantizeLinear"}
    assert all(
        n.op_type == "MatMulInteger" for n in qg.node if set(n.input) & dq
    )  # activations are quantised only for MatMulInteger
    assert all(ops.get(k) in ("MatMul", "Gather") for k in kept), kept
    for k in kept & (set(const_mm) | tables):  # their weights stay float32 initializers
        node = next(n for n in qg.node if n.name == k)
        weight = node.input[1] if node.op_type == "MatMul" else node.input[0]
        assert qw[weight].dtype == np.float32, k
    assert not {"QuantizeLinear", "DequantizeLinear"} & set(ops.values())
    assert not any(t.startswith("QLinear") for t in ops.values())
    enc_ops = {n.op_type for n in onnx.load(str(q / "encoder.onnx")).graph.node}
    assert not enc_ops & {"MatMulInteger", "DynamicQuantizeMatMul", "DynamicQuantizeLinear"}

    # Exports without the key (written before it existed) still load; it needs a quantisation.
    q = shutil.copytree(q, tmp_path / "int8")
    data = json.loads((q / "export.json").read_text())
    (q / "export.json").write_text(
        json.dumps({k: v for k, v in data.items() if k != "quantization_details"})
    )
    assert read_spec(q).quantization == "int8" and read_spec(q).quantization_details is None
    (q / "export.json").write_text(json.dumps({**data, "quantization": None}))
    with pytest.raises(ExportError, match="'quantization_details' without a 'quantization'"):
        read_spec(q)


def test_int8_export_is_checked_by_distribution_and_runs(trained, trained_exports, tmp_path):
    """On a briefly trained model (not near one-hot, not uniform) the int8 export stays within
    the mean-TV bound on random inputs and logged windows, and its TV is well above a float
    export's (something was quantised)."""
    import shutil

    from motionlm.dataset import DatasetError
    from motionlm.export import (
        QUANTIZED_MAX_MEAN_TV,
        example_batch,
        export_model,
    )
    from motionlm.runtime import load_exported

    pre, data, traced = trained
    p = _step0_probs(pre, example_batch(pre.features, pre.model_cfg, 4, 5, 3))
    assert 0.1 < p.max(-1).mean() < 0.8, p.max(-1).mean()  # neither uniform nor one-hot
    q, f32 = trained_exports
    par = json.loads((q / "export.json").read_text())["parity"]
    par32 = json.loads((f32 / "export.json").read_text())["parity"]
    assert par32["data_rollout_max_tv"] <= 1e-4 and par32["data_rollout_argmax_agreement"] == 1.0
    assert read_spec(f32).quantization is None and read_spec(f32).quantization_details is None
    # Within the bound, and well above float32 noise: int8 did change the distributions.
    assert 1e-4 < par["rollout_mean_tv"] <= QUANTIZED_MAX_MEAN_TV, par
    assert 1e-4 < par["data_rollout_mean_tv"] <= QUANTIZED_MAX_MEAN_TV, par
    assert par["data_rollout_mean_tv"] > 100 * par32["data_rollout_mean_tv"], (par, par32)
    assert par["rollout_argmax_agreement"] >= 0.9 and par["data_rollout_argmax_agreement"] >= 0.9
    assert par["data_windows"] >= 3, par
    assert par["token_decode_max_abs_diff"] <= 1e-4
    with pytest.raises(DatasetError, match="nope"):
        export_model(pre, tmp_path / "f32b", "onnx", traced=traced, check_data=tmp_path / "nope")
    assert not (tmp_path / "f32b").exists()
    m = load_exported(q)
    assert "quantization='int8'" in repr(m)
    # Greedy decoding through the runtime mostly agrees with the float32 export.
    batch = example_batch(pre.features, pre.model_cfg, 3, 4, seed=4)
    a = load_exported(f32).predict(batch, num_rollouts=1, greedy=True).tokens
    b = m.predict(batch, num_rollouts=1, greedy=True).tokens
    assert a.shape == b.shape and (a == b).mean() >= 0.8
    with pytest.raises(ExportError, match="needs --format onnx"):
        export_model(pre, tmp_path / "p", "pt2", quantize="int8")
    with pytest.raises(ExportError, match="'int4' is not one of"):
        export_model(pre, tmp_path / "p", "onnx", quantize="int4")
    assert not (tmp_path / "p").exists()
    q = shutil.copytree(q, tmp_path / "int8")
    data = json.loads((q / "export.json").read_text())
    (q / "export.json").write_text(json.dumps({**data, "quantization": "int4"}))
    with pytest.raises(ExportError, match=r"key 'quantization' is 'int4'"):
        read_spec(q)
    (q / "export.json").write_text(json.dumps({**data, "backend": "pt2"}))
    with pytest.raises(ExportError, match=r"quantization 'int8' needs backend 'onnx'"):
        read_spec(q)


def test_joint_futures_and_plan_fn_in_the_world_frame(exported, runtimes):
    from motionlm.features import from_frame, make_window, stack_windows
    from motionlm.runtime import plan_fn_for
    from tests.fixtures import straight_scene

    scene = straight_scene(A=4, T=60)
    rt = runtimes["onnx"]
    modes = rt.joint_futures(scene, t0=20, centre=1, num_rollouts=1, greedy=True)
    w = make_window(scene, 20, 1, TINY_FEATURES)
    one = rt.predict(stack_windows([w]), 1, greedy=True)
    assert modes.xy.shape == (6, TINY_FEATURES.num_modeled, TINY_FEATURES.future_tokens, 2)
    assert modes.prob[0] == 1.0 and modes.prob[1:].sum() == 0
    np.testing.assert_allclose(modes.xy[0], from_frame(one.xy[0, 0], w.origin), atol=1e-3)
    modes = rt.joint_futures(scene, 20, 1, num_rollouts=16, num_modes=3, seed=0)
    assert abs(modes.prob.sum() - 1.0) < 1e-6 and modes.xy.shape[0] == 3
    plan = plan_fn_for(rt, num_rollouts=5, seed=3)
    xy, tokens = plan(stack_windows([w]))
    assert xy.shape == (5, 3, 5, 2) and tokens.shape == (5, 3, 5)
    xy2, _ = plan_fn_for(rt, num_rollouts=5, seed=3)(stack_windows([w]))
    np.testing.assert_array_equal(xy, xy2)


def test_bad_inputs_and_dirs_on_a_real_export(exported, runtimes, tmp_path):
    import shutil

    from motionlm.export import example_batch, export_model, load_pt2
    from motionlm.runtime import load_exported

    pre, onnx_dir, pt2_dir = exported
    rt = runtimes["onnx"]
    batch = example_batch(pre.features, pre.model_cfg, 2, 4)
    bad = {**batch, "agent_feat": batch["agent_feat"][:, :, :, :6]}
    with pytest.raises(InputSpecError, match=r"'agent_feat'.*axis 3 must be 13"):
        rt.predict(bad)
    bad = {**batch, "agent_feat": batch["agent_feat"][:, :4]}  # N = 4, the export has N = 5
    with pytest.raises(InputSpecError, match=r"'agent_feat'.*axis 1 must be 5"):
        rt.predict(bad)
    bad = {**batch, "map_feat": batch["map_feat"][:1]}
    with pytest.raises(InputSpecError, match=r"'map_feat'.*axis 0 \(B\) is 1 but B is 2"):
        rt.predict(bad)
    bad = {**batch, "map_valid": batch["map_valid"].astype(np.float32)}
    with pytest.raises(InputSpecError, match=r"'map_valid' has dtype float32, expected bool"):
        rt.predict(bad)
    with pytest.raises(ExportError, match="backend is 'pt2'"):
        load_exported(pt2_dir)
    with pytest.raises(ExportError, match="backend is 'onnx'"):
        load_pt2(onnx_dir)
    copy = tmp_path / "copy"
    shutil.copytree(onnx_dir, copy)
    with open(copy / "decoder_step.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(ExportError, match=r"decoder_step.onnx: sha256 does not match"):
        load_exported(copy)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("mine")
    with pytest.raises(ExportError, match="not a motionlm export; refusing to overwrite"):
        export_model(pre, tmp_path / "junk", "onnx")
    with pytest.raises(ExportError, match=r"--format 'tflite'"):
        export_model(pre, tmp_path / "x", "tflite")


def test_cli_reports_a_missing_checkpoint(tmp_path, capsys):
    from motionlm.cli import main

    rc = main(["export", "--model", str(tmp_path / "nope"), "--out", str(tmp_path / "out")])
    assert rc == 2
    assert "nope" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_cli_export_then_runtime_matches_eager(exported, tmp_path, capsys):
    import torch

    from motionlm.cli import main
    from motionlm.export import example_batch
    from motionlm.rollout import predict
    from motionlm.runtime import load_exported

    pre = exported[0]
    out = tmp_path / "cli-onnx"
    assert main(["export", "--model", str(pre.path), "--format", "onnx", "--out", str(out)]) == 0
    assert "encoder_max_abs_diff" in capsys.readouterr().out
    batch = example_batch(pre.features, pre.model_cfg, 2, 4, seed=9)
    want = predict(pre.model, pre.tokenizer, batch, 1, torch.Generator().manual_seed(0), 0.0)
    got = load_exported(out).predict(batch, 1, greedy=True)
    assert np.array_equal(got.tokens, np.asarray(want.tokens))


@pytest.mark.slow
def test_closed_loop_metrics_match_eager_with_greedy_decoding(exported):
    from motionlm.agent.policy import load_policy
    from motionlm.eval.closed_loop import run_episode

    pre, onnx_dir, _ = exported
    runs = {}
    for name, spec in (("eager", pre.path), ("onnx", onnx_dir)):
        policy = load_policy(spec, plan_choice="greedy", seed=0)
        runs[name] = [run_episode(policy, "highway-v0", seed=s, max_steps=25) for s in (7, 8)]
    timing = {"policy", "wall_s", "policy_s", "policy_ms_per_replan"}
    for (row_e, ep_e), (row_o, ep_o) in zip(runs["eager"], runs["onnx"]):
        assert row_e["steps"] == row_o["steps"] == 25
        assert {k: v for k, v in row_e.items() if k not in timing} == {
            k: v for k, v in row_o.items() if k not in timing
        }
        np.testing.assert_allclose(ep_e.controls, ep_o.controls, atol=1e-4)
        np.testing.assert_allclose(ep_e.scene.tracks.xy, ep_o.scene.tracks.xy, atol=1e-3)


def test_decoder_step_reads_per_layer_tensors_without_splitting_them(exported):
    """format_version 2: one cache / cross K/V tensor per layer, consumed directly (a stacked
    (layers, ...) input would be split, i.e. copied, every step)."""
    import onnx

    from motionlm.runtime import cross_names

    _, onnx_dir, _ = exported
    n = read_spec(onnx_dir).decoding.num_layers
    m = onnx.load(str(onnx_dir / "decoder_step.onnx"))
    per_layer = set(cache_names(n)) | set(cross_names(n))
    assert per_layer <= {i.name for i in m.graph.input}
    assert set(new_cache_names(n)) <= {o.name for o in m.graph.output}
    for node in m.graph.node:
        if node.op_type in ("Split", "Slice", "Gather"):
            assert not set(node.input) & per_layer, (node.op_type, list(node.input))
