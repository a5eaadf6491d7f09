"""CAT-K rollouts: recovery targets, top-K choice, causality, parameter freezing."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from motionlm.tokenizer.base import StartState
from motionlm.train.catk import CatkConfig, CatkError, catk_rollout, freeze_for_catk


@dataclass(frozen=True)
class _State:
    xy: torch.Tensor  # (..., 2)


class GridTokenizer:
    """Tiny stand-in: token = one of G x G absolute displacements (0.5 m grid)."""

    def __init__(self, g: int = 9, step: float = 0.5) -> None:
        r = (torch.arange(g) - g // 2) * step
        self.grid = torch.stack(torch.meshgrid(r + 2.0, r, indexing="ij"), -1).reshape(-1, 2)

    @property
    def vocab_size(self) -> int:
        return len(self.grid)

    def init_state(self, start: StartState) -> _State:
        return _State(start.xy.clone())

    def candidates_xy(self, state: _State) -> torch.Tensor:
        return state.xy[..., None, :] + self.grid  # (..., V, 2)

    def best_token(self, state: _State, target: torch.Tensor) -> torch.Tensor:
        return (self.candidates_xy(state) - target[..., None, :]).norm(dim=-1).argmin(-1)

    def step(self, state: _State, token: torch.Tensor, valid=None) -> _State:
        new = state.xy + self.grid[token]
        return _State(new if valid is None else torch.where(valid[..., None], new, state.xy))


def _case(B=2, A=3, T=6):
    g = torch.Generator().manual_seed(0)
    start = StartState(
        xy=torch.randn(B, A, 2, generator=g),
        heading=torch.zeros(B, A),
        prev_xy=torch.zeros(B, A, 2),
    )
    steps = torch.stack([torch.full((B, A, T), 2.0), 0.3 * torch.randn(B, A, T, generator=g)], -1)
    future = start.xy[:, :, None] + steps.cumsum(2)
    valid = torch.ones(B, A, T, dtype=torch.bool)
    if B > 1 and A > 2 and T > 3:
        valid[1, 2, 3:] = False
    return start, future, valid


def _drifting(tok: GridTokenizer, token: int):
    """A 'model' that always prefers one token (constant drift), others by a fixed order."""

    def fn(t, tokens, token_valid):
        B, A, _ = tokens.shape
        logits = torch.zeros(tok.vocab_size)
        logits[token] = 10.0
        return logits.expand(B, A, -1).clone()

    return fn


def test_targets_decode_to_nearest_position_to_log():
    tok = GridTokenizer()
    start, future, valid = _case()
    drift = int(((tok.grid - torch.tensor([2.5, 1.0])).norm(dim=-1)).argmin())
    roll = catk_rollout(_drifting(tok, drift), tok, start, future, valid, top_k=1)
    # K=1: the rollout follows the model's favourite token, drifting 1 m sideways a step.
    assert torch.equal(roll.inputs[valid], torch.full_like(roll.inputs[valid], drift))
    # Recompute every step's state from the rolled inputs and check the target by brute force.
    state = tok.init_state(start)
    for t in range(future.shape[2]):
        cand = tok.candidates_xy(state)  # (B, A, V, 2)
        d = (cand - future[:, :, t, None]).norm(dim=-1)
        v = valid[:, :, t]
        assert torch.equal(roll.targets[:, :, t][v], d.argmin(-1)[v])
        got = cand.gather(2, roll.targets[:, :, t, None, None].expand(-1, -1, 1, 2))[:, :, 0]
        assert torch.allclose(got[v], roll.target_xy[:, :, t][v])
        # The recovery target is no farther from the log than any other token.
        assert torch.all(
            d.gather(2, roll.targets[:, :, t, None])[..., 0][v] <= d.min(-1).values[v] + 1e-6
        )
        state = tok.step(state, roll.inputs[:, :, t], v)
    # The rollout drifted away (lateral error grows), the targets point back towards the log.
    lat_err = (roll.rolled_xy[0, 0, :, 1] - future[0, 0, :, 1]).abs()
    assert lat_err[-1] > 3.0
    assert torch.all(tok.grid[roll.targets[0, 0, 2:], 1] < 0)  # steer back (drift was +y)


def test_full_vocabulary_top_k_follows_the_log():
    tok = GridTokenizer()
    start, future, valid = _case()
    roll = catk_rollout(_drifting(tok, 0), tok, start, future, valid, top_k=tok.vocab_size)
    # With every token a candidate, the fed-back token is the recovery token itself.
    assert torch.equal(roll.inputs, roll.targets)
    # And the rollout stays within half a grid cell (per axis) of the log.
    err = (roll.rolled_xy - future).abs()[valid]
    assert float(err.max()) <= 0.25 + 1e-5


def test_top_k_choice_is_nearest_candidate_among_model_top_k():
    tok = GridTokenizer()
    start, future, valid = _case(B=1, A=1, T=1)
    logits = torch.arange(tok.vocab_size, dtype=torch.float32)  # top-3 = last three tokens
    roll = catk_rollout(lambda t, x, v: logits.expand(1, 1, -1), tok, start, future, valid, top_k=3)
    top3 = torch.tensor([tok.vocab_size - 1, tok.vocab_size - 2, tok.vocab_size - 3])
    cand = tok.candidates_xy(tok.init_state(start))[0, 0, top3]
    want = top3[(cand - future[0, 0, 0]).norm(dim=-1).argmin()]
    assert int(roll.inputs[0, 0, 0]) == int(want)


def test_step_logits_sees_only_past_tokens_and_invalid_is_masked():
    tok = GridTokenizer()
    start, future, valid = _case()
    seen = []

    def spy(t, tokens, token_valid):
        seen.append((t, tokens[:, :, t:].clone(), token_valid.clone()))
        return torch.zeros(*tokens.shape[:2], tok.vocab_size)

    roll = catk_rollout(spy, tok, start, future, valid, top_k=4)
    for t, later, tv in seen:
        assert int(later.abs().sum()) == 0  # placeholders beyond t are untouched zeros
        assert not bool(tv[:, :, t:].any())
    assert not bool(roll.valid[1, 2, 3:].any())
    assert int(roll.targets[1, 2, 3:].abs().sum()) == 0
    assert int(roll.inputs[1, 2, 3:].abs().sum()) == 0


def test_shape_errors_name_the_field():
    tok = GridTokenizer()
    start, future, valid = _case()
    with pytest.raises(CatkError, match="future_valid"):
        catk_rollout(_drifting(tok, 0), tok, start, future, valid[:, :, :2], top_k=2)
    with pytest.raises(CatkError, match="top_k"):
        CatkConfig(top_k=0)


def test_freeze_for_catk_trains_attention_and_head_only():
    class Block(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.self_attn = torch.nn.Linear(4, 4)
            self.cross_attn = torch.nn.Linear(4, 4)
            self.ffn = torch.nn.Linear(4, 4)

    class Toy(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.encoder = torch.nn.Linear(4, 4)
            self.decoder = torch.nn.Module()
            self.decoder.layers = torch.nn.ModuleList([Block(), Block()])
            self.decoder.head = torch.nn.Linear(4, 7)

    m = Toy()
    trainable, total = freeze_for_catk(m, CatkConfig())
    on = {n for n, p in m.named_parameters() if p.requires_grad}
    assert on == {
        f"decoder.layers.{i}.{k}.{w}"
        for i in (0, 1)
        for k in ("self_attn", "cross_attn")
        for w in ("weight", "bias")
    } | {"decoder.head.weight", "decoder.head.bias"}
    assert trainable == 2 * 2 * 20 + 35 and total == trainable + 20 + 2 * 20
    with pytest.raises(CatkError, match="matches no parameter"):
        freeze_for_catk(m, CatkConfig(trainable=("nothing*",)))
    assert math.isfinite(trainable / total)


# ---------------------------------------------------------------- the real model and tokenizer


def _scene(A: int = 5, T: int = 60, dt: float = 0.1):
    from tests.fixtures import hand_scene, lane_lines

    t = np.arange(T) * dt
    xy = np.zeros((A, T, 2), np.float32)
    speed = 18.0 + 2.0 * np.arange(A)
    xy[..., 0] = 12.0 * np.arange(A)[:, None] + speed[:, None] * t
    xy[..., 1] = 4.0 * (np.arange(A) % 3)[:, None] + 0.3 * np.sin(t)[None]
    road = lane_lines((0.0, 4.0, 8.0), -50, 300, 12)
    return hand_scene(xy, road, speed=speed[:, None], scene_id="catk-0", dt=dt)


def _real_setup():
    from motionlm.features import FeatureConfig, make_window, stack_windows
    from motionlm.model import ModelConfig, MotionLM
    from motionlm.tokenizer import build_tokenizer

    feat = FeatureConfig(future_tokens=6, num_modeled=3, num_context=5, num_polylines=3)
    tok = build_tokenizer({"kind": "verlet"})
    torch.manual_seed(0)
    cfg = ModelConfig.for_features(feat, tok.vocab_size, d_model=32, num_latents=8)
    model = MotionLM(cfg)
    sc = _scene()
    batch = stack_windows([make_window(sc, t0, 0, feat) for t0 in (10, 20)])
    return model, tok, {k: torch.from_numpy(v) for k, v in batch.items()}


def test_cached_step_logits_match_full_forward():
    from motionlm.model import ModelInputs
    from motionlm.train.catk import model_step_logits

    model, tok, batch = _real_setup()
    model.eval()
    inputs = ModelInputs.from_batch(batch, "cpu")
    B, A, T = batch["future_valid"].shape
    g = torch.Generator().manual_seed(1)
    tokens = torch.randint(0, tok.vocab_size, (B, A, T), generator=g)
    valid = torch.ones(B, A, T, dtype=torch.bool)
    with torch.no_grad():
        full, _ = model(inputs, tokens, valid)
        step = model_step_logits(model, inputs)
        for t in range(T):
            torch.testing.assert_close(step(t, tokens, valid), full[:, :, t], atol=2e-5, rtol=1e-4)


def test_transform_targets_decode_nearest_to_log_with_verlet():
    from motionlm.tokenizer import StartState
    from motionlm.train.catk import CatkTransform

    model, tok, batch = _real_setup()
    tf = CatkTransform(CatkConfig(top_k=8))
    inp, tgt, valid = tf(model, tok, batch)
    A = inp.shape[1]
    assert valid.all()
    # Re-decode the rolled-out inputs, and at every step compare the target with a brute
    # force nearest over all V candidates from that rolled-out state.
    start = StartState(
        xy=batch["start_xy"][:, :A].float(),
        heading=batch["start_heading"][:, :A].float(),
        prev_xy=batch["prev_xy"][:, :A].float(),
    )
    state = tok.init_state(start)
    fut = batch["future_xy"].float()
    for t in range(inp.shape[2]):
        cand = tok.candidates_xy(state)  # (B, A, V, 2)
        d = (cand - fut[:, :, t, None]).norm(dim=-1)
        got = d.gather(2, tgt[:, :, t, None])[..., 0]
        assert torch.allclose(got, d.min(-1).values, atol=1e-5)
        state = tok.step(state, inp[:, :, t])
    # The rollout stays close to the log (the nearest of the model's top-8 each step).
    err = (tf.last.rolled_xy - fut).norm(dim=-1)
    assert float(err.max()) < 5.0
    # Frozen: only decoder attention and the head train.
    on = [n for n, p in model.named_parameters() if p.requires_grad]
    assert on and all(("attn" in n or n.startswith("decoder.head")) for n in on)
    assert not any(n.startswith("encoder") for n in on)
