"""MotionLM model: causality, KV cache, masking, sampling, errors, a tiny overfit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from motionlm.config import ConfigError
from motionlm.features import AGENT_FEATURES, MAP_FEATURES
from motionlm.model import (
    AttnMask,
    ModelConfig,
    ModelInputError,
    ModelInputs,
    MotionLM,
    filter_logits,
    masked_sdpa,
    sample_logits,
)

V, A, T, H = 11, 3, 5, 4


def tiny_cfg(**kw) -> ModelConfig:
    base = dict(
        vocab_size=V,
        num_modeled=A,
        future_tokens=T,
        history_len=H,
        d_model=32,
        num_heads=2,
        enc_layers=1,
        dec_layers=2,
        ffn_mult=2,
        num_latents=8,
        max_agents=4,
    )
    base.update(kw)
    return ModelConfig.preset("default", **base)


def make_batch(seed: int = 0, B: int = 2, N: int = 5, M: int = 4, P: int = 6) -> dict:
    g = np.random.default_rng(seed)
    agent_valid = g.random((B, N, H)) > 0.2
    agent_valid[:, :, -1] = True
    return dict(
        agent_feat=g.normal(size=(B, N, H, AGENT_FEATURES)).astype(np.float32),
        agent_valid=agent_valid,
        map_feat=g.normal(size=(B, M, P, MAP_FEATURES)).astype(np.float32),
        map_valid=g.random((B, M, P)) > 0.3,
        start_xy=g.normal(size=(B, N, 2)).astype(np.float32),
        start_heading=g.normal(size=(B, N)).astype(np.float32),
        start_valid=np.ones((B, N), bool),
    )


def make_model(seed: int = 0, **kw) -> MotionLM:
    torch.manual_seed(seed)
    return MotionLM(tiny_cfg(**kw)).eval()


def rand_tokens(seed: int, B: int = 2) -> torch.Tensor:
    return torch.randint(0, V, (B, A, T), generator=torch.Generator().manual_seed(seed))


def all_valid(B: int = 2) -> torch.Tensor:
    return torch.ones(B, A, T, dtype=torch.bool)


def logits_of(model, batch, tokens, valid=None):
    inputs = ModelInputs.from_batch(batch)
    with torch.no_grad():
        logits, _ = model(inputs, tokens, all_valid(tokens.shape[0]) if valid is None else valid)
    return logits


# ---- config -----------------------------------------------------------------------------


def test_presets_sizes_and_strictness():
    assert 0.5e6 < MotionLM(ModelConfig.preset("default")).num_parameters() < 3e6
    assert 8e6 < MotionLM(ModelConfig.preset("paper")).num_parameters() < 11e6
    with pytest.raises(ConfigError, match="d_modle"):
        ModelConfig.preset("default", d_modle=64)
    with pytest.raises(ValueError, match="divisible"):
        ModelConfig.preset("default", d_model=30, num_heads=4)
    with pytest.raises(ValueError, match="unknown model preset"):
        ModelConfig.preset("huge")
    with pytest.raises(ValueError, match="vocab_size"):
        tiny_cfg().check_vocab(V + 1)


# ---- causality --------------------------------------------------------------------------


@pytest.mark.parametrize("t", [0, 2, T - 1])
def test_joint_staircase_causality(t):
    model, batch = make_model(), make_batch()
    tok = rand_tokens(1)
    base = logits_of(model, batch, tok)
    changed = tok.clone()
    changed[:, 1, t] = (changed[:, 1, t] + 3) % V  # agent 1's token at step t
    out = logits_of(model, batch, changed)
    # No logit of any agent at steps <= t moves (agents independent within a step).
    assert torch.equal(out[:, :, : t + 1], base[:, :, : t + 1])
    if t < T - 1:
        # ... and every agent, the others included, sees it at step t + 1 (joint model).
        diff = (out[:, :, t + 1] - base[:, :, t + 1]).abs().amax(dim=(0, 2))
        assert bool((diff > 1e-6).all()), diff


def test_marginal_mode_has_no_cross_agent_attention():
    model, batch = make_model(marginal=True), make_batch()
    tok = rand_tokens(2)
    base = logits_of(model, batch, tok)
    changed = tok.clone()
    changed[:, 0] = (changed[:, 0] + 5) % V  # every token of agent 0
    out = logits_of(model, batch, changed)
    assert torch.equal(out[:, 1:], base[:, 1:])
    assert (out[:, 0, 1:] - base[:, 0, 1:]).abs().max() > 1e-6
    assert torch.equal(out[:, 0, 0], base[:, 0, 0])


# ---- KV cache ---------------------------------------------------------------------------


def test_explicit_attention_equals_sdpa_including_fully_masked_rows():
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(3, 2, 5, 8, generator=g) for _ in range(3))
    k, v = torch.randn(3, 2, 7, 8, generator=g), torch.randn(3, 2, 7, 8, generator=g)
    mask = torch.rand(3, 1, 5, 7, generator=g) < 0.5
    mask[0, 0, 2] = False  # a row with no valid key: output zero on both paths
    for m in (AttnMask.build(mask), AttnMask.build(mask).with_bias(), AttnMask.dense()):
        want = masked_sdpa(q, k, v, m)
        got = masked_sdpa(q, k, v, m, explicit=True)
        torch.testing.assert_close(got, want, atol=1e-6, rtol=0)
    assert masked_sdpa(q, k, v, AttnMask.build(mask), explicit=True)[0, :, 2].abs().max() == 0
    with pytest.raises(ValueError, match="no dropout"):
        masked_sdpa(q, k, v, AttnMask.dense(), 0.1, explicit=True)


@pytest.mark.parametrize("marginal", [False, True])
def test_explicit_decoder_run_equals_the_training_path(marginal):
    model, batch = make_model(marginal=marginal), make_batch()
    inputs = ModelInputs.from_batch(batch)
    with torch.no_grad():
        memory, memory_valid, agent_emb = model.encode(inputs)
        ck, cv = model.decoder.cross_kv(memory)
        k, v = model.decoder.empty_cache(2, memory.device, memory.dtype)
        prev = torch.full((2, A, 1), model.bos_id, dtype=torch.long)
        valid = inputs.start_valid[:, :A].clone()
        valid[1, 2] = False
        for t in range(3):
            args = (prev, torch.tensor(t), agent_emb, valid, None, ck, cv, memory_valid, k, v)
            want, wk, wv = model.decoder.run(*args)
            got, gk, gv = model.decoder.run(*args, explicit=True)
            torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
            for a, b in zip((*gk, *gv), (*wk, *wv)):
                torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
            k, v = torch.stack(wk), torch.stack(wv)
            prev = want.argmax(-1)


@pytest.mark.parametrize("marginal", [False, True])
def test_decode_step_with_cache_equals_full_forward(marginal):
    model, batch = make_model(marginal=marginal), make_batch()
    tok = rand_tokens(3)
    full = logits_of(model, batch, tok)  # (B, A, T, V)
    inputs = ModelInputs.from_batch(batch)
    with torch.no_grad():
        memory, memory_valid, agent_emb = model.encode(inputs)
        k, v = model.decoder.empty_cache(2, memory.device, memory.dtype)
        prev = torch.full((2, A), model.bos_id, dtype=torch.long)
        for t in range(T):
            logits, k, v = model.decode_step(prev, t, agent_emb, memory, memory_valid, k, v)
            assert k.shape == (2, 2, 2, (t + 1) * A, 16)
            torch.testing.assert_close(logits, full[:, :, t], atol=1e-5, rtol=0)
            prev = tok[:, :, t]


def test_cached_and_uncached_sampling_agree_and_are_deterministic():
    model = make_model()
    inputs = ModelInputs.from_batch(make_batch())

    def draw(seed, **kw):
        return model.sample(inputs, 6, torch.Generator().manual_seed(seed), **kw)

    cached = draw(7)
    assert cached.shape == (2, 6, A, T) and cached.dtype == torch.long
    assert torch.equal(cached, draw(7, use_cache=False))
    assert torch.equal(cached, draw(7))
    assert not torch.equal(cached, draw(8))
    assert int(cached.min()) >= 0 and int(cached.max()) < V
    # Rollouts of one scene differ from each other (they are samples, not copies).
    assert len({tuple(r.flatten().tolist()) for r in cached[0]}) > 1
    # With a padded agent the sampler takes the masked path; still identical.
    batch = make_batch()
    batch["start_valid"][:, 1] = False
    inputs = ModelInputs.from_batch(batch)
    assert torch.equal(draw(3, top_p=0.9), draw(3, top_p=0.9, use_cache=False))


def test_greedy_equals_top1_and_is_identical_across_rollouts():
    model = make_model()
    inputs = ModelInputs.from_batch(make_batch())
    greedy = model.sample(inputs, 3, torch.Generator().manual_seed(0), temperature=0.0)
    top1 = model.sample(inputs, 3, torch.Generator().manual_seed(5), top_k=1)
    assert torch.equal(greedy, top1)
    assert torch.equal(greedy[:, 0], greedy[:, 2])


# ---- masking ----------------------------------------------------------------------------


def test_masked_agents_and_polylines_do_not_change_outputs():
    model, batch = make_model(), make_batch()
    batch["agent_valid"][:, 4] = False  # a context agent that is absent
    batch["map_valid"][:, 2] = False  # an absent polyline
    tok = rand_tokens(4)
    base = logits_of(model, batch, tok)
    g = np.random.default_rng(9)
    noisy = {k: v.copy() for k, v in batch.items()}
    for feat, valid in (("agent_feat", "agent_valid"), ("map_feat", "map_valid")):
        noise = g.normal(scale=50.0, size=noisy[feat].shape).astype(np.float32)
        noisy[feat] = np.where(noisy[valid][..., None], noisy[feat], noise)
    assert not np.array_equal(noisy["agent_feat"], batch["agent_feat"])
    out = logits_of(model, noisy, tok)
    torch.testing.assert_close(out, base, atol=1e-5, rtol=0)
    # Control: changing a valid feature does change the logits.
    noisy["agent_feat"][:, 0, -1, 0] += 5.0
    assert (logits_of(model, noisy, tok) - base).abs().max() > 1e-4


def test_padded_modeled_agent_does_not_influence_others():
    model, batch = make_model(), make_batch()
    batch["start_valid"][:, 2] = False
    batch["agent_valid"][:, 2] = False
    tok = rand_tokens(5)
    valid = all_valid()
    valid[:, 2] = False
    base = logits_of(model, batch, tok, valid)
    changed = tok.clone()
    changed[:, 2] = (changed[:, 2] + 4) % V
    batch["start_xy"][:, 2] += 30.0
    out = logits_of(model, batch, changed, valid)
    torch.testing.assert_close(out[:, :2], base[:, :2], atol=1e-5, rtol=0)


def test_fully_masked_scene_is_finite():
    model, batch = make_model(), make_batch()
    for k in ("agent_valid", "map_valid", "start_valid"):
        batch[k][:] = False
    inputs = ModelInputs.from_batch(batch)
    logits, loss = model(inputs, rand_tokens(6), torch.zeros(2, A, T, dtype=torch.bool))
    assert torch.isfinite(logits).all() and torch.isfinite(loss) and float(loss.detach()) == 0.0
    assert torch.isfinite(model.sample(inputs, 2, torch.Generator().manual_seed(0))).all()


# ---- loss -------------------------------------------------------------------------------


def test_loss_is_masked_mean_and_weighted_per_agent():
    model, batch = make_model(), make_batch()
    inputs = ModelInputs.from_batch(batch)
    tok = rand_tokens(7)
    valid = all_valid()
    valid[:, :, 3:] = False
    with torch.no_grad():
        logits, loss = model(inputs, tok, valid)
        ce = torch.nn.functional.cross_entropy(
            logits.reshape(-1, V), tok.reshape(-1), reduction="none"
        ).reshape(2, A, T)
        assert float(loss) == pytest.approx(float(ce[valid].mean()), rel=1e-5)
        w = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
        _, loss_w = model(inputs, tok, valid, loss_weight=w)
        assert float(loss_w) == pytest.approx(float(ce[:, 0][valid[:, 0]].mean()), rel=1e-5)
        _, loss_ls = model(inputs, tok, valid, label_smoothing=0.1)
        assert float(loss_ls) != pytest.approx(float(loss), rel=1e-4)


# ---- errors -----------------------------------------------------------------------------


def test_bad_inputs_raise_clear_errors():
    model, batch = make_model(), make_batch()
    tok, valid = rand_tokens(0), all_valid()
    with pytest.raises(ModelInputError, match="map_valid"):
        ModelInputs.from_batch({**batch, "map_valid": batch["map_valid"][:, :, :3]})
    with pytest.raises(ModelInputError, match="no key 'start_xy'"):
        ModelInputs.from_batch({k: v for k, v in batch.items() if k != "start_xy"})
    few = make_batch(N=2)
    with pytest.raises(ModelInputError, match="fewer than num_modeled"):
        model(ModelInputs.from_batch(few), tok, valid)
    wide = {**batch, "agent_feat": np.zeros((2, 5, H, AGENT_FEATURES + 1), np.float32)}
    with pytest.raises(ModelInputError, match="agent_feat width"):
        model(ModelInputs.from_batch(wide), tok, valid)
    inputs = ModelInputs.from_batch(batch)
    bad = tok.clone()
    bad[0, 0, 0] = V
    with pytest.raises(ModelInputError, match="vocab_size"):
        model(inputs, bad, valid)
    bad_valid = valid.clone()
    bad_valid[0, 0, 0] = False  # an invalid out-of-range id is fine (masked)
    model(inputs, bad, bad_valid)
    with pytest.raises(ModelInputError, match="token_valid shape"):
        model(inputs, tok, valid[:, :, :2])
    with pytest.raises(ModelInputError, match="tokens must be"):
        model(inputs, tok[:, :2], valid[:, :2])
    with pytest.raises(ModelInputError, match="top_p"):
        model.sample(inputs, 2, torch.Generator(), top_p=0.0)


# ---- top-k / top-p ----------------------------------------------------------------------


def test_filter_logits_top_k_and_nucleus():
    probs = torch.tensor([[0.5, 0.25, 0.15, 0.06, 0.04]])
    logits = probs.log()
    keep_k = torch.isfinite(filter_logits(logits, top_k=2))
    assert keep_k.tolist() == [[True, True, False, False, False]]
    keep_p = torch.isfinite(filter_logits(logits, top_p=0.8))  # 0.5 + 0.25 < 0.8 -> 3 tokens
    assert keep_p.tolist() == [[True, True, True, False, False]]
    keep_p = torch.isfinite(filter_logits(logits, top_p=0.1))  # the top token always kept
    assert keep_p.tolist() == [[True, False, False, False, False]]


def test_nucleus_wider_than_the_topk_candidates_falls_back_to_a_full_sort():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(3, 200, generator=g) * 0.01  # nearly flat: ~180 tokens in the nucleus
    keep = torch.isfinite(filter_logits(logits, top_p=0.9))
    probs = torch.softmax(logits, -1)
    for row in range(3):
        p_sorted, order = torch.sort(probs[row], descending=True)
        n = int((torch.cumsum(p_sorted, 0) - p_sorted < 0.9).sum())
        assert n > 64 and int(keep[row].sum()) == n
        assert bool(keep[row, order[:n]].all())


def test_default_vocab_matches_the_default_tokenizer():
    from motionlm.tokenizer import build_tokenizer

    ModelConfig.preset("default").check_vocab(build_tokenizer({"kind": "verlet"}).vocab_size)


def test_sampled_tokens_stay_inside_the_nucleus_and_follow_probabilities():
    probs = torch.tensor([0.05, 0.5, 0.04, 0.3, 0.11])
    logits = probs.log().expand(20000, 5)
    g = torch.Generator().manual_seed(0)
    draws = sample_logits(logits, g, top_p=0.85)  # nucleus = {1, 3, 4}
    counts = torch.bincount(draws, minlength=5).float() / len(draws)
    assert counts[0] == 0 and counts[2] == 0
    torch.testing.assert_close(
        counts[[1, 3, 4]], torch.tensor([0.5, 0.3, 0.11]) / 0.91, atol=0.015, rtol=0
    )
    draws_k = sample_logits(logits, g, top_k=2)
    assert set(draws_k.unique().tolist()) == {1, 3}
    model = make_model()
    inputs = ModelInputs.from_batch(make_batch())
    for top_k in (1, 3):
        out = model.sample(inputs, 8, torch.Generator().manual_seed(1), top_k=top_k)
        with torch.no_grad():
            full = logits_of(model, make_batch(), out[:, 0])  # teacher-force rollout 0
        allowed = torch.topk(full, top_k, dim=-1).indices  # (B, A, T, k)
        assert bool((allowed == out[:, 0, ..., None]).any(-1).all())


# ---- learning ---------------------------------------------------------------------------


def test_tiny_model_overfits_synthetic_tokens():
    torch.manual_seed(0)
    model = MotionLM(tiny_cfg())
    batch = make_batch(seed=3, B=4)
    inputs = ModelInputs.from_batch(batch)
    # Each agent's tokens follow its own simple rule: tokens depend on the agent and step.
    steps = torch.arange(T)
    tok = ((torch.arange(4)[:, None, None] * 3 + torch.arange(A)[None, :, None] + steps) % V).long()
    valid = all_valid(4)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(80):
        _, loss = model(inputs, tok, valid)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[0] > 2.0
    assert losses[-1] < 0.2 * losses[0], losses[::10]
    model.eval()
    with torch.no_grad():
        logits, _ = model(inputs, tok, valid)
    assert float((logits.argmax(-1) == tok).float().mean()) > 0.95


# ---- rollout.predict --------------------------------------------------------------------


def test_predict_decodes_sampled_tokens_from_each_agents_start():
    from motionlm.rollout import predict
    from motionlm.tokenizer import StartState, build_tokenizer

    tokenizer = build_tokenizer({"kind": "verlet"})
    model = make_model(vocab_size=tokenizer.vocab_size)
    batch = make_batch()
    g = np.random.default_rng(4)
    batch["start_xy"] = g.normal(scale=20.0, size=(2, 5, 2)).astype(np.float32)
    batch["prev_xy"] = batch["start_xy"] - np.array([10.0, 0.0], np.float32)  # 20 m/s along x
    batch["start_heading"] = np.zeros((2, 5), np.float32)
    batch["start_valid"][:, 1] = False
    pred = predict(model, tokenizer, batch, 4, torch.Generator().manual_seed(3), top_p=0.9)
    assert pred.tokens.shape == (2, 4, A, T) and pred.xy.shape == (2, 4, A, T, 2)
    assert pred.heading.shape == (2, 4, A, T) and pred.xy.dtype == np.float32
    assert pred.agent_valid.tolist() == [[True, False, True]] * 2
    again = model.sample(
        ModelInputs.from_batch(batch), 4, torch.Generator().manual_seed(3), top_p=0.9
    )
    np.testing.assert_array_equal(pred.tokens, again.numpy())
    r = lambda a: torch.as_tensor(a[:, :A])[:, None].expand(2, 4, *a[:, :A].shape[1:])  # noqa: E731
    start = StartState(
        xy=r(batch["start_xy"]), heading=r(batch["start_heading"]), prev_xy=r(batch["prev_xy"])
    )
    xy, _ = tokenizer.decode(torch.as_tensor(pred.tokens), start)
    np.testing.assert_allclose(pred.xy, xy.numpy(), atol=1e-5)
    # The first waypoint is one token step (at most ~10 m plus one token's change) from the start.
    step = np.linalg.norm(pred.xy[:, :, :, 0] - batch["start_xy"][:, None, :A], axis=-1)
    assert float(step.max()) < 25.0
    tokens, xy2, _ = pred
    assert tokens is pred.tokens and xy2 is pred.xy
    with pytest.raises(ModelInputError, match="vocab_size"):
        predict(make_model(), tokenizer, batch, 2, torch.Generator())


# ---- neighbour features -------------------------------------------------------------------


def _rotate_scene(batch: dict, angle: float) -> dict:
    """Every agent's position, heading and velocity rotated by `angle` about the origin."""
    c, s = np.cos(angle), np.sin(angle)
    out = {k: v.copy() for k, v in batch.items()}
    f = out["agent_feat"]
    for i, j in ((0, 1), (2, 3), (4, 5)):  # (x, y), (cos h, sin h), (vx, vy)
        x, y = f[..., i].copy(), f[..., j].copy()
        f[..., i], f[..., j] = c * x - s * y, s * x + c * y
    return out


def _unit_headings(batch: dict) -> dict:
    f = batch["agent_feat"]
    h = np.arctan2(f[..., 3], f[..., 2])
    f[..., 2], f[..., 3] = np.cos(h), np.sin(h)
    return batch


def test_neighbour_features_are_relative_to_each_agent():
    """The neighbour MLP sees other agents in each modeled agent's own frame: rotating the
    whole scene leaves it unchanged; moving the car ahead of agent 0 changes agent 0's term."""
    model = make_model(neighbour_mlp=True)
    batch = _unit_headings(make_batch(3))
    enc = model.encoder
    with torch.no_grad():
        base = enc._neighbours(ModelInputs.from_batch(batch))
        rot = enc._neighbours(ModelInputs.from_batch(_rotate_scene(batch, 0.7)))
        alone = {k: v.copy() for k, v in batch.items()}
        alone["start_valid"][:, A:4] = False  # agent 4 is the only context agent
        one = enc._neighbours(ModelInputs.from_batch(alone))
        alone["agent_feat"][:, 4, -1, 0] += 3.0  # 3 m further along x
        shifted = enc._neighbours(ModelInputs.from_batch(alone))
    assert base.shape == (2, A, 32)
    torch.testing.assert_close(rot, base, atol=1e-5, rtol=0)
    assert (shifted - one).abs().max() > 0.01 * one.abs().max()


def test_neighbour_features_ignore_absent_agents():
    model = make_model(neighbour_mlp=True)
    batch = _unit_headings(make_batch(4))
    batch["start_valid"][:, 4] = False
    noisy = {k: v.copy() for k, v in batch.items()}
    noisy["agent_feat"][:, 4] += 100.0
    with torch.no_grad():
        a = model.encoder._neighbours(ModelInputs.from_batch(batch))
        b = model.encoder._neighbours(ModelInputs.from_batch(noisy))
    torch.testing.assert_close(a, b, atol=0, rtol=0)


def _lead_scene() -> dict:
    """One scene, headings 0, speeds along x: agent 0 at the origin at 25 m/s; agent 3 20 m
    ahead, 0.5 m left, at 20 m/s (its lead); agent 4 10 m ahead in the next lane (4 m left);
    agent 1 30 m behind agent 0 in its lane (its own lead is agent 0); agent 2 alone in a
    third lane. Every car is 5 m long, 2 m wide."""
    batch = make_batch(5, B=1)
    xy = np.array([[0, 0], [-30, 0], [0, -8], [20, 0.5], [10, 4]], np.float32)
    vx = np.array([25, 27, 25, 20, 25], np.float32)
    f = np.zeros_like(batch["agent_feat"])
    f[0, :, :, 0:2] = xy[:, None]
    f[0, :, :, 2] = 1.0  # cos h
    f[0, :, :, 4] = vx[:, None]
    f[0, :, :, 6], f[0, :, :, 7] = 5.0, 2.0
    batch["agent_feat"] = f
    batch["start_xy"] = xy[None]
    batch["start_heading"] = np.zeros((1, 5), np.float32)
    return batch


def test_lead_features_of_a_hand_built_scene():
    """present, bumper gap / 20, closing / 20, inverse TTC, lateral / 2 of the nearest agent
    ahead within 2 m laterally; none ahead -> [0, 100 / 20, 0, 0, 0]."""
    model = make_model(lead_features=True, lane_geometry="band")
    with torch.no_grad():
        lead = model.encoder._lead(ModelInputs.from_batch(_lead_scene()))[0].numpy()
    np.testing.assert_allclose(lead[0], [1, 15 / 20, 5 / 20, 5 / 15, 0.25], atol=1e-6)
    np.testing.assert_allclose(lead[1], [1, 25 / 20, 2 / 20, 2 / 25, 0.0], atol=1e-6)
    np.testing.assert_allclose(lead[2], [0, 5, 0, 0, 0], atol=1e-6)


def test_lead_features_follow_the_lead_and_ignore_invalid_agents():
    batch = _lead_scene()
    model = make_model(lead_features=True, lane_geometry="band")
    near = {k: v.copy() for k, v in batch.items()}
    near["agent_feat"][0, 3, -1, 0] = 8.0  # the lead now 3 m bumper gap
    gone = {k: v.copy() for k, v in batch.items()}
    gone["start_valid"][0, 3] = False  # the lead absent: agent 0 has no lead
    with torch.no_grad():
        a = model.encoder._lead(ModelInputs.from_batch(near))[0, 0].numpy()
        b = model.encoder._lead(ModelInputs.from_batch(gone))[0, 0].numpy()
        emb_far = model.encode(ModelInputs.from_batch(batch))[2][0, 0]
        emb_near = model.encode(ModelInputs.from_batch(near))[2][0, 0]
    np.testing.assert_allclose(a[:4], [1, 3 / 20, 5 / 20, 5 / 3], atol=1e-6)
    np.testing.assert_allclose(b, [0, 5, 0, 0, 0], atol=1e-6)
    assert (emb_near - emb_far).abs().max() > 1e-3  # the lead reaches the ego's embedding


def _lane_map(B: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Two lanes along +x (centres y = 0 and 4), a striped divider at y = 2, solid edges at
    y = -2 and y = 6; points every 5 m from x = -20 to 20 (one-hot kinds, as features.py)."""
    ys_kinds = [(0.0, 0), (4.0, 0), (2.0, 2), (-2.0, 1), (6.0, 1)]
    P = 9
    f = np.zeros((B, 6, P, MAP_FEATURES), np.float32)
    v = np.zeros((B, 6, P), bool)
    for m, (y, kind) in enumerate(ys_kinds):
        f[:, m, :, 0] = np.linspace(-20, 20, P)
        f[:, m, :, 1] = y
        f[:, m, :, 2] = 1.0  # direction +x
        f[:, m, :, 4 + kind] = 1.0
        v[:, m] = True
    return f, v


def test_lane_features_of_a_hand_built_road():
    """offset / 2, heading error, edge distances / 5 for agents on a two-lane road."""
    from motionlm.model import lane_features

    f, v = _lane_map()
    xy = torch.tensor([[[0.0, 0.5], [3.0, 3.0], [0.0, 5.5]]])  # (1, 3, 2)
    h = torch.tensor([[0.0, 0.1, 0.0]])
    out = lane_features(torch.from_numpy(f), torch.from_numpy(v), xy, h)[0].numpy()
    np.testing.assert_allclose(out[0], [1, 0.25, 0, 1, 5.5 / 5, 2.5 / 5, 1, 1], atol=1e-5)
    # agent 1: 1 m right of the y = 4 lane centre, heading 0.1 rad left of it
    assert out[1][0] == 1 and abs(out[1][1] - (-0.5)) < 1e-5
    np.testing.assert_allclose(out[1][2:4], [np.sin(0.1), np.cos(0.1)], atol=1e-5)
    # edges are measured in its own heading frame over points within 10 m ahead / behind:
    # heading 0.1 rad towards the left edge (y = 6), the nearest such point (x = 10) is at
    # 7.26 m ahead and 2.29 m left; on the right edge (y = -2) the point x = -5, 4.18 m right
    c, s_ = np.cos(0.1), np.sin(0.1)
    assert abs(out[1][4] * 5 - (-s_ * 7 + c * 3)) < 1e-4
    assert abs(out[1][5] * 5 - (s_ * -8 + c * 5)) < 1e-4
    np.testing.assert_allclose(out[2][[1, 4, 5]], [1.5 / 2, 0.5 / 5, 7.5 / 5], atol=1e-5)


def test_lane_features_without_a_map_and_in_the_model():
    from motionlm.model import LANE_EDGE_NONE, lane_features

    f, v = _lane_map()
    none = lane_features(
        torch.from_numpy(f),
        torch.zeros_like(torch.from_numpy(v)),
        torch.zeros(1, 1, 2),
        torch.zeros(1, 1),
    )[0, 0].numpy()
    np.testing.assert_allclose(none, [0, 0, 0, 0, LANE_EDGE_NONE / 5, LANE_EDGE_NONE / 5, 0, 0])
    model = make_model(lane_features=True, lane_geometry="band")
    batch = _lead_scene()
    batch["map_feat"], batch["map_valid"] = _lane_map()
    moved = {k: v.copy() for k, v in batch.items()}
    moved["map_feat"][0, :, :, 1] -= 0.5  # the road 0.5 m to the ego's right
    with torch.no_grad():
        a = model.encoder._lane(ModelInputs.from_batch(batch))[0, 0].numpy()
        b = model.encoder._lane(ModelInputs.from_batch(moved))[0, 0].numpy()
        ea = model.encode(ModelInputs.from_batch(batch))[2][0, 0]
        eb = model.encode(ModelInputs.from_batch(moved))[2][0, 0]
    assert abs((b[1] - a[1]) * 2 - 0.5) < 1e-5  # the ego is 0.5 m further left of its lane
    assert (ea - eb).abs().max() > 1e-3


def test_checkpoint_configs_without_new_fields_load_as_v1():
    """A config written before fuse_tokens / neighbour_mlp existed rebuilds the v1 model."""
    from motionlm.config import from_dict, to_dict

    d = to_dict(tiny_cfg())
    d.pop("fuse_tokens")
    d.pop("neighbour_mlp")
    d.pop("lead_features")
    d.pop("lane_features")
    legacy = {"fuse_tokens": False, "neighbour_mlp": False, "lead_features": False}
    v1 = from_dict(ModelConfig, {**legacy, "lane_features": False, **d})
    assert not (v1.fuse_tokens or v1.neighbour_mlp or v1.lead_features or v1.lane_features)
    enc = MotionLM(v1).encoder
    assert enc.nbr_mlp is None and enc.lead_mlp is None and enc.lane_mlp is None
