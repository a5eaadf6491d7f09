"""Parity checks: exported graphs and the numpy token decode against the eager model. They
run at export time (`export_model`); the tests use the same functions."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from motionlm.export.examples import step_feeds
from motionlm.export.graphs import (
    ENCODER_INPUTS,
    STEP_SCENE_INPUTS,
    DecoderStepGraph,
    EncoderGraph,
    decoder_inputs,
    encoder_outputs,
)
from motionlm.runtime import (
    ExportError,
    cache_names,
    cross_names,
    make_token_decoder,
    new_cache_names,
)


def _max_diff(a: np.ndarray, b: np.ndarray) -> float:
    if a.dtype == np.bool_ or b.dtype == np.bool_:
        return float((a != b).any())
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).max(initial=0.0))


@torch.no_grad()
def encoder_parity(model: nn.Module, run: Callable, batch: dict[str, np.ndarray]) -> float:
    """Max abs difference of every encoder output, exported vs eager."""
    enc = EncoderGraph(model).eval()
    want = enc(*[torch.from_numpy(batch[n]) for n in ENCODER_INPUTS])
    got = run({n: batch[n] for n in ENCODER_INPUTS})
    names = encoder_outputs(model.cfg.dec_layers)
    return max(_max_diff(got[n], w.numpy()) for n, w in zip(names, want, strict=True))


@torch.no_grad()
def decoder_parity(model: nn.Module, run: Callable, ex: dict[str, Tensor]) -> float:
    """Max abs difference of logits / new_k_i / new_v_i, exported step vs eager `decode_step`."""
    B, R, A = ex["step_tokens"].shape

    def rows(x: Tensor) -> Tensor:  # per scene (B, ...) -> per rollout row (B * R, ...)
        return x.repeat_interleave(R, 0)

    n = model.cfg.dec_layers
    kc, vc = (ex[k].flatten(1, 2) for k in ("k_cache", "v_cache"))  # (layers, B * R, h, S, dh)
    logits, k, v = model.decode_step(  # the eager reference: every row with its scene copied
        ex["step_tokens"].reshape(B * R, A),
        ex["step"],
        rows(ex["agent_emb"]),
        rows(ex["memory"]),
        rows(ex["memory_valid"]),
        kc,
        vc,
        rows(ex["modeled_valid"]),
    )
    got = run(step_feeds(ex, n))  # outputs are rows (B * R, ...), as the eager reference
    want = {"logits": logits}  # k / v stacked (layers, B * R, h, S + A, dh)
    want.update(zip(new_cache_names(n), [*k, *v]))
    return max(_max_diff(got[name], w.numpy()) for name, w in want.items())


@torch.no_grad()
def rollout_parity(
    model: nn.Module, fns: dict[str, Callable], batch: dict[str, np.ndarray], steps: int = 3
) -> dict[str, float]:
    """End to end, exported vs eager graphs: `steps` decoder steps (one rollout per scene,
    both sides fed the eager model's greedy tokens, each side its own encoder output and
    caches). Returns the mean and max total-variation distance of the next-token
    distributions over all (row, agent, step) and the fraction of equal argmax tokens."""
    layers = model.cfg.dec_layers
    names = encoder_outputs(layers)
    ins = [torch.from_numpy(batch[n]) for n in ENCODER_INPUTS]
    want = dict(zip(names, (t.numpy() for t in EncoderGraph(model).eval()(*ins)), strict=True))
    got = fns["encoder"]({n: batch[n] for n in ENCODER_INPUTS})
    step_graph = DecoderStepGraph(model).eval()
    B, A = want["agent_emb"].shape[:2]
    h, dh = model.cfg.num_heads, model.cfg.d_model // model.cfg.num_heads
    empty = np.zeros((B, 1, h, 0, dh), np.float32)
    caches = {side: dict.fromkeys(cache_names(layers), empty) for side in ("want", "got")}
    tokens = np.full((B, 1, A), int(model.bos_id), np.int64)
    tv, same = [], []
    for t in range(steps):
        logits = {}
        for side, enc in (("want", want), ("got", got)):
            feeds = {"step_tokens": tokens, "step": np.asarray(t, np.int64)}
            feeds.update({n: enc[n] for n in (*STEP_SCENE_INPUTS, *cross_names(layers))})
            feeds.update(caches[side])
            if side == "want":
                out = step_graph(*[torch.from_numpy(feeds[n]) for n in decoder_inputs(layers)])
                res = dict(zip(("logits", *new_cache_names(layers)), (o.numpy() for o in out)))
            else:
                res = fns["decoder_step"](feeds)
            logits[side] = res["logits"].astype(np.float64)  # (B, A, V)
            caches[side] = {
                c: res[n][:, None] for c, n in zip(cache_names(layers), new_cache_names(layers))
            }
        p, q = (np.exp(x - x.max(-1, keepdims=True)) for x in (logits["want"], logits["got"]))
        p, q = p / p.sum(-1, keepdims=True), q / q.sum(-1, keepdims=True)
        tv.append(0.5 * np.abs(p - q).sum(-1).ravel())
        same.append((p.argmax(-1) == q.argmax(-1)).ravel())
        tokens = p.argmax(-1)[:, None]  # (B, 1, A): the eager greedy tokens
    tvs = np.concatenate(tv)
    return {
        "rollout_mean_tv": float(tvs.mean()),
        "rollout_max_tv": float(tvs.max()),
        "rollout_argmax_agreement": float(np.concatenate(same).mean()),
    }


def token_decode_parity(tokenizer: Any, seed: int = 0, T: int = 16) -> float:
    """Max abs difference of the numpy decode vs `tokenizer.decode` on random tokens: metres
    for positions, radians (wrapped) for headings."""
    from motionlm.tokenizer import StartState

    rng = np.random.default_rng(seed)
    n = 256
    xy = rng.uniform(-60, 60, (n, 2)).astype(np.float32)
    h = rng.uniform(-np.pi, np.pi, n).astype(np.float32)
    prev = (xy - rng.uniform(-10, 10, (n, 2))).astype(np.float32)
    tokens = rng.integers(0, tokenizer.vocab_size, (n, T))
    dec = make_token_decoder(tokenizer.to_dict(), _numpy_tensors(tokenizer))
    want, want_h = tokenizer.decode(torch.from_numpy(tokens), StartState.from_numpy(xy, h, prev))
    got, got_h = dec.decode(tokens, xy, h, prev)
    dh = np.angle(np.exp(1j * (got_h.astype(np.float64) - want_h.numpy())))
    return max(_max_diff(got, want.numpy()), float(np.abs(dh).max(initial=0.0)))


def _numpy_tensors(tokenizer: Any) -> dict[str, np.ndarray]:
    """The tokenizer's vocabulary tensors as numpy arrays (what the export saves as .npy)."""
    return {k: v.detach().cpu().numpy() for k, v in tokenizer.tensors().items()}


def check_windows(pre: Any, data_dir: str | Path, n: int = 48) -> list:
    """Up to n logged closing windows of a dataset (any windows if it has none): the inputs
    of `export_model(..., check_data=DIR)`'s rollout parity."""
    from motionlm.checkpoint import check_dataset_compatible
    from motionlm.dataset import Dataset
    from motionlm.features import closing_windows, make_window

    features = pre.features
    ds = Dataset(data_dir)
    check_dataset_compatible(pre, float(ds.info["dt"]), f"--check-data {data_dir}")
    wins = closing_windows(ds, features, max_windows=n)
    for i in range(min(len(ds), n)):  # a dataset without closing states: one window a scene
        if len(wins) >= n:
            break
        sc = ds[i]
        if sc.tracks.num_steps > features.history_steps:
            wins.append(make_window(sc, features.history_steps, int(sc.ego), features))
    if not wins:
        raise ExportError(f"--check-data {data_dir}: no scene is long enough for a window")
    return wins
