"""MotionLM: a scene encoder and a joint autoregressive decoder over discrete motion tokens.

Read top to bottom: config, inputs, attention helpers, scene encoder, joint decoder, model.

    cfg = ModelConfig.preset("default", vocab_size=tokenizer.vocab_size)
    model = MotionLM(cfg)
    inputs = ModelInputs.from_batch(stack_windows(windows), device)
    logits, loss = model(inputs, tokens, token_valid)  # (B, A, T, V), scalar
    samples = model.sample(inputs, num_rollouts=16, generator=torch.Generator().manual_seed(0))

Scene encoder (Wayformer-style early fusion with latent queries):
  * each context agent's history (N, H, F) goes through a per-step MLP plus a learned step
    embedding and is max-pooled over its valid steps to ONE token per agent. Pooling per agent
    (N tokens instead of N*H) makes the latent cross-attention H times cheaper, which matters on
    a 2-core CPU; the step embedding keeps the order of the history inside the pooled token.
  * each map polyline (P points) goes through a two-stage PointNet (MLP, masked max-pool,
    concatenate the pooled vector to every point, MLP, masked max-pool) to one token.
  * agent and map tokens get a type embedding, are concatenated with their validity mask and
    read by `num_latents` learned queries (one masked cross-attention block), followed by
    `enc_layers` self-attention blocks over the latents -> memory (B, L, D).
  * per-modeled-agent embeddings (B, A, D): the first A agent tokens plus an MLP of the
    agent's current pose, refined by one cross-attention block into the memory. They tell the
    decoder which agent (and where) each token column belongs to.
  Masked agents and polylines are removed by the attention masks and the masked pooling, so
  they cannot change any output (tested).

Joint decoder: the sequence of A*T tokens in step-major order (t, a). The input at (a, t) is
the embedding of agent a's token at step t-1 (a learned BOS id `vocab_size` at t=0) + a learned
time embedding(t) + a learned slot embedding(a) + the encoder's agent embedding(a). The
self-attention mask is MotionLM's "blocked staircase": (a, t) attends (a', t') iff t' <= t, so
every agent sees all agents' tokens up to the previous step and agents are conditionally
independent within a step; with `marginal=True` also a' == a (no interaction). Keys of invalid
agents (and, in teacher forcing, of positions whose input token is invalid) are masked.

KV cache (for sampling and export): `encode(inputs)` returns pure tensors, and
`decode_step(step_tokens, t, agent_emb, memory, memory_valid, k_cache, v_cache, agent_valid)`
runs ONE step for all A agents with a self-attention cache of shape
(dec_layers, B, num_heads, S, head_dim), S = t * A, and returns the grown cache (S + A),
built by concatenation (no in-place writes, no data-dependent Python control flow), so
torch.export / ONNX can trace it with dynamic B, A and S. Cross-attention keys/values of the
memory are recomputed inside `decode_step` (L is small: 32-92 latents); `sample` precomputes
them once per rollout batch through `decoder.cross_kv` and runs the same `JointDecoder.run`
with two sampler-only shortcuts: preallocated cache buffers written in place (no O(T^2)
copying) and no mask tensors when every agent and latent is valid. Invalid (padded) modeled
agents: pass `agent_valid` (B, A) to `decode_step`; their keys are then masked.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from motionlm import geometry, lanes
from motionlm.config import from_dict
from motionlm.device import autocast
from motionlm.features import (
    AGENT_FEATURES,
    MAP_FEATURES,
    agent_feature_width,
    map_feature_width,
)

log = logging.getLogger(__name__)

# Fixed input scales (metres, m/s, metres of box size) so the first layers see O(1) values.
_XY_SCALE = 20.0
_SPEED_SCALE = 20.0
_SIZE_SCALE = 5.0
NEIGHBOUR_FEATURES = 8  # relative x, y, vx, vy, heading cos / sin, length, width
LEAD_FEATURES = 5  # present, bumper gap, closing speed, inverse time to collision, lateral offset
LEAD_LANE_HALF_WIDTH = geometry.LANE_HALF_WIDTH  # m: "in lane" (also the lateral feature's scale)
LEAD_NONE_GAP = 100.0  # metres: the gap fed when no agent is ahead in lane
LANE_FEATURES = 8  # lane found, offset, heading error sin / cos, edges left / right (+ found)
LANE_EDGE_REACH = 10.0  # metres ahead / behind within which road-edge points count
LANE_EDGE_NONE = 20.0  # metres: the edge distance fed when no edge point is near
# Map feature columns the lane features read (motionlm.features.map_features, one-hot kinds).
_MAP_CENTRE_COL, _MAP_SOLID_COL = 4, 5


LANE_GEOMETRIES: tuple[str, ...] = ("graph", "band")


class ModelInputError(ValueError):
    """Model inputs or tokens are malformed. The message names the field."""


# --------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the model. Saved with every checkpoint; the model rebuilds from it alone."""

    vocab_size: int = 589  # V: tokens of the default tokenizer (verlet 19 x 31 bins); checked
    num_modeled: int = 4  # A: jointly decoded agents (slot 0 = centre / ego)
    future_tokens: int = 16  # T: tokens per agent (size of the time embedding)
    history_len: int = 11  # H = FeatureConfig.history_steps + 1 (size of the step embedding)
    agent_features: int = AGENT_FEATURES  # per-step agent feature width
    map_features: int = MAP_FEATURES  # per-point map feature width
    d_model: int = 128  # D
    num_heads: int = 4
    enc_layers: int = 2  # latent self-attention blocks after the scene cross-attention
    dec_layers: int = 2  # decoder blocks (self-attn, cross-attn, FFN)
    ffn_mult: int = (
        2  # FFN hidden width = ffn_mult * d_model (2: 1.8x cheaper steps on CPU, measured)
    )
    num_latents: int = 32  # L: latent queries of the scene encoder
    dropout: float = 0.0  # 0 for minutes-long CPU runs (underfitting regime); paper uses 0.1
    marginal: bool = False  # True: no cross-agent attention in the decoder (marginal model)
    max_agents: int = 8  # size of the slot embedding: decode_step accepts any A <= max_agents
    fuse_tokens: bool = True  # modeled agents read the raw agent / map tokens besides the
    # latents: a direct path from the car ahead to the ego's embedding, not only through the
    # 32-latent bottleneck.
    neighbour_mlp: bool = True  # each modeled agent max-pools an MLP of every other agent's
    # state relative to its own (position and velocity in its heading frame): the gap and
    # closing speed to the car ahead in one layer.
    # Both exist because a model without them did not change the ego's plan when the car
    # ahead moved from 30 m to 4 m. With them the path is there, but logs in which close
    # following is rare (about 0.1 % of the states) still do not teach the reaction.
    lead_features: bool = True  # each modeled agent also gets an MLP of explicit features of
    # its lead (`motionlm.geometry`: the nearest agent ahead within +-2 m laterally in its
    # frame; gap, closing speed, inverse TTC): models with only the max-pooled neighbour MLP
    # braked the same for a car 5 m ahead closing at 8 m/s as for an empty road (the gap
    # probe, motionlm.eval.probes), even after fine-tuning on labels full of such braking.
    # Checkpoints without the key load with False.
    lane_features: bool = True  # each modeled agent also gets an MLP of its signed offset and
    # heading error to the nearest lane centre and its distances to the nearest solid line
    # (road edge) on each side: a model with lead features but without these left the road
    # by holding a 0.009 rad heading for 28 s, and the lane probe (motionlm.eval.probes)
    # showed it extrapolates a lateral drift instead of correcting it. They alone do not
    # teach the correction (the lane probe is unchanged), but with them closed-loop driving
    # no longer left the road. Needs the one-hot map kinds (FeatureConfig.map_kinds=
    # "one_hot"). Checkpoints without the key load with False.
    lane_geometry: str = "graph"  # what "my lane" means for the lead and lane features:
    # "graph" (`motionlm.lanes`: the lane-centre segment I am on, the lead along it and its
    # successors, edges from road-edge polylines; holds on curves, junctions and real maps)
    # or "band" (the nearest car within +-2 m of my heading line, edges = solid-line points:
    # highway-env's straight roads only). Checkpoints without the key load with "band".

    def __post_init__(self) -> None:
        positive = (
            "vocab_size",
            "num_modeled",
            "future_tokens",
            "history_len",
            "agent_features",
            "map_features",
            "d_model",
            "num_heads",
            "dec_layers",
            "ffn_mult",
            "num_latents",
            "max_agents",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise ModelInputError(f"ModelConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.enc_layers < 0:
            raise ModelInputError(f"ModelConfig.enc_layers must be >= 0, got {self.enc_layers}")
        if self.d_model % self.num_heads:
            raise ModelInputError(
                f"ModelConfig.d_model={self.d_model} is not divisible by num_heads={self.num_heads}"
            )
        if self.num_modeled > self.max_agents:
            raise ModelInputError(
                f"ModelConfig.num_modeled={self.num_modeled} > max_agents={self.max_agents}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ModelInputError(f"ModelConfig.dropout must be in [0, 1), got {self.dropout}")
        if self.lane_geometry not in LANE_GEOMETRIES:
            raise ModelInputError(
                f"ModelConfig.lane_geometry={self.lane_geometry!r}, expected one of "
                f"{LANE_GEOMETRIES}"
            )

    @property
    def map_kinds(self) -> str:
        """The FeatureConfig.map_kinds family its map width implies ("all" or three kinds)."""
        return "all" if self.map_features == map_feature_width("all") else "one_hot"

    @staticmethod
    def preset(name: str = "default", **overrides: Any) -> ModelConfig:
        """`default`: ~1.2M params, trains in minutes on 2 CPU cores. `paper`: MotionLM sizes
        (4 + 4 layers, width 256, FFN 1024, 4 heads, 92 latents). Overrides are strict keys."""
        presets: dict[str, dict[str, Any]] = {
            "default": {},
            "paper": {
                "d_model": 256,
                "num_heads": 4,
                "enc_layers": 4,
                "dec_layers": 4,
                "ffn_mult": 4,
                "num_latents": 92,
                "dropout": 0.1,
            },
        }
        if name not in presets:
            raise ModelInputError(f"unknown model preset {name!r}; known: {sorted(presets)}")
        return from_dict(ModelConfig, {**presets[name], **overrides})

    @staticmethod
    def for_features(features: Any, vocab_size: int, preset: str = "default", **kw: Any):
        """A preset whose A / T / H match a `motionlm.features.FeatureConfig`."""
        return ModelConfig.preset(
            preset,
            vocab_size=vocab_size,
            num_modeled=features.num_modeled,
            future_tokens=features.future_tokens,
            history_len=features.history_steps + 1,
            max_agents=max(kw.pop("max_agents", 8), features.num_modeled),
            agent_features=kw.pop("agent_features", agent_feature_width(features.agent_types)),
            map_features=kw.pop("map_features", map_feature_width(features.map_kinds)),
            **kw,
        )

    def check_vocab(self, vocab_size: int) -> None:
        """Raise if the tokenizer's vocabulary does not match the model's."""
        if int(vocab_size) != self.vocab_size:
            raise ModelInputError(
                f"tokenizer vocab_size={vocab_size} does not match ModelConfig.vocab_size="
                f"{self.vocab_size}"
            )


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------

_INPUT_KEYS = (
    "agent_feat",
    "agent_valid",
    "map_feat",
    "map_valid",
    "start_xy",
    "start_heading",
    "start_valid",
)


@dataclass(frozen=True)
class ModelInputs:
    """What the encoder reads, as tensors on one device (a subset of `stack_windows` output)."""

    agent_feat: Tensor  # (B, N, H, AGENT_FEATURES) float32
    agent_valid: Tensor  # (B, N, H) bool
    map_feat: Tensor  # (B, M, P, MAP_FEATURES) float32
    map_valid: Tensor  # (B, M, P) bool
    start_xy: Tensor  # (B, N, 2) float32, pose at t0 in the window frame
    start_heading: Tensor  # (B, N) float32
    start_valid: Tensor  # (B, N) bool

    @staticmethod
    def from_batch(batch: dict[str, Any], device: torch.device | str = "cpu") -> ModelInputs:
        """Tensors from a `stack_windows` dict (numpy arrays or tensors); extra keys ignored."""
        missing = [k for k in _INPUT_KEYS if k not in batch]
        if missing:
            raise ModelInputError(f"model inputs: batch has no key {missing[0]!r}")
        out = {}
        for k in _INPUT_KEYS:
            v = torch.as_tensor(batch[k], device=device)
            is_mask = k.endswith("_valid")
            out[k] = v.to(torch.bool) if is_mask else v.to(torch.float32)
        inputs = ModelInputs(**out)
        inputs.check()
        return inputs

    @property
    def batch_size(self) -> int:
        return int(self.agent_feat.shape[0])

    def check(self, cfg: ModelConfig | None = None) -> None:
        """Raise ModelInputError on inconsistent shapes (and, with cfg, widths and counts)."""
        af, mf = self.agent_feat, self.map_feat
        if af.ndim != 4:
            raise ModelInputError(f"agent_feat must be (B, N, H, F), got shape {tuple(af.shape)}")
        if mf.ndim != 4:
            raise ModelInputError(f"map_feat must be (B, M, P, F), got shape {tuple(mf.shape)}")
        B, N, H, _ = af.shape
        want = {
            "agent_valid": (B, N, H),
            "map_valid": tuple(mf.shape[:3]),
            "start_xy": (B, N, 2),
            "start_heading": (B, N),
            "start_valid": (B, N),
        }
        for name, shape in want.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ModelInputError(f"{name} must have shape {shape}, got {got}")
        if mf.shape[0] != B:
            raise ModelInputError(f"map_feat batch {mf.shape[0]} != agent_feat batch {B}")
        if cfg is None:
            return
        if af.shape[-1] != cfg.agent_features:
            raise ModelInputError(
                f"agent_feat width {af.shape[-1]} != ModelConfig.agent_features {cfg.agent_features}"
            )
        if mf.shape[-1] != cfg.map_features:
            raise ModelInputError(
                f"map_feat width {mf.shape[-1]} != ModelConfig.map_features {cfg.map_features}"
            )
        if N < cfg.num_modeled:
            raise ModelInputError(
                f"agent_feat has N={N} agents, fewer than num_modeled A={cfg.num_modeled}"
            )
        if H > cfg.history_len:
            raise ModelInputError(
                f"agent_feat has H={H} history steps > ModelConfig.history_len={cfg.history_len}"
            )

    def repeat(self, r: int) -> ModelInputs:
        """Each scene repeated r times along B (b * r + i order)."""
        return ModelInputs(
            **{
                f.name: getattr(self, f.name).repeat_interleave(r, dim=0)
                for f in dataclasses.fields(self)
            }
        )


# --------------------------------------------------------------------------------------------
# Attention building blocks
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AttnMask:
    """A boolean attention mask made safe for fully-masked rows, built once per forward and
    shared by every layer: a row with no valid key attends everything, and its output is
    zeroed by `row_ok` (instead of the NaN a softmax over nothing gives)."""

    safe: Tensor | None  # (B, 1, Sq, Sk) bool, True = attend; None = attend everything
    row_ok: Tensor | None  # (B, 1, Sq, 1) float: 1 where the row had a valid key
    bias: Tensor | None = None  # (B, 1, Sq, Sk) float: 0 / -inf form of `safe` (explicit path)

    def with_bias(self, dtype: torch.dtype = torch.float32) -> AttnMask:
        """The same mask with its additive form computed once (for `explicit` attention)."""
        if self.safe is None:
            return self
        bias = torch.zeros(self.safe.shape, dtype=dtype, device=self.safe.device)
        return AttnMask(self.safe, self.row_ok, bias.masked_fill(~self.safe, float("-inf")))

    @staticmethod
    def build(mask: Tensor, dtype: torch.dtype = torch.float32) -> AttnMask:
        """mask (B, 1, Sq, Sk) bool (True = attend)."""
        row_ok = mask.any(dim=-1, keepdim=True)
        return AttnMask(safe=mask | ~row_ok, row_ok=row_ok.to(dtype))

    @staticmethod
    def dense() -> AttnMask:
        """Every query attends every key (no mask tensor: the fastest kernel)."""
        return AttnMask(safe=None, row_ok=None)


def masked_sdpa(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    mask: AttnMask,
    dropout_p: float = 0.0,
    explicit: bool = False,
) -> Tensor:
    """q (B, h, Sq, dh), k/v (B, h, Sk, dh) -> (B, h, Sq, dh), masked rows zero.

    `explicit` spells attention out as matmul / softmax / matmul with the mask's additive
    bias (dropout must be 0): the same function, for export. Traced to ONNX it is a third
    fewer nodes than the exporter's decomposition of scaled_dot_product_attention (no
    per-layer mask conversion or scale on both q and k), which matters for a decoder step of
    a few hundred rows where node overhead, not arithmetic, is most of the time.
    """
    if explicit:
        if dropout_p:
            raise ValueError("explicit attention has no dropout (it is the inference path)")
        s = (q * (q.shape[-1] ** -0.5)) @ k.transpose(-1, -2)  # (B, h, Sq, Sk)
        if mask.safe is not None:
            bias = mask.bias if mask.bias is not None else mask.with_bias(s.dtype).bias
            s = s + bias.to(s.dtype)
        out = torch.softmax(s, dim=-1) @ v
    else:
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask.safe, dropout_p=dropout_p)
    return out if mask.row_ok is None else out * mask.row_ok.to(out.dtype)


class MLP(nn.Module):
    """Linear -> GELU -> Linear (optionally with a LayerNorm on the hidden layer)."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int, norm: bool = False):
        super().__init__()
        self.fc1 = nn.Linear(d_in, d_hidden)
        self.norm = nn.LayerNorm(d_hidden) if norm else nn.Identity()
        self.fc2 = nn.Linear(d_hidden, d_out)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.norm(self.fc1(x))))


class Attention(nn.Module):
    """Multi-head attention projections. Self-attention: `qkv(x)`; cross: `q(x)`, `kv(m)`."""

    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.q_proj = nn.Linear(d, d)
        self.kv_proj = nn.Linear(d, 2 * d)
        self.out_proj = nn.Linear(d, d)

    def q(self, x: Tensor) -> Tensor:
        return rearrange(self.q_proj(x), "b s (h e) -> b h s e", h=self.heads)  # (B, h, S, dh)

    def kv(self, m: Tensor) -> tuple[Tensor, Tensor]:
        k, v = rearrange(self.kv_proj(m), "b s (two h e) -> two b h s e", two=2, h=self.heads)
        return k, v  # (B, h, S, dh) each

    def attend(
        self, q: Tensor, k: Tensor, v: Tensor, mask: AttnMask, explicit: bool = False
    ) -> Tensor:
        p = self.dropout if self.training else 0.0
        out = masked_sdpa(q, k, v, mask, p, explicit)  # (B, h, Sq, dh)
        return self.out_proj(rearrange(out, "b h s e -> b s (h e)"))

    def forward(self, x: Tensor, m: Tensor, mask: AttnMask) -> Tensor:
        k, v = self.kv(m)
        return self.attend(self.q(x), k, v, mask)


class Block(nn.Module):
    """Pre-LN transformer block: attention (self or cross) + FFN."""

    def __init__(self, cfg: ModelConfig, cross: bool):
        super().__init__()
        d = cfg.d_model
        self.cross = cross
        self.ln_q = nn.LayerNorm(d)
        self.ln_kv = nn.LayerNorm(d) if cross else None
        self.attn = Attention(d, cfg.num_heads, cfg.dropout)
        self.ln_ffn = nn.LayerNorm(d)
        self.ffn = MLP(d, cfg.ffn_mult * d, d)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor, mask: AttnMask, m: Tensor | None = None) -> Tensor:
        h = self.ln_q(x)
        src = self.ln_kv(m) if self.ln_kv is not None and m is not None else h
        x = x + self.drop(self.attn(h, src, mask))
        return x + self.drop(self.ffn(self.ln_ffn(x)))


def _masked_max(x: Tensor, valid: Tensor, dim: int) -> Tensor:
    """Max over `dim` of the valid entries; 0 where none is valid. valid has x's shape[:-1]."""
    filled = x.masked_fill(~valid.unsqueeze(-1), float("-inf"))
    pooled = filled.amax(dim=dim)
    return torch.where(valid.any(dim=dim).unsqueeze(-1), pooled, torch.zeros_like(pooled))


# --------------------------------------------------------------------------------------------
# Scene encoder
# --------------------------------------------------------------------------------------------


class SceneEncoder(nn.Module):
    """Agents + map -> latent memory (B, L, D) and modeled-agent embeddings (B, A, D)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.agent_mlp = MLP(cfg.agent_features, d, d, norm=True)
        self.step_emb = nn.Embedding(cfg.history_len, d)
        self.agent_out = MLP(d, d, d)
        self.map_mlp1 = MLP(cfg.map_features, d, d, norm=True)
        self.map_point2 = nn.Linear(d, d)  # stage 2: W_p p + W_g g == W [p; g] without the
        self.map_global2 = nn.Linear(d, d, bias=False)  # (B, M, P, 2D) concatenation
        self.map_norm2 = nn.LayerNorm(d)
        self.map_out2 = nn.Linear(d, d)
        self.type_emb = nn.Embedding(3, d)  # 0 context agent, 1 modeled agent, 2 map polyline
        self.latents = nn.Parameter(torch.randn(cfg.num_latents, d) * 0.02)
        self.read = Block(cfg, cross=True)
        self.layers = nn.ModuleList(Block(cfg, cross=False) for _ in range(cfg.enc_layers))
        self.ln_mem = nn.LayerNorm(d)
        self.pose_mlp = MLP(4, d, d)
        self.nbr_mlp = MLP(NEIGHBOUR_FEATURES, d, d) if cfg.neighbour_mlp else None
        self.lead_mlp = MLP(LEAD_FEATURES, d, d) if cfg.lead_features else None
        self.lane_mlp = MLP(LANE_FEATURES, d, d) if cfg.lane_features else None
        self.fuse = Block(cfg, cross=True)
        self.ln_agent = nn.LayerNorm(d)
        scale = torch.tensor(
            [_XY_SCALE, _XY_SCALE, 1, 1, _SPEED_SCALE, _SPEED_SCALE, _SIZE_SCALE, _SIZE_SCALE]
        )
        a_scale = torch.ones(cfg.agent_features)
        a_scale[: min(8, cfg.agent_features)] = scale[: min(8, cfg.agent_features)]
        m_scale = torch.ones(cfg.map_features)
        m_scale[: min(2, cfg.map_features)] = _XY_SCALE
        self.register_buffer("agent_scale", a_scale, persistent=False)
        self.register_buffer("map_scale", m_scale, persistent=False)

    def forward(self, inputs: ModelInputs) -> tuple[Tensor, Tensor, Tensor]:
        """-> memory (B, L, D), memory_valid (B, L) bool, agent_emb (B, A, D)."""
        cfg = self.cfg
        A = cfg.num_modeled
        B, N, H, _ = inputs.agent_feat.shape
        dev = inputs.agent_feat.device

        # Agents: per-step MLP + step embedding, max-pooled over valid steps -> (B, N, D).
        steps = torch.arange(cfg.history_len - H, cfg.history_len, device=dev)  # current last
        a = self.agent_mlp(inputs.agent_feat / self.agent_scale) + self.step_emb(steps)
        a = self.agent_out(_masked_max(a, inputs.agent_valid, dim=2))  # (B, N, D)
        agent_ok = inputs.agent_valid.any(dim=2)  # (B, N)
        kind = (torch.arange(N, device=dev) < A).long()  # (N,) 1 for the modeled slots
        a = a + self.type_emb(kind)

        # Map: two-stage PointNet over the valid points -> (B, M, D).
        p = self.map_mlp1(inputs.map_feat / self.map_scale)  # (B, M, P, D)
        g = _masked_max(p, inputs.map_valid, dim=2)  # (B, M, D)
        h2 = self.map_point2(p) + self.map_global2(g).unsqueeze(2)  # (B, M, P, D)
        p = self.map_out2(F.gelu(self.map_norm2(h2)))
        poly = _masked_max(p, inputs.map_valid, dim=2) + self.type_emb.weight[2]  # (B, M, D)
        poly_ok = inputs.map_valid.any(dim=2)  # (B, M)

        tokens = torch.cat([a, poly], dim=1)  # (B, N + M, D)
        tokens_ok = torch.cat([agent_ok, poly_ok], dim=1)  # (B, N + M)
        tokens = tokens * tokens_ok.unsqueeze(-1).to(tokens.dtype)

        lat = self.latents.unsqueeze(0).expand(B, -1, -1)  # (B, L, D)
        lat = self.read(lat, AttnMask.build(tokens_ok[:, None, None, :]), tokens)
        for layer in self.layers:
            lat = layer(lat, AttnMask.dense())  # latents are always valid
        memory = self.ln_mem(lat)  # (B, L, D)
        memory_valid = torch.ones(memory.shape[:2], dtype=torch.bool, device=dev)  # (B, L)

        # Modeled agents: their token + current pose, refined by one read of the memory.
        mod_ok = inputs.start_valid[:, :A]  # (B, A)
        h = inputs.start_heading[:, :A]
        pose = torch.cat(
            [inputs.start_xy[:, :A] / _XY_SCALE, torch.cos(h)[..., None], torch.sin(h)[..., None]],
            dim=-1,
        )  # (B, A, 4)
        q = a[:, :A] + self.pose_mlp(pose)
        graph = cfg.lane_geometry == "graph" and (
            self.lead_mlp is not None or self.lane_mlp is not None
        )
        lead_f, lane_f = self._graph_features(inputs) if graph else (None, None)
        if self.nbr_mlp is not None or self.lead_mlp is not None:
            rel, ok = self._relative(inputs)
            if self.nbr_mlp is not None:
                q = q + _masked_max(self.nbr_mlp(rel), ok, dim=2)
            if self.lead_mlp is not None:
                if lead_f is None:
                    lead_f = lead_features(rel, ok, inputs.agent_feat[:, : cfg.num_modeled, -1, 6])
                q = q + self.lead_mlp(lead_f)
        if self.lane_mlp is not None:
            q = q + self.lane_mlp(lane_f if lane_f is not None else self._lane(inputs))
        q = q * mod_ok.unsqueeze(-1).to(a.dtype)
        if cfg.fuse_tokens:
            src = torch.cat([memory, tokens], dim=1)  # (B, L + N + M, D)
            src_ok = torch.cat([memory_valid, tokens_ok], dim=1)
            agent_emb = self.ln_agent(self.fuse(q, AttnMask.build(src_ok[:, None, None, :]), src))
        else:
            agent_emb = self.ln_agent(self.fuse(q, AttnMask.dense(), memory))
        return memory, memory_valid, agent_emb

    def _neighbours(self, inputs: ModelInputs) -> Tensor:
        """(B, A, D): max over the other valid agents n of MLP(state of n relative to a)."""
        assert self.nbr_mlp is not None
        rel, ok = self._relative(inputs)
        return _masked_max(self.nbr_mlp(rel), ok, dim=2)

    def _lead(self, inputs: ModelInputs) -> Tensor:
        """(B, A, LEAD_FEATURES): the lead features of each modeled agent (before the MLP)."""
        if self.cfg.lane_geometry == "graph":
            return self._graph_features(inputs)[0]
        rel, ok = self._relative(inputs)
        return lead_features(rel, ok, inputs.agent_feat[:, : self.cfg.num_modeled, -1, 6])

    def _lane(self, inputs: ModelInputs) -> Tensor:
        """(B, A, LANE_FEATURES): the lane features of each modeled agent (before the MLP)."""
        if self.cfg.lane_geometry == "graph":
            return self._graph_features(inputs)[1]
        A = self.cfg.num_modeled
        return lane_features(
            inputs.map_feat, inputs.map_valid, inputs.start_xy[:, :A], inputs.start_heading[:, :A]
        )

    def _graph_features(self, inputs: ModelInputs) -> tuple[Tensor, Tensor]:
        """Lead and lane features of the modeled agents under lane_geometry="graph"."""
        return graph_features(inputs, self.cfg.num_modeled, self.cfg.map_kinds)

    def _relative(self, inputs: ModelInputs) -> tuple[Tensor, Tensor]:
        """Every agent n's state at t0 relative to each modeled agent a, in a's heading frame:
        rel (B, A, N, NEIGHBOUR_FEATURES) scaled, ok (B, A, N) bool (n valid and not a)."""
        A = self.cfg.num_modeled
        cur = inputs.agent_feat[:, :, -1]  # (B, N, F) at t0: x, y, cos, sin, vx, vy, len, wid
        me = cur[:, :A, None]  # (B, A, 1, F)
        other = cur[:, None]  # (B, 1, N, F)
        c, s = me[..., 2], me[..., 3]  # (B, A, 1) heading of a
        dx, dy = other[..., 0] - me[..., 0], other[..., 1] - me[..., 1]  # (B, A, N)
        dvx, dvy = other[..., 4] - me[..., 4], other[..., 5] - me[..., 5]
        oc, os_ = other[..., 2], other[..., 3]
        rel = torch.stack(
            [
                (c * dx + s * dy) / _XY_SCALE,  # ahead (+) / behind in a's frame
                (-s * dx + c * dy) / _XY_SCALE,  # left (+) / right
                (c * dvx + s * dvy) / _SPEED_SCALE,  # closing speed (negative: n is slower)
                (-s * dvx + c * dvy) / _SPEED_SCALE,
                c * oc + s * os_,  # cos / sin of n's heading relative to a's
                c * os_ - s * oc,
                other[..., 6].expand_as(dx) / _SIZE_SCALE,
                other[..., 7].expand_as(dx) / _SIZE_SCALE,
            ],
            dim=-1,
        )  # (B, A, N, NEIGHBOUR_FEATURES)
        N = cur.shape[1]
        here = inputs.start_valid & inputs.agent_valid[:, :, -1]  # (B, N) state at t0 is real
        ok = here[:, None, :] & (  # (B, A, N): valid and not a itself
            torch.arange(N, device=cur.device)[None, :]
            != torch.arange(A, device=cur.device)[:, None]
        )
        return rel, ok


def graph_features(inputs: ModelInputs, num_modeled: int, map_kinds: str) -> tuple[Tensor, Tensor]:
    """(lead (B, A, LEAD_FEATURES), lane (B, A, LANE_FEATURES)) of the A modeled agents on the
    lane graph of the window's map (`motionlm.lanes`), in the layouts of `lead_features` and
    `lane_features`: the lead along my lane (band fallback off lanes); the lane found, my
    signed offset from it / 2 m, sin / cos of my heading minus the lane's, the road-edge
    distances left / right / 5 m and their found flags."""
    A = num_modeled
    wl = lanes.window_lane_lead(
        inputs.agent_feat,
        inputs.agent_valid,
        inputs.start_valid,
        inputs.map_feat,
        inputs.map_valid,
        A,
        map_kinds,
    )
    lead, m, heading, is_edge = wl.lead, wl.match, wl.heading, wl.is_edge
    cur = inputs.agent_feat[:, :, -1].float()  # (B, N, F) at t0
    mf = inputs.map_feat.float()
    present = lead.present.to(cur.dtype)
    gap_m = torch.where(
        lead.present,
        lead.gap.clamp(0.0, LEAD_NONE_GAP),
        torch.full_like(lead.gap, LEAD_NONE_GAP),
    )
    inv_ttc = lead.closing.clamp_min(0.0) / gap_m.clamp_min(geometry.INV_TTC_MIN_GAP)
    inv_ttc = inv_ttc.clamp(0.0, geometry.INV_TTC_MAX) * present
    lead_f = torch.stack(
        [
            present,
            gap_m / _XY_SCALE,
            lead.closing / _SPEED_SCALE,
            inv_ttc,
            lead.lateral / LEAD_LANE_HALF_WIDTH,
        ],
        dim=-1,
    )
    found = m.on_lane[:, :A].to(cur.dtype)
    err = heading[:, :A] - m.lane_heading[:, :A]
    left, right, has_l, has_r = lanes.edge_distances(
        cur[:, :A, 0:2], heading[:, :A], mf[..., 0:2], inputs.map_valid, is_edge
    )
    lane_f = torch.stack(
        [
            found,
            m.offset[:, :A] / 2.0,
            torch.sin(err) * found,
            torch.cos(err) * found,
            left / 5.0,
            right / 5.0,
            has_l.to(cur.dtype),
            has_r.to(cur.dtype),
        ],
        dim=-1,
    )
    dt = inputs.agent_feat.dtype
    return lead_f.to(dt), lane_f.to(dt)


def lane_features(
    map_feat: Tensor,  # (B, M, P, MAP_FEATURES) window frame, one-hot kinds
    map_valid: Tensor,  # (B, M, P) bool
    xy: Tensor,  # (B, A, 2) the modeled agents' positions at t0, window frame
    heading: Tensor,  # (B, A) their headings
) -> Tensor:
    """(B, A, LANE_FEATURES) for each agent a: [lane found, signed lateral offset from the
    nearest lane-centre point / 2 m (+ = left of the lane's direction), sin and cos of a's
    heading minus the lane's, distance to the nearest solid-line point on a's left / right
    within +-LANE_EDGE_REACH m along its heading / 5 m (LANE_EDGE_NONE when none), left /
    right edge found]. When no lane centre is found its three features are 0."""
    B, M, P, _ = map_feat.shape
    pts = map_feat[..., 0:2].reshape(B, 1, M * P, 2)  # (B, 1, MP, 2)
    dirs = map_feat[..., 2:4].reshape(B, 1, M * P, 2)
    valid = map_valid.reshape(B, 1, M * P)
    centre = valid & (map_feat[..., _MAP_CENTRE_COL].reshape(B, 1, M * P) > 0.5)
    solid = valid & (map_feat[..., _MAP_SOLID_COL].reshape(B, 1, M * P) > 0.5)
    d = xy[:, :, None, :] - pts  # (B, A, MP, 2): agent minus point
    dist2 = (d * d).sum(-1)
    big = torch.full_like(dist2, 1e8)
    _, idx = torch.where(centre, dist2, big).min(dim=2, keepdim=True)  # (B, A, 1)
    found = centre.expand_as(dist2).any(dim=2).to(map_feat.dtype)  # (B, A)
    dv = torch.gather(d, 2, idx[..., None].expand(-1, -1, 1, 2)).squeeze(2)  # (B, A, 2)
    dd = torch.gather(dirs.expand(B, xy.shape[1], M * P, 2), 2, idx[..., None].expand(-1, -1, 1, 2))
    dd = dd.squeeze(2)
    offset = (dd[..., 0] * dv[..., 1] - dd[..., 1] * dv[..., 0]) * found  # cross(dir, a - q)
    err = heading - torch.atan2(dd[..., 1], dd[..., 0])
    err_sin, err_cos = torch.sin(err) * found, torch.cos(err) * found
    c, s = torch.cos(heading)[..., None], torch.sin(heading)[..., None]  # (B, A, 1)
    lon = -(c * d[..., 0] + s * d[..., 1])  # (B, A, MP) point ahead (+) of a
    lat = -(-s * d[..., 0] + c * d[..., 1])  # point left (+) of a
    near = solid & (lon.abs() < LANE_EDGE_REACH)
    none = torch.full_like(lat, LANE_EDGE_NONE)
    left = torch.where(near & (lat > 0), lat, none).amin(dim=2).clamp(max=LANE_EDGE_NONE)
    right = torch.where(near & (lat <= 0), -lat, none).amin(dim=2).clamp(max=LANE_EDGE_NONE)
    has_l = (near & (lat > 0)).any(dim=2).to(map_feat.dtype)
    has_r = (near & (lat <= 0)).any(dim=2).to(map_feat.dtype)
    return torch.stack(
        [found, offset / 2.0, err_sin, err_cos, left / 5.0, right / 5.0, has_l, has_r], dim=-1
    )


def lead_in_lane(rel: Tensor, ok: Tensor, own_length: Tensor) -> tuple[Tensor, ...]:
    """The lead of each modeled agent a as `motionlm.geometry.find_lead` defines it, in torch
    (it runs inside the exported graph). `rel`, `ok` as `SceneEncoder._relative`; own_length
    (B, A) metres. -> index (B, A, 1) (any slot where there is no lead), present (B, A) 0 / 1,
    bumper gap (B, A, 1) (1e4 where none), closing speed (B, A), lateral offset (B, A)."""
    ahead = rel[..., 0] * _XY_SCALE  # (B, A, N) metres along a's heading
    lateral = rel[..., 1] * _XY_SCALE
    gap = geometry.bumper_gap(ahead, own_length[..., None], rel[..., 6] * _SIZE_SCALE)
    cand = geometry.ahead_in_lane(ahead, lateral, ok)  # (B, A, N) candidate leads
    g = torch.where(cand, gap, torch.full_like(gap, 1e4))
    gmin, idx = g.min(dim=2, keepdim=True)  # (B, A, 1)
    present = cand.any(dim=2).to(rel.dtype)  # (B, A)
    closing = -torch.gather(rel[..., 2], 2, idx).squeeze(2) * _SPEED_SCALE * present
    lat = torch.gather(lateral, 2, idx).squeeze(2) * present
    return idx, present, gmin, closing, lat


def lead_features(rel: Tensor, ok: Tensor, own_length: Tensor) -> Tensor:
    """(B, A, LEAD_FEATURES) of the lead of each modeled agent a (`lead_in_lane`):
    [present, bumper gap / 20 m (LEAD_NONE_GAP when none), closing speed / 20 m/s (positive: a
    is faster), inverse time to collision (geometry.inverse_ttc: closing / gap, 1/s, clipped to
    [0, 3]), lateral offset / 2 m]. `rel`, `ok` as `SceneEncoder._relative`; own_length (B, A)
    metres."""
    _, present, gmin, closing, lat = lead_in_lane(rel, ok, own_length)
    gap_m = torch.where(
        present > 0,
        gmin.squeeze(2).clamp(0.0, LEAD_NONE_GAP),
        torch.full_like(present, LEAD_NONE_GAP),
    )
    inv_ttc = closing.clamp_min(0.0) / gap_m.clamp_min(geometry.INV_TTC_MIN_GAP)
    inv_ttc = inv_ttc.clamp(0.0, geometry.INV_TTC_MAX) * present
    return torch.stack(
        [present, gap_m / _XY_SCALE, closing / _SPEED_SCALE, inv_ttc, lat / LEAD_LANE_HALF_WIDTH],
        dim=-1,
    )


# --------------------------------------------------------------------------------------------
# Joint decoder
# --------------------------------------------------------------------------------------------


class DecoderBlock(nn.Module):
    """Pre-LN: causal self-attention (with an optional KV prefix), cross-attention, FFN."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.ln_self = nn.LayerNorm(d)
        self.self_attn = Attention(d, cfg.num_heads, cfg.dropout)
        self.ln_cross = nn.LayerNorm(d)
        self.cross_attn = Attention(d, cfg.num_heads, cfg.dropout)
        self.ln_ffn = nn.LayerNorm(d)
        self.ffn = MLP(d, cfg.ffn_mult * d, d)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(
        self,
        x: Tensor,  # (B, Sq, D)
        self_mask: AttnMask,  # (B, 1, Sq, S + Sq)
        k_past: Tensor,  # (B, h, S, dh)
        v_past: Tensor,  # (B, h, S, dh)
        cross_k: Tensor,  # (B, h, L, dh)
        cross_v: Tensor,  # (B, h, L, dh)
        mem_mask: AttnMask,  # (B, 1, 1, L)
        cache_len: int | None = None,
        explicit: bool = False,  # masked_sdpa's explicit form (export)
        rollouts: int | None = None,  # set: cross_k / cross_v / mem_mask per scene, see below
    ) -> tuple[Tensor, Tensor, Tensor]:
        """cache_len None: the cache is k_past/v_past and grows by concatenation (export).
        cache_len S: k_past/v_past are preallocated (B, h, S_max, dh) buffers holding S
        positions; the new ones are written in place (sampling: no O(T^2) copies).

        rollouts = R: x has B * R rows, R rollouts of each of the B scenes of cross_k /
        cross_v / mem_mask (scene-major: scene b's rows are b*R .. b*R+R-1). The
        cross-attention then runs once per scene over all its R * Sq queries: the same
        result as repeating the memory R times, in fewer, larger matmuls (export)."""
        h = self.ln_self(x)
        k_new, v_new = self.self_attn.kv(h)
        if cache_len is None:
            k = torch.cat([k_past, k_new], dim=2)  # (B, h, S + Sq, dh)
            v = torch.cat([v_past, v_new], dim=2)
        else:
            end = cache_len + k_new.shape[2]
            k_past[:, :, cache_len:end] = k_new
            v_past[:, :, cache_len:end] = v_new
            k, v = k_past[:, :, :end], v_past[:, :, :end]  # views into the buffers
        x = x + self.drop(self.self_attn.attend(self.self_attn.q(h), k, v, self_mask, explicit))
        h = self.ln_cross(x)
        if rollouts is not None:  # (B * R, Sq, D) -> (B, R * Sq, D): a scene's rows together
            # Through 1-D with explicit sizes: a direct reshape between the symbolic batch
            # sizes makes torch.export guard on B != B * R, which R = 1 then fails.
            h = h.reshape(-1).view(cross_k.shape[0], rollouts * h.shape[1], h.shape[2])
        att = self.cross_attn.attend(self.cross_attn.q(h), cross_k, cross_v, mem_mask, explicit)
        if rollouts is not None:
            att = att.reshape(-1).view(x.shape)  # back to (B * R, Sq, D)
        x = x + self.drop(att)
        x = x + self.drop(self.ffn(self.ln_ffn(x)))
        return x, k, v


class JointDecoder(nn.Module):
    """Token + time + agent embeddings -> blocked-staircase transformer -> logits."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.tok_emb = nn.Embedding(cfg.vocab_size + 1, d)  # last row = BOS
        self.time_emb = nn.Embedding(cfg.future_tokens, d)
        self.slot_emb = nn.Embedding(cfg.max_agents, d)
        self.layers = nn.ModuleList(DecoderBlock(cfg) for _ in range(cfg.dec_layers))
        self.ln_out = nn.LayerNorm(d)
        self.head = nn.Linear(d, cfg.vocab_size)

    def cross_kv(self, memory: Tensor) -> tuple[Tensor, Tensor]:
        """Per-layer cross-attention K/V of the memory: (layers, B, h, L, dh) each."""
        kv = [blk.cross_attn.kv(memory) for blk in self.layers]
        return torch.stack([k for k, _ in kv]), torch.stack([v for _, v in kv])

    def empty_cache(self, batch: int, device: torch.device, dtype: torch.dtype):
        """An S = 0 self-attention cache: (layers, B, h, 0, dh) twice."""
        cfg = self.cfg
        shape = (cfg.dec_layers, batch, cfg.num_heads, 0, cfg.d_model // cfg.num_heads)
        z = torch.zeros(shape, device=device, dtype=dtype)
        return z, z

    def run(
        self,
        in_tokens: Tensor,  # (B, A, t) int64: inputs of steps t0 .. t0 + t - 1
        t0: Tensor,  # () int64: step index of the first input column
        agent_emb: Tensor,  # (B, A, D)
        agent_valid: Tensor,  # (B, A) bool
        in_valid: Tensor | None,  # (B, A, t) bool: input token valid (teacher forcing) or None
        cross_k: Tensor,  # (layers, B, h, L, dh)
        cross_v: Tensor,
        memory_valid: Tensor,  # (B, L) bool
        k_cache: Sequence[Tensor],  # per layer (B, h, S, dh), S = t0 * A (a stacked tensor works)
        v_cache: Sequence[Tensor],
        cache_len: int | None = None,  # set: k/v_cache are preallocated buffers holding S
        dense: bool = False,  # caller guarantees agent_valid and memory_valid are all True
        explicit: bool = False,  # spelled-out attention (export; see masked_sdpa)
        rollouts: int | None = None,  # set: cross_k / cross_v / memory_valid per scene
    ) -> tuple[Tensor, list[Tensor], list[Tensor]]:
        """-> logits (B, A, t, V) float32 and the per-layer caches grown to S + t*A positions.
        With the defaults these are pure tensor ops (what export traces); `cache_len` and
        `dense` are the sampler's fast path (in-place buffers, no mask when none is needed)."""
        A, t = in_tokens.shape[1:]
        dev = in_tokens.device
        steps = t0 + torch.arange(t, device=dev)  # (t,)
        agent_term = agent_emb + self.slot_emb.weight[:A]  # (B, A, D)
        x = (
            self.tok_emb(in_tokens) + self.time_emb(steps)[None, None] + agent_term[:, :, None, :]
        )  # (B, A, t, D)
        x = rearrange(x, "b a t d -> b (t a) d")  # step-major: position = t * A + a

        # Blocked staircase mask over [cache | new]: key step <= query step (+ same agent).
        S = k_cache[0].shape[2] if cache_len is None else cache_len
        kpos = torch.arange(S + t * A, device=dev)  # (Sk,)
        qpos = S + torch.arange(t * A, device=dev)  # (Sq,)
        one_step = t == 1 and not self.cfg.marginal
        key_ok = agent_valid[:, kpos % A]  # (B, Sk)
        if in_valid is not None:
            new_ok = rearrange(in_valid, "b a t -> b (t a)")
            key_ok = key_ok & torch.cat([torch.ones_like(key_ok[:, :S]), new_ok], dim=1)
        if dense and in_valid is None and one_step:
            self_mask = AttnMask.dense()  # one step, all agents valid: nothing is masked
        elif one_step:
            # One step after a cache of whole steps: every key is at or before the query's
            # step, so only key validity masks: (B, 1, 1, Sk), shared by the A queries (a
            # third fewer nodes in an exported step than the staircase below).
            self_mask = AttnMask.build(key_ok[:, None, None, :])
        else:
            allowed = (kpos // A)[None, :] <= (qpos // A)[:, None]  # (Sq, Sk)
            if self.cfg.marginal:
                allowed = allowed & ((kpos % A)[None, :] == (qpos % A)[:, None])
            self_mask = AttnMask.build((allowed[None] & key_ok[:, None, :]).unsqueeze(1))
        mem_mask = AttnMask.dense() if dense else AttnMask.build(memory_valid[:, None, None, :])
        if explicit:  # the additive masks once for all layers
            self_mask, mem_mask = self_mask.with_bias(x.dtype), mem_mask.with_bias(x.dtype)

        ks, vs = [], []
        for i, blk in enumerate(self.layers):
            x, k, v = blk(
                x,
                self_mask,
                k_cache[i],
                v_cache[i],
                cross_k[i],
                cross_v[i],
                mem_mask,
                cache_len,
                explicit,
                rollouts,
            )
            ks.append(k)
            vs.append(v)
        logits = self.head(self.ln_out(x)).float()  # (B, t*A, V)
        if t == 1:  # positions are the agents: no transpose (an exported step's last copy)
            return logits.unsqueeze(2), ks, vs
        logits = rearrange(logits, "b (t a) v -> b a t v", a=A)
        return logits, ks, vs


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------


class MotionLM(nn.Module):
    """Scene encoder + joint decoder. `forward` for teacher-forced training, `sample` for
    rollouts, `encode` / `decode_step` as the pure-tensor pieces export traces."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = SceneEncoder(cfg)
        self.decoder = JointDecoder(cfg)
        self.apply(self._init_weights)
        log.info("MotionLM: %.2fM parameters (%s)", self.num_parameters() / 1e6, cfg)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=0.02)

    @property
    def bos_id(self) -> int:
        """The input id of step 0 (one past the motion vocabulary)."""
        return self.cfg.vocab_size

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def num_parameters(self, trainable_only: bool = False) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    # ---- pure-tensor pieces (export) ----------------------------------------------------

    def encode(self, inputs: ModelInputs) -> tuple[Tensor, Tensor, Tensor]:
        """-> memory (B, L, D), memory_valid (B, L) bool, agent_emb (B, A, D)."""
        inputs.check(self.cfg)
        with autocast(inputs.agent_feat.device):
            return self.encoder(inputs)

    def decode_step(
        self,
        step_tokens: Tensor,  # (B, A) int64: previous step's tokens, or bos_id at t = 0
        t: Tensor | int,  # step index (S = t * A)
        agent_emb: Tensor,  # (B, A, D)
        memory: Tensor,  # (B, L, D)
        memory_valid: Tensor,  # (B, L) bool
        k_cache: Tensor,  # (layers, B, h, S, dh)
        v_cache: Tensor,  # (layers, B, h, S, dh)
        agent_valid: Tensor | None = None,  # (B, A) bool; None = all valid
    ) -> tuple[Tensor, Tensor, Tensor]:
        """One decoding step for all A agents -> logits (B, A, V) float32, new_k, new_v
        (layers, B, h, S + A, dh). Cross K/V are recomputed from `memory` here."""
        ck, cv = self.decoder.cross_kv(memory)
        if agent_valid is None:
            agent_valid = torch.ones(step_tokens.shape, dtype=torch.bool, device=memory.device)
        t0 = torch.as_tensor(t, dtype=torch.long, device=step_tokens.device).reshape(())
        logits, k, v = self.decoder.run(
            step_tokens[:, :, None],
            t0,
            agent_emb,
            agent_valid,
            None,
            ck,
            cv,
            memory_valid,
            k_cache,
            v_cache,
        )
        return logits[:, :, 0], torch.stack(k), torch.stack(v)

    # ---- training -----------------------------------------------------------------------

    def _check_tokens(self, tokens: Tensor, token_valid: Tensor, B: int) -> None:
        cfg = self.cfg
        if tokens.ndim != 3 or tokens.shape[0] != B or tokens.shape[1] != cfg.num_modeled:
            raise ModelInputError(
                f"tokens must be (B={B}, A={cfg.num_modeled}, T), got {tuple(tokens.shape)}"
            )
        if tokens.shape[2] > cfg.future_tokens:
            raise ModelInputError(
                f"tokens has T={tokens.shape[2]} > ModelConfig.future_tokens={cfg.future_tokens}"
            )
        if tuple(token_valid.shape) != tuple(tokens.shape):
            raise ModelInputError(
                f"token_valid shape {tuple(token_valid.shape)} != tokens shape "
                f"{tuple(tokens.shape)}"
            )
        bad = token_valid & ((tokens < 0) | (tokens >= cfg.vocab_size))
        if bool(bad.any()):
            raise ModelInputError(
                f"tokens: valid token ids must be in [0, vocab_size={cfg.vocab_size}), "
                f"got min {int(tokens[token_valid].min())} max {int(tokens[token_valid].max())}"
            )

    def forward(
        self,
        inputs: ModelInputs,
        tokens: Tensor,  # (B, A, T) int64: targets (and, shifted, the inputs)
        token_valid: Tensor,  # (B, A, T) bool
        label_smoothing: float = 0.0,
        loss_weight: Tensor | None = None,  # (B, A) per-agent loss weight
        target_tokens: Tensor | None = None,  # (B, A, T): targets != inputs (CAT-K), optional
    ) -> tuple[Tensor, Tensor]:
        """Teacher-forced logits (B, A, T, V) float32 and the mean next-token cross-entropy
        over valid targets (weighted per agent if `loss_weight` is given)."""
        B = inputs.batch_size
        token_valid = token_valid.to(torch.bool)
        self._check_tokens(tokens, token_valid, B)
        targets = tokens if target_tokens is None else target_tokens
        if target_tokens is not None:
            self._check_tokens(target_tokens, token_valid, B)
        A = tokens.shape[1]
        dev = tokens.device
        memory, memory_valid, agent_emb = self.encode(inputs)
        safe = torch.where(token_valid, tokens, torch.zeros_like(tokens)).long()
        bos = torch.full((B, A, 1), self.bos_id, dtype=torch.long, device=dev)
        in_tokens = torch.cat([bos, safe[:, :, :-1]], dim=2)  # (B, A, T)
        in_valid = torch.cat(
            [torch.ones_like(token_valid[:, :, :1]), token_valid[:, :, :-1]], dim=2
        )
        agent_valid = inputs.start_valid[:, :A]
        with autocast(dev):
            ck, cv = self.decoder.cross_kv(memory)
            k0, v0 = self.decoder.empty_cache(B, dev, ck.dtype)
            logits, _, _ = self.decoder.run(
                in_tokens,
                torch.zeros((), dtype=torch.long, device=dev),
                agent_emb,
                agent_valid,
                in_valid,
                ck,
                cv,
                memory_valid,
                k0,
                v0,
            )
        safe_t = torch.where(token_valid, targets, torch.zeros_like(targets)).long()
        ce = F.cross_entropy(
            rearrange(logits, "b a t v -> b v a t"),
            safe_t,
            reduction="none",
            label_smoothing=label_smoothing,
        )  # (B, A, T)
        w = token_valid.to(ce.dtype)
        if loss_weight is not None:
            if tuple(loss_weight.shape) != (B, A):
                raise ModelInputError(
                    f"loss_weight must be (B={B}, A={A}), got {tuple(loss_weight.shape)}"
                )
            w = w * loss_weight.to(ce.dtype)[:, :, None]
        loss = (ce * w).sum() / w.sum().clamp_min(1e-8)
        return logits, loss

    # ---- sampling -----------------------------------------------------------------------

    @torch.no_grad()
    def sample(
        self,
        inputs: ModelInputs,
        num_rollouts: int,
        generator: torch.Generator | Sequence[torch.Generator],
        temperature: float = 1.0,
        top_k: int = 0,
        top_p: float = 1.0,
        use_cache: bool = True,
        num_steps: int | None = None,
    ) -> Tensor:
        """Joint rollouts -> tokens (B, R, A, T) int64. The scene is encoded once and its
        memory repeated R times; T steps of the decoder sample all A agents of a step at once
        (Gumbel-max with the explicit generator, so the same seed gives the same tokens on the
        cached and uncached paths). temperature == 0 is greedy. `use_cache=False` recomputes
        the whole sequence every step (reference path for tests and benchmarks).

        `generator` is one torch.Generator for the whole batch, or a sequence of B, one per
        scene: scene b's noise then comes from generator[b] alone, with the shapes and order
        of a batch-of-one call, so row b of a batched call gives the tokens of
        `sample(scene b, ..., generator[b])` (closed-loop episodes batched at the plan call
        stay identical to sequential ones; tests/test_batched.py)."""
        if num_rollouts < 1:
            raise ModelInputError(f"num_rollouts must be >= 1, got {num_rollouts}")
        if temperature < 0 or top_k < 0 or not 0.0 < top_p <= 1.0:
            raise ModelInputError(
                f"sampling: need temperature >= 0, top_k >= 0, 0 < top_p <= 1; got "
                f"{temperature}, {top_k}, {top_p}"
            )
        cfg = self.cfg
        T = cfg.future_tokens if num_steps is None else int(num_steps)
        if not 1 <= T <= cfg.future_tokens:
            raise ModelInputError(f"num_steps must be in [1, {cfg.future_tokens}], got {T}")
        was_training = self.training
        self.eval()
        try:
            B, R, A = inputs.batch_size, num_rollouts, cfg.num_modeled
            if not isinstance(generator, torch.Generator) and len(generator) != B:
                raise ModelInputError(
                    f"sample: {len(generator)} generators for a batch of {B} scenes "
                    "(one torch.Generator, or one per scene)"
                )
            dev = inputs.agent_feat.device
            memory, memory_valid, agent_emb = self.encode(inputs)
            rep = lambda x: x.repeat_interleave(R, dim=0)  # noqa: E731  (B*R, ...), b*R + r
            memory_valid, agent_emb = rep(memory_valid), rep(agent_emb)
            agent_valid = rep(inputs.start_valid[:, :A])
            with autocast(dev):
                ck, cv = self.decoder.cross_kv(memory)  # (layers, B, h, L, dh)
                ck, cv = ck.repeat_interleave(R, dim=1), cv.repeat_interleave(R, dim=1)
                # Sampler fast path: preallocated cache buffers written in place, and no
                # masks when every agent and latent is valid (decode_step is the export path).
                dense = bool(agent_valid.all()) and bool(memory_valid.all())
                h, dh = cfg.num_heads, cfg.d_model // cfg.num_heads
                buf = (cfg.dec_layers, B * R, h, T * A, dh)
                k = torch.zeros(buf, device=dev, dtype=ck.dtype)
                v = torch.zeros(buf, device=dev, dtype=ck.dtype)
                bos = torch.full((B * R, A), self.bos_id, dtype=torch.long, device=dev)
                seq = bos[:, :, None]  # (B*R, A, 1) inputs so far
                out = []
                for t in range(T):
                    if use_cache:
                        logits, _, _ = self.decoder.run(
                            seq[:, :, -1:],
                            torch.tensor(t, device=dev),
                            agent_emb,
                            agent_valid,
                            None,
                            ck,
                            cv,
                            memory_valid,
                            k,
                            v,
                            cache_len=t * A,
                            dense=dense,
                        )
                    else:
                        k0, v0 = self.decoder.empty_cache(B * R, dev, ck.dtype)
                        logits, _, _ = self.decoder.run(
                            seq,
                            torch.tensor(0, device=dev),
                            agent_emb,
                            agent_valid,
                            None,
                            ck,
                            cv,
                            memory_valid,
                            k0,
                            v0,
                            dense=dense,
                        )
                    tok = sample_logits(
                        logits[:, :, -1], generator, temperature, top_k, top_p
                    )  # (B*R, A)
                    out.append(tok)
                    seq = torch.cat([seq, tok[:, :, None]], dim=2)
            tokens = torch.stack(out, dim=-1)  # (B*R, A, T)
            return rearrange(tokens, "(b r) a t -> b r a t", r=R)
        finally:
            self.train(was_training)


def filter_logits(logits: Tensor, top_k: int = 0, top_p: float = 1.0) -> Tensor:
    """Set logits outside the top-k and outside the nucleus (smallest set of most likely
    tokens with probability >= top_p; the top token always kept; tokens tied with the
    nucleus' least likely one kept too) to -inf. logits (..., V) float32."""
    V = logits.shape[-1]
    if 0 < top_k < V:
        kth = torch.topk(logits, top_k, dim=-1).values[..., -1:]
        logits = logits.masked_fill(logits < kth, float("-inf"))
    if top_p < 1.0:
        probs = torch.softmax(logits.float(), dim=-1)
        vals = _sorted_desc(probs)  # (..., V)
        before = torch.cumsum(vals, dim=-1) - vals  # mass strictly above each rank
        n = (before < top_p).sum(dim=-1, keepdim=True)  # nucleus size, >= 1
        tau = vals.gather(-1, n - 1)  # smallest probability inside the nucleus
        logits = logits.masked_fill(probs < tau, float("-inf"))  # ties with tau are kept
    return logits


def _sorted_desc(probs: Tensor) -> Tensor:
    """Values of probs (..., V) sorted descending along V. On CPU numpy's (SIMD) sort of the
    values alone is ~20x faster than torch.sort, which also builds indices."""
    if probs.device.type == "cpu":
        ascending = np.sort(probs.detach().numpy(), axis=-1)
        return torch.from_numpy(np.ascontiguousarray(ascending[..., ::-1]))
    return torch.sort(probs, dim=-1, descending=True).values


def sample_logits(
    logits: Tensor,  # (N, ..., V) float32
    generator: torch.Generator | Sequence[torch.Generator],
    temperature: float = 1.0,
    top_k: int = 0,
    top_p: float = 1.0,
) -> Tensor:
    """Token ids (N, ...) int64: argmax when temperature == 0, else Gumbel-max over the
    filtered, tempered logits with noise drawn from `generator` (on logits' device).

    A sequence of G generators splits the N rows into G equal consecutive blocks (scene-major
    rows: block g = scene g's rollouts) and draws block g's noise from generator g with the
    block's shape: the same numbers a call on that block alone with generator g draws."""
    logits = logits.float()
    if temperature == 0:
        return logits.argmax(dim=-1)
    logits = filter_logits(logits / temperature, top_k, top_p)
    u = _uniform_noise(logits.shape, generator, logits.device)
    gumbel = -torch.log(-torch.log(u.clamp(1e-10, 1.0 - 1e-7)))
    return (logits + gumbel).argmax(dim=-1)


def _uniform_noise(
    shape: torch.Size, generator: torch.Generator | Sequence[torch.Generator], device: Any
) -> Tensor:
    """U[0, 1) noise of `shape` from one generator, or block-wise from one per row block."""
    if isinstance(generator, torch.Generator):
        return torch.rand(shape, generator=generator, device=device)
    gens = list(generator)
    if not gens or shape[0] % len(gens):
        raise ModelInputError(
            f"sample_logits: {len(gens)} generators cannot split {shape[0]} rows into equal blocks"
        )
    block = (shape[0] // len(gens), *shape[1:])
    return torch.cat([torch.rand(block, generator=g, device=device) for g in gens])
