"""The two graphs an export holds, as torch modules to trace, and their export.json specs.

`EncoderGraph`: ModelInputs fields -> the scene tensors and every decoder layer's
cross-attention K/V. `DecoderStepGraph`: one decoder step of R rollouts per scene with an
explicit KV cache. `graph_specs` states their inputs and outputs (names, dtypes, symbolic
shapes) as the runtime checks them (`motionlm.runtime.GraphSpec`).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from motionlm.features import FeatureConfig
from motionlm.runtime import GraphSpec, TensorSpec, cache_names, cross_names, new_cache_names

ENCODER_INPUTS: tuple[str, ...] = (
    "agent_feat",
    "agent_valid",
    "map_feat",
    "map_valid",
    "start_xy",
    "start_heading",
    "start_valid",
)
SCENE_OUTPUTS: tuple[str, ...] = ("memory", "memory_valid", "agent_emb", "modeled_valid")
STEP_SCENE_INPUTS: tuple[str, ...] = ("agent_emb", "modeled_valid", "memory_valid")


def encoder_outputs(layers: int) -> tuple[str, ...]:
    """Encoder output names: the scene tensors, then cross_k_0.., cross_v_0.."""
    return (*SCENE_OUTPUTS, *cross_names(layers))


def decoder_inputs(layers: int) -> tuple[str, ...]:
    """Decoder-step input names, in the traced module's positional order."""
    return ("step_tokens", "step", *STEP_SCENE_INPUTS, *cross_names(layers), *cache_names(layers))


class EncoderGraph(nn.Module):
    """ModelInputs fields (positional, in ENCODER_INPUTS order) -> `encoder_outputs(layers)`."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(
        self,
        agent_feat: Tensor,
        agent_valid: Tensor,
        map_feat: Tensor,
        map_valid: Tensor,
        start_xy: Tensor,
        start_heading: Tensor,
        start_valid: Tensor,
    ) -> tuple[Tensor, ...]:
        from motionlm.model import ModelInputs

        inputs = ModelInputs(
            agent_feat=agent_feat,
            agent_valid=agent_valid,
            map_feat=map_feat,
            map_valid=map_valid,
            start_xy=start_xy,
            start_heading=start_heading,
            start_valid=start_valid,
        )
        memory, memory_valid, agent_emb = self.model.encode(inputs)
        kv = [blk.cross_attn.kv(memory) for blk in self.model.decoder.layers]
        modeled_valid = start_valid[:, : self.model.cfg.num_modeled]
        return (
            memory,
            memory_valid,
            agent_emb,
            modeled_valid,
            *[k for k, _ in kv],  # cross_k_i (B, h, L, dh)
            *[v for _, v in kv],  # cross_v_i
        )


class DecoderStepGraph(nn.Module):
    """One decoder step of R rollouts per scene with precomputed cross-attention K/V
    (`decoder_inputs` order). The scene tensors stay per scene: the memory is attended once
    for all of a scene's rollouts (`DecoderBlock`'s `rollouts`), agent_emb / modeled_valid
    are broadcast to the rollouts inside the graph."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(
        self,
        step_tokens: Tensor,  # (B, R, A) int64
        step: Tensor,  # () int64
        agent_emb: Tensor,  # (B, A, D)
        modeled_valid: Tensor,  # (B, A) bool
        memory_valid: Tensor,  # (B, L) bool
        *per_layer: Tensor,  # cross_k_i, cross_v_i (B, h, L, dh); k_cache_i, v_cache_i (B, R, h, S, dh)
    ) -> tuple[Tensor, ...]:
        n = self.model.cfg.dec_layers
        if len(per_layer) != 4 * n:
            raise ValueError(
                f"decoder step: expected {4 * n} per-layer tensors, got {len(per_layer)}"
            )
        ck, cv, kc, vc = (per_layer[i * n : (i + 1) * n] for i in range(4))
        B, R, A = step_tokens.shape
        S = kc[0].shape[3]
        # One symbol per size from the start (torch.export would otherwise relate the inputs'
        # own symbols later, in guards that R = 1, A = 1 or S = 0 fail).
        for x in (agent_emb, modeled_valid, memory_valid, *ck, *cv, *kc, *vc):
            torch._check(x.shape[0] == B)
        for x in (*kc, *vc):
            torch._check(x.shape[1] == R)
            torch._check(x.shape[3] == S)
        torch._check(agent_emb.shape[1] == A)
        torch._check(modeled_valid.shape[1] == A)

        # (B, R, ...) -> (B * R, ...) by flatten (a merge of two input dims: no guards), and
        # back through 1-D with explicit sizes (a direct reshape makes torch.export guard on
        # relations of the symbolic sizes that R = 1, A = 1 or S = 0 then fail).
        def per_rollout(x: Tensor) -> Tensor:  # (B, ...) -> (B * R, ...)
            return x.unsqueeze(1).expand(B, R, *x.shape[1:]).flatten(0, 1)

        logits, k, v = self.model.decoder.run(
            step_tokens.flatten(0, 1)[:, :, None],
            step.reshape(()),
            per_rollout(agent_emb),
            per_rollout(modeled_valid),
            None,
            ck,
            cv,
            memory_valid,
            [x.flatten(0, 1) for x in kc],
            [x.flatten(0, 1) for x in vc],
            explicit=True,
            rollouts=R,
        )
        # Outputs stay rows (B * R, ...): no reshape nodes (the runtime views them as it needs).
        return (logits.squeeze(2), *k, *v)


def graph_specs(model_cfg: Any, features: FeatureConfig, backend: str) -> dict[str, GraphSpec]:
    c = model_cfg
    d, h, L, layers = c.d_model, c.num_heads, c.num_latents, c.dec_layers
    dh, A, H, N = d // h, c.num_modeled, features.history_steps + 1, features.num_context
    f32, i64, b = "float32", "int64", "bool"
    t = TensorSpec
    kv = ("B", h, L, dh)
    ext = "onnx" if backend == "onnx" else "pt2"
    enc = GraphSpec(
        name="encoder",
        file=f"encoder.{ext}",
        inputs=(
            t("agent_feat", f32, ("B", N, H, c.agent_features)),
            t("agent_valid", b, ("B", N, H)),
            t("map_feat", f32, ("B", "M", "P", c.map_features)),
            t("map_valid", b, ("B", "M", "P")),
            t("start_xy", f32, ("B", N, 2)),
            t("start_heading", f32, ("B", N)),
            t("start_valid", b, ("B", N)),
        ),
        outputs=(
            t("memory", f32, ("B", L, d)),
            t("memory_valid", b, ("B", L)),
            t("agent_emb", f32, ("B", A, d)),
            t("modeled_valid", b, ("B", A)),
            *(t(n, f32, kv) for n in cross_names(layers)),
        ),
    )
    dec = GraphSpec(
        name="decoder_step",
        file=f"decoder_step.{ext}",
        inputs=(
            t("step_tokens", i64, ("B", "R", "A")),
            t("step", i64, ()),
            t("agent_emb", f32, ("B", "A", d)),
            t("modeled_valid", b, ("B", "A")),
            t("memory_valid", b, ("B", L)),
            *(t(n, f32, kv) for n in cross_names(layers)),
            *(t(n, f32, ("B", "R", h, "S", dh)) for n in cache_names(layers)),
        ),
        outputs=(
            t("logits", f32, ("B*R", "A", c.vocab_size)),
            *(t(n, f32, ("B*R", h, "S+A", dh)) for n in new_cache_names(layers)),
        ),
    )
    return {"encoder": enc, "decoder_step": dec}
