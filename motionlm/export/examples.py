"""Example inputs of the two graphs: the sizes tracing uses and the random inputs of the
parity checks (realistic masks, every size >= 2 where torch.export would specialise)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from motionlm.export.graphs import STEP_SCENE_INPUTS
from motionlm.features import FeatureConfig
from motionlm.runtime import cache_names, cross_names


def layer_tensors(stacked: Tensor | np.ndarray) -> list:
    """(layers, ...) -> a list of per-layer views (no copy)."""
    return [stacked[i] for i in range(stacked.shape[0])]


def step_feeds(ex: dict[str, Tensor], layers: int) -> dict[str, np.ndarray]:
    """An `example_step` dict (stacked cross K/V and caches) -> decoder-step feeds by name."""
    feeds = {n: ex[n].numpy() for n in ("step_tokens", "step", *STEP_SCENE_INPUTS)}
    for stacked, names in (
        ("cross_k", cross_names(layers)[:layers]),
        ("cross_v", cross_names(layers)[layers:]),
        ("k_cache", cache_names(layers)[:layers]),
        ("v_cache", cache_names(layers)[layers:]),
    ):
        feeds.update(zip(names, (t.numpy() for t in layer_tensors(ex[stacked]))))
    return feeds


def example_batch(
    features: FeatureConfig,
    model_cfg: Any,
    batch: int = 2,
    points: int = 4,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Random ModelInputs-shaped arrays with realistic masks (some agents / polylines absent)."""
    rng = np.random.default_rng(seed)
    B, N, H = batch, features.num_context, features.history_steps + 1
    M, P = features.num_polylines, points
    agent_valid = rng.random((B, N, H)) < 0.9
    agent_valid[:, 0] = True  # the centre agent is always present
    agent_valid[:, -2:] = False  # padding slots
    poly_len = rng.integers(0, P + 1, (B, M))
    map_valid = np.arange(P)[None, None] < poly_len[..., None]  # prefix masks
    start_valid = agent_valid[:, :, -1].copy()
    return {
        "agent_feat": (rng.normal(size=(B, N, H, model_cfg.agent_features)) * 5).astype(np.float32),
        "agent_valid": agent_valid,
        "map_feat": (rng.normal(size=(B, M, P, model_cfg.map_features)) * 5).astype(np.float32),
        "map_valid": map_valid,
        "start_xy": (rng.normal(size=(B, N, 2)) * 20).astype(np.float32),
        "start_heading": rng.uniform(-np.pi, np.pi, (B, N)).astype(np.float32),
        "start_valid": start_valid,
        "prev_xy": (rng.normal(size=(B, N, 2)) * 20).astype(np.float32),
    }


def example_step(
    model: nn.Module,
    batch: int = 2,
    agents: int = 3,
    cache: int = 6,
    seed: int = 0,
    rollouts: int = 1,
) -> dict[str, Tensor]:
    """Random decoder-step inputs (graph shapes) with S = `cache` cached positions for
    `batch` scenes x `rollouts` rollouts: step_tokens (B, R, A), the scene tensors per scene,
    cross_k / cross_v stacked (layers, B, h, L, dh) and k_cache / v_cache stacked (layers, B,
    R, h, S, dh) (`step_feeds` splits them per layer)."""
    cfg = model.cfg
    g = torch.Generator().manual_seed(seed)
    d, h = cfg.d_model, cfg.num_heads
    dh, L, layers = d // h, cfg.num_latents, cfg.dec_layers
    B, R = batch, rollouts
    memory = torch.randn(B, L, d, generator=g)
    memory_valid = torch.rand(B, L, generator=g) < 0.9
    memory_valid[:, 0] = True
    with torch.no_grad():
        ck, cv = model.decoder.cross_kv(memory)
    step = cache // max(agents, 1)
    return {
        "step_tokens": torch.randint(0, cfg.vocab_size + 1, (B, R, agents), generator=g),
        "step": torch.tensor(min(step, cfg.future_tokens - 1), dtype=torch.int64),
        "agent_emb": torch.randn(B, agents, d, generator=g),
        "modeled_valid": torch.rand(B, agents, generator=g) < 0.8,
        "memory_valid": memory_valid,
        "cross_k": ck,
        "cross_v": cv,
        "k_cache": torch.randn(layers, B, R, h, cache, dh, generator=g),
        "v_cache": torch.randn(layers, B, R, h, cache, dh, generator=g),
        "memory": memory,  # for the eager decode_step reference (not a graph input)
    }
