"""Export a checkpoint for inference: ONNX (onnxruntime, no torch needed) or torch.export (.pt2).

    motionlm export --model runs/ft --format onnx --out runs/export       # RUN, step or model dir
    motionlm export --model runs/ft --format pt2 --out runs/export-pt2

    from motionlm.export import export_model, load_pt2
    export_model(load_pretrained("runs/ft"), "runs/export", fmt="onnx")
    model = motionlm.runtime.load_exported("runs/export")             # numpy + onnxruntime
    model = load_pt2("runs/export-pt2")                                 # same API, torch programs

An export directory::

    DIR/
      export.json                  format + versions, configs, graph I/O spec, files + sha256
      encoder.onnx | encoder.pt2   ModelInputs fields -> scene tensors (below)
      decoder_step.onnx | .pt2     ONE decoder step with an explicit KV cache
      tokenizer/<name>.npy         the tokenizer's vocabulary tensors (numpy, no pickle)

Graphs (symbolic dims: B scenes or rollout rows, N context agents, M polylines, P points,
A decoded agents, S cached positions = step * A; L latents, D width, h heads, dh head width):

  encoder:      agent_feat (B, N, H, F), agent_valid (B, N, H), map_feat (B, M, P, Fm),
                map_valid (B, M, P), start_xy (B, N, 2), start_heading (B, N), start_valid (B, N)
             -> memory (B, L, D), memory_valid (B, L), agent_emb (B, A, D),
                modeled_valid (B, A) = start_valid[:, :A],
                cross_k_i / cross_v_i (B, h, L, dh) for each decoder layer i: the layer's
                cross-attention keys and values of the memory, computed once per scene instead
                of once per step.
  decoder_step: R rollouts of each of B scenes: step_tokens (B, R, A) int64 (previous
                tokens, or the BOS id at step 0), step () int64, per scene agent_emb
                (B, A, D), modeled_valid (B, A), memory_valid (B, L), cross_k_i / cross_v_i
                (B, h, L, dh); per rollout k_cache_i / v_cache_i (B, R, h, S, dh)
             -> logits (B*R, A, V) float32, new_k_i / new_v_i (B*R, h, S + A, dh): rows,
                scene-major (scene b's rollouts are rows b*R .. b*R+R-1).

One tensor per layer, not a stacked (layers, ...) one (format_version 2): slicing a stacked
cache or cross K/V inside the graph would copy it every step (Split nodes; with a final Concat
that stacks the outputs, a third of a step's kernel time under onnxruntime). The memory's
tensors stay per scene (format_version 3): the step attends each scene's memory once for all
its R rollouts' queries (4 matmuls of R*A rows per layer instead of B*R*h tiny ones) and the
runtime does not repeat them R times.

int8 (`quantize="int8"`, ONNX only): the decoder step's MatMuls with a constant weight, except
the logits head, run as onnxruntime MatMulInteger with int8 weights (symmetric, one scale per
output column, 7-bit range [-64, 64]) and uint8 activations quantised per call (one scale per
tensor). The logits head, the token / time embedding tables (Gather), the attention MatMuls
(activation x activation) and the whole encoder stay float32. export.json
"quantization_details" lists the quantised nodes and the float ones with the reason; see
`int8_plan` and the comment above QUANTIZED_MAX_MEAN_TV for the measurements behind it.

Dynamic: B, M, P for the encoder (N is FeatureConfig.num_context); B, R, A (<= max_agents)
and S (including an empty cache, S = 0) for the decoder step. Example
sizes are >= 2 everywhere (sizes 0 and 1 are specialised to constants by torch.export).
Exporting checks the graphs against the eager model on random inputs and the numpy tokenizer
decode against `tokenizer.decode`; any difference above the tolerance is an error, and
nothing is written then (the directory appears complete or not at all).

Normalisation: the graphs take the raw `motionlm.features` window arrays (metres, m/s,
radians in the centre agent's frame at t0); the fixed input scales live inside the encoder.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import logging
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from motionlm import __version__
from motionlm.config import to_dict
from motionlm.features import FeatureConfig, stack_windows
from motionlm.runtime import (
    EXPORT_FORMAT,
    FORMAT_VERSION,
    QUANTIZATIONS,
    SPEC_FILE,
    ExportedModel,
    ExportError,
    GraphSpec,
    TensorSpec,
    cache_names,
    cross_names,
    make_token_decoder,
    new_cache_names,
    package_versions,
    read_spec,
    sha256_file,
    token_decoder_for,
)

log = logging.getLogger(__name__)

FORMATS = ("onnx", "pt2")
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


MAX_BATCH = 1 << 16
MAX_CACHE = 1 << 14


# --------------------------------------------------------------------------------------------
# The two traced modules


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


def _dynamic_shapes(model_cfg: Any) -> tuple[dict[str, Any], tuple[Any, ...]]:
    from torch.export import Dim

    B = Dim("B", min=1, max=MAX_BATCH)
    # N stays static (= FeatureConfig.num_context): slicing the first A of N agents makes
    # torch.export guard on N != A, which a dynamic N cannot satisfy over its whole range.
    M, P = Dim("M", min=1, max=4096), Dim("P", min=1, max=4096)
    enc = {
        "agent_feat": {0: B},
        "agent_valid": {0: B},
        "map_feat": {0: B, 1: M, 2: P},
        "map_valid": {0: B, 1: M, 2: P},
        "start_xy": {0: B},
        "start_heading": {0: B},
        "start_valid": {0: B},
    }
    A = Dim("A", min=1, max=model_cfg.max_agents)
    S = Dim("S", min=0, max=MAX_CACHE)
    R = Dim("R", min=1, max=MAX_BATCH)  # rollouts per scene
    n = model_cfg.dec_layers
    # Positional, as DecoderStepGraph.forward: the five fixed inputs, then the per-layer ones.
    dec = (
        {0: B, 1: R, 2: A},  # step_tokens
        None,  # step
        {0: B, 1: A},  # agent_emb
        {0: B, 1: A},  # modeled_valid
        {0: B},  # memory_valid
        tuple([{0: B}] * (2 * n) + [{0: B, 1: R, 3: S}] * (2 * n)),  # cross K/V, caches
    )
    return enc, dec


# --------------------------------------------------------------------------------------------
# Backends


def _remainder_scalar(self: Any, other: Any) -> Any:
    """aten.remainder.Scalar whose divisor may be a symbolic size (e.g. `pos % A` with a dynamic
    A): onnxscript's own translation (0.7) only accepts a Python number there."""
    from onnxscript import ir
    from onnxscript.onnx_opset import opset18 as op

    if isinstance(other, int | float):
        other = ir.tensor(other, dtype=self.dtype)
    other = op.CastLike(other, self)
    if self.dtype is not None and self.dtype.is_integer():
        return op.Mod(self, other)  # fmod=0: the sign of the divisor, as Python / torch
    return op.Sub(self, op.Mul(op.Floor(op.Div(self, other)), other))


@dataclasses.dataclass(frozen=True)
class TracedGraphs:
    """The two torch.export programs of a model (dynamic B, M, P / B, R, A, S)."""

    encoder: Any  # torch.export.ExportedProgram
    decoder_step: Any


def trace_graphs(model: nn.Module, features: FeatureConfig) -> TracedGraphs:
    """torch.export the encoder and the decoder step with explicit dynamic dims.

    Example sizes are >= 2 (B=2, R=3, P=4, A=3 or max_agents, S=2*A): torch.export
    specialises example sizes 0 and 1 to constants.
    """
    cfg = model.cfg
    model = model.eval()
    enc_ds, dec_ds = _dynamic_shapes(cfg)
    batch = example_batch(features, cfg, batch=2, points=4)
    enc_args = tuple(torch.from_numpy(batch[n]) for n in ENCODER_INPUTS)
    A = min(3, cfg.max_agents)
    step = example_step(model, batch=2, agents=A, cache=2 * A, rollouts=3)
    n = cfg.dec_layers
    dec_args = (
        *(step[k] for k in ("step_tokens", "step", *STEP_SCENE_INPUTS)),
        *layer_tensors(step["cross_k"]),
        *layer_tensors(step["cross_v"]),
        *layer_tensors(step["k_cache"]),
        *layer_tensors(step["v_cache"]),
    )
    assert len(dec_args) == len(decoder_inputs(n))
    t0 = time.perf_counter()
    with torch.no_grad():
        enc = torch.export.export(EncoderGraph(model).eval(), enc_args, dynamic_shapes=enc_ds)
        dec = torch.export.export(DecoderStepGraph(model).eval(), dec_args, dynamic_shapes=dec_ds)
    log.info("torch.export of encoder + decoder step: %.1f s", time.perf_counter() - t0)
    return TracedGraphs(encoder=enc, decoder_step=dec)


def _onnx_from_program(ep: Any, ins: tuple[str, ...], outs: tuple[str, ...], path: Path) -> None:
    """ExportedProgram -> a single-file ONNX model with these input / output names, checked by
    onnx.checker."""
    import onnx

    prog = torch.onnx.export(
        ep,
        (),
        dynamo=True,
        input_names=list(ins),
        output_names=list(outs),
        optimize=True,
        custom_translation_table={torch.ops.aten.remainder.Scalar: _remainder_scalar},
    )
    prog.save(str(path), external_data=False)
    onnx.checker.check_model(str(path), full_check=True)


def pt2_graph_fn(path: Path, spec: GraphSpec) -> Callable[[dict], dict]:
    """A torch.export program (.pt2) as a GraphFn: numpy arrays in, numpy arrays out."""
    prog = torch.export.load(str(path)).module()
    names = [t.name for t in spec.inputs]
    outs = [t.name for t in spec.outputs]

    def run(feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        with torch.no_grad():
            res = prog(*[torch.from_numpy(np.asarray(feeds[n])) for n in names])
        return {n: r.numpy() for n, r in zip(outs, res)}

    return run


def load_pt2(export_dir: str | Path, verify: bool = True) -> ExportedModel:
    """Load a `--format pt2` export; the same ExportedModel API as `load_exported` (torch)."""
    d = Path(export_dir)
    spec = read_spec(d, verify=verify)
    if spec.backend != "pt2":
        raise ExportError(
            f"{d / SPEC_FILE}: backend is {spec.backend!r}; load_pt2 runs 'pt2' exports "
            "(use motionlm.runtime.load_exported for 'onnx')"
        )
    graphs = {n: pt2_graph_fn(d / g.file, g) for n, g in spec.graphs.items()}
    return ExportedModel(spec, graphs, token_decoder_for(spec, d), d)


def _graph_fns(d: Path, backend: str, specs: dict[str, GraphSpec]) -> dict[str, Callable]:
    if backend == "pt2":
        return {n: pt2_graph_fn(d / g.file, g) for n, g in specs.items()}
    from motionlm.runtime import onnx_graph_fn

    return {n: onnx_graph_fn(d / g.file, g) for n, g in specs.items()}


# --------------------------------------------------------------------------------------------
# Parity checks (run at export time; the tests use the same functions)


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
    return {k: v.detach().cpu().numpy() for k, v in tokenizer.tensors().items()}


# --------------------------------------------------------------------------------------------
# int8 quantisation (`export --quantize int8`)
#
# What it does: onnxruntime.quantization.quantize_dynamic on the decoder-step graph only,
# restricted to INT8_OP_TYPES and to the nodes `int8_plan` names. Each quantised MatMul
# becomes DynamicQuantizeLinear (the activation: uint8, asymmetric, one scale for the whole
# tensor, computed at every call) -> MatMulInteger (int32) -> Cast / Mul by the two scales;
# its constant weight is stored as int8, symmetric, one scale per output column, in the
# 7-bit range [-64, 64] (reduce_range). Everything else stays float32 (`int8_plan` lists the
# weighted nodes left float, with the reason).
#
# Why 7-bit weights: onnxruntime's uint8 x int8 MatMulInteger kernel for x86 CPUs without
# VNNI (AVX2, AVX-512 without VNNI) multiplies with vpmaddubsw, which adds two u8 * s8
# products into a saturating int16: with full-range int8 weights (255 * 127 * 2 > 32767)
# sums clip. Per-channel scales put every column at the full range, so it clips most there:
# on an AVX2 CPU a random 16 x 32 MatMul had a relative error of 0.35 per channel (0.012 per
# tensor), and the mean TV below of a d_model=16 decoder with large weights was 0.12 per
# channel (0.02 per tensor, 0.014 with 7-bit weights). With weights in [-64, 64] a pair sums
# to at most 255 * 64 * 2 = 32640: exact on every kernel, so the parity measured at export
# holds on whichever CPU runs the export.
#
# Why the head and the embedding tables stay float (`python -m experiments.quant_probe CKPT DATA
# --per-node`, a default-size model pretrained 200 steps on 20 highway scenes, 35 logged
# windows): the logits head quantised alone gave a mean TV of 0.0015, every other MatMul
# alone <= 0.0005 and all of them together 0.0008; quantising the head did not make a
# decoder step measurably faster (3.2 ms either way: one thread, 16 rollouts, AVX2).
# quantize_dynamic stores a Gather's table as ONE per-tensor uint8 tensor even with
# per_channel=True (its Gather path quantises the table as an activation), and a lookup gains
# no speed from it; the tables are small (V + 1 and T rows of D).
#
# A quantised export is checked by what the sampler sees: the next-token distributions of a
# few greedy steps, exported encoder + decoder vs eager, must be this close on average (total
# variation), on the random check inputs and, with `check_data`, on logged closing windows
# (`motionlm.features.closing_windows`). The encoder stays float32: it runs once per replan
# (the decoder step once per token and rollout) and reads raw features; on the model above,
# the same recipe applied to the encoder gave a mean TV of 0.014 and a max of 0.31 on the
# logged windows, against 0.0008 and 0.0035 for the decoder step's.
QUANTIZED_MAX_MEAN_TV = 0.03
QUANTIZED_GRAPHS: tuple[str, ...] = ("decoder_step",)
INT8_OP_TYPES: tuple[str, ...] = ("MatMul",)  # with a constant (initializer) weight B
INT8_SCHEME: dict[str, str] = {
    "tool": "onnxruntime.quantization.quantize_dynamic",
    "weights": "int8 symmetric, one scale per output column, range [-64, 64] (reduce_range)",
    "activations": "uint8 asymmetric, one scale per tensor, computed per call",
}
FLOAT_GRAPH_REASONS: dict[str, str] = {
    "encoder": "runs once per replan; int8 on its raw features gave ~19x the decoder's mean TV",
}
HEAD_REASON = "logits head: the largest single TV term, no measurable speed gain"
TABLE_REASON = "embedding table: quantize_dynamic stores it per-tensor uint8; no speed gain"
ATTENTION_REASON = "both inputs are activations (attention): only constant weights quantise"
OTHER_REASON = "op type not in INT8_OP_TYPES"
_QUANT_SUFFIX = "_quant"  # quantize_dynamic names a MatMul's MatMulInteger node NAME_quant
# Ops a logits head's output may pass through on its way to the "logits" graph output.
_PASS_THROUGH = {"Add", "Cast", "Identity", "Reshape", "Squeeze", "Unsqueeze", "Transpose"}


@dataclasses.dataclass(frozen=True)
class QuantizationPlan:
    """What `quantize_graph` quantises in one float ONNX graph: `quantized` (node names, of
    INT8_OP_TYPES) and `float_nodes` (name -> why it stays float) for every MatMul, Gemm,
    Conv and table Gather not quantised; `modules` maps node names to the torch module path
    the exporter recorded (when it did)."""

    op_types: tuple[str, ...]
    quantized: tuple[str, ...]
    float_nodes: dict[str, str]
    modules: dict[str, str]

    def to_json(self) -> dict[str, Any]:
        return {
            "quantized_nodes": list(self.quantized),
            "float_nodes": dict(self.float_nodes),
            "node_modules": dict(self.modules),
        }


def _node_module(node: Any) -> str | None:
    """The torch module path torch.onnx recorded for a node ('model.decoder.head'), if any."""
    for p in node.metadata_props:
        if p.key == "pkg.torch.onnx.name_scopes":
            scopes = [s.strip(" '\"") for s in p.value.strip("[]").split(",")]
            return scopes[-2] if len(scopes) >= 2 and scopes[-2] else None
    return None


def _head_nodes(graph: Any, output: str = "logits") -> set[str]:
    """The MatMul / Gemm nodes that produce `output` through only _PASS_THROUGH ops."""
    producer = {o: n for n in graph.node for o in n.output}
    consts = {i.name for i in graph.initializer}
    found: set[str] = set()
    todo, seen = [output], set()
    while todo:
        name = todo.pop()
        node = producer.get(name)
        if node is None or name in seen:
            continue
        seen.add(name)
        if node.op_type in ("MatMul", "Gemm"):
            found.add(node.name)
        elif node.op_type in _PASS_THROUGH:
            todo.extend(i for i in node.input if i and i not in consts)
    return found


def int8_plan(model: Any) -> QuantizationPlan:
    """The int8 plan of a float `onnx.ModelProto`: the MatMuls with a constant weight except
    the logits head are quantised; the head, embedding-table Gathers, activation x activation
    MatMuls (attention) and other weighted ops stay float (see the comment above)."""
    g = model.graph
    consts = {i.name for i in g.initializer}
    head = _head_nodes(g)
    quantized: list[str] = []
    float_nodes: dict[str, str] = {}
    modules: dict[str, str] = {}
    for n in g.node:
        if n.op_type == "MatMul":
            if n.name in head:
                float_nodes[n.name] = HEAD_REASON
            elif len(n.input) > 1 and n.input[1] in consts:
                quantized.append(n.name)
            else:
                float_nodes[n.name] = ATTENTION_REASON
        elif n.op_type == "Gather" and n.input[0] in consts:
            float_nodes[n.name] = TABLE_REASON
        elif n.op_type in ("Gemm", "Conv"):
            float_nodes[n.name] = HEAD_REASON if n.name in head else OTHER_REASON
        else:
            continue
        module = _node_module(n)
        if module:
            modules[n.name] = module
    if len(set(quantized)) != len(quantized) or any(not q for q in quantized):
        raise ExportError("int8: the graph's MatMul nodes need unique, non-empty names")
    return QuantizationPlan(INT8_OP_TYPES, tuple(quantized), float_nodes, modules)


def quantized_node_names(model: Any) -> set[str]:
    """Names (before quantisation) of the MatMuls a quantize_dynamic graph runs as
    MatMulInteger."""
    return {
        n.name[: -len(_QUANT_SUFFIX)]
        for n in model.graph.node
        if n.op_type == "MatMulInteger" and n.name.endswith(_QUANT_SUFFIX)
    }


def quantize_graph(path: Path, kind: str) -> QuantizationPlan:
    """Replace the float ONNX graph at `path` by its `kind` quantisation (see QUANTIZATIONS
    and the comment above) and return what was quantised. The written graph is checked: its
    MatMulInteger nodes must be exactly the plan's, the float nodes still float ops."""
    if kind != "int8":
        raise ExportError(f"--quantize {kind!r} is not one of {list(QUANTIZATIONS)}")
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    plan = int8_plan(onnx.load(str(path)))
    src = path.with_name(path.stem + ".float32.onnx")
    path.rename(src)
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # quantize_dynamic logs a generic pre-processing hint there
    try:
        quantize_dynamic(
            str(src),
            str(path),
            weight_type=QuantType.QInt8,
            per_channel=True,
            reduce_range=True,
            op_types_to_quantize=list(plan.op_types),
            nodes_to_quantize=list(plan.quantized),
            nodes_to_exclude=sorted(plan.float_nodes),
            extra_options={"MatMulConstBOnly": True, "WeightSymmetric": True},
        )
    finally:
        root.setLevel(level)
        src.unlink(missing_ok=True)
    q = onnx.load(str(path))
    got = quantized_node_names(q)
    ops = {n.name: n.op_type for n in q.graph.node}
    still_float = {
        n for n in plan.float_nodes if ops.get(n) in ("MatMul", "Gather", "Gemm", "Conv")
    }
    if got != set(plan.quantized) or still_float != set(plan.float_nodes):
        raise ExportError(
            f"int8: {path.name} quantised {sorted(got)} and kept {sorted(still_float)} float; "
            f"the plan was {sorted(plan.quantized)} / {sorted(plan.float_nodes)}"
        )
    return plan


# --------------------------------------------------------------------------------------------
# The exporter


def _prepare_out(out: Path) -> None:
    if out.exists():
        if not out.is_dir():
            raise ExportError(f"--out {out} exists and is not a directory")
        if any(out.iterdir()) and not (out / SPEC_FILE).is_file():
            raise ExportError(
                f"--out {out} is a non-empty directory that is not a motionlm export; "
                "refusing to overwrite it"
            )


def export_model(
    pre: Any,
    out_dir: str | Path,
    fmt: str = "onnx",
    tolerance: float = 1e-4,
    check: bool = True,
    traced: TracedGraphs | None = None,
    quantize: str | None = None,
    check_data: str | Path | None = None,
) -> Path:
    """Export a `motionlm.checkpoint.Pretrained` to `out_dir` (written atomically).

    fmt "onnx" (torch.onnx dynamo export + onnx.checker, runs under onnxruntime) or "pt2"
    (torch.export.save). With `check`, the written graphs are reloaded and compared with the
    eager model (max abs diff <= tolerance) and the numpy token decode with the tokenizer's.
    `traced` (from `trace_graphs`) reuses torch.export programs across formats.
    `quantize="int8"` (ONNX only) quantises the decoder step's constant-weight MatMuls except
    the logits head (`int8_plan`, `quantize_graph`; export.json "quantization_details" lists
    the quantised nodes and the float ones with the reason); the encoder stays float32. The
    check is then distributional (`rollout_parity`: mean TV <= QUANTIZED_MAX_MEAN_TV); the
    max abs diffs are reported.
    `check_data` (a dataset directory): also run `rollout_parity` on up to 48 logged closing
    windows of it (keys data_*; bound: the TV limit for int8, `tolerance` on the max TV for
    float graphs). Random check inputs miss what real features do to quantised graphs.
    """
    if fmt not in FORMATS:
        raise ExportError(f"--format {fmt!r} is not one of {list(FORMATS)}")
    if quantize is not None:
        if quantize not in QUANTIZATIONS:
            raise ExportError(f"--quantize {quantize!r} is not one of {list(QUANTIZATIONS)}")
        if fmt != "onnx":
            raise ExportError(f"--quantize {quantize} needs --format onnx (got {fmt!r})")
    out = Path(out_dir)
    _prepare_out(out)
    model = pre.model
    if any(p.device.type != "cpu" for p in model.parameters()):
        model = copy.deepcopy(model).cpu()  # export on CPU; leave the caller's model alone
    model = model.eval()
    cfg, features, tokenizer = pre.model_cfg, pre.features, pre.tokenizer
    if cfg.vocab_size != tokenizer.vocab_size:
        raise ExportError(
            f"model vocab_size={cfg.vocab_size} != tokenizer ({tokenizer.kind}) "
            f"vocab_size={tokenizer.vocab_size}"
        )
    specs = graph_specs(cfg, features, fmt)
    if traced is None:
        traced = trace_graphs(model, features)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp-"))
    try:
        t0 = time.perf_counter()
        plans: dict[str, QuantizationPlan] = {}
        for name, ep in (("encoder", traced.encoder), ("decoder_step", traced.decoder_step)):
            path = tmp / specs[name].file
            if fmt == "onnx":
                g = specs[name]
                _onnx_from_program(
                    ep, tuple(t.name for t in g.inputs), tuple(t.name for t in g.outputs), path
                )
            else:
                torch.export.save(ep, str(path))
            if quantize is not None and name in QUANTIZED_GRAPHS:
                plans[name] = quantize_graph(path, quantize)
        log.info("exported %s graphs in %.1f s", fmt, time.perf_counter() - t0)

        tok_dir = tmp / "tokenizer"
        tok_dir.mkdir()
        tensors = {}
        for name, arr in _numpy_tensors(tokenizer).items():
            np.save(tok_dir / f"{name}.npy", arr, allow_pickle=False)
            tensors[name] = f"tokenizer/{name}.npy"

        checks: dict[str, float] = {}
        if check:
            fns = _graph_fns(tmp, fmt, specs)
            checks["encoder_max_abs_diff"] = max(
                encoder_parity(model, fns["encoder"], example_batch(features, cfg, b, p, s))
                for b, p, s in ((1, 3, 1), (3, 5, 2))
            )
            checks["decoder_step_max_abs_diff"] = max(
                decoder_parity(
                    model, fns["decoder_step"], example_step(model, b, a, s, seed=k, rollouts=r)
                )
                for k, (b, a, s, r) in enumerate(
                    (
                        (1, cfg.num_modeled, 0, 1),
                        (2, cfg.num_modeled, 2 * cfg.num_modeled, 3),
                        (3, 1, 5, 2),
                    )
                )
                if a <= cfg.max_agents
            )
            checks["token_decode_max_abs_diff"] = token_decode_parity(
                tokenizer, T=features.future_tokens
            )
            if quantize is not None:
                e2e = rollout_parity(model, fns, example_batch(features, cfg, 4, 5, 3))
                checks.update(e2e)
            if check_data is not None:
                wins = _check_windows(pre, check_data)
                checks.update(
                    {
                        f"data_{k}": v
                        for k, v in rollout_parity(model, fns, stack_windows(wins)).items()
                    }
                )
                checks["data_windows"] = float(len(wins))
            log.info("parity: %s", checks)
            # Quantised weights: graph max abs diffs are informative only; the TV bound rules.
            limits = {
                k: tolerance
                for k in checks
                if (quantize is None or k.startswith("token")) and not k.startswith("data_")
            }
            if quantize is not None:
                limits["rollout_mean_tv"] = QUANTIZED_MAX_MEAN_TV
                if check_data is not None:
                    limits["data_rollout_mean_tv"] = QUANTIZED_MAX_MEAN_TV
            elif check_data is not None:
                limits["data_rollout_max_tv"] = tolerance
            bad = {k: checks[k] for k, lim in limits.items() if not checks[k] <= lim}
            if bad:
                raise ExportError(
                    f"exported graphs differ from the eager model by more than {tolerance}"
                    + (f" (mean TV {QUANTIZED_MAX_MEAN_TV} for {quantize})" if quantize else "")
                    + f": {bad}"
                )

        files = sorted(p.relative_to(tmp).as_posix() for p in tmp.rglob("*") if p.is_file())
        spec = {
            "format": EXPORT_FORMAT,
            "format_version": FORMAT_VERSION,
            "motionlm_version": __version__,
            "backend": fmt,
            "quantization": quantize,
            "quantized_graphs": list(QUANTIZED_GRAPHS) if quantize else [],
            **(
                {"quantization_details": _quantization_details(quantize, plans, specs)}
                if quantize
                else {}
            ),
            "created_with": {
                "torch": torch.__version__,
                **package_versions(),
                **(
                    {"onnx_opset": _onnx_opset(tmp / specs["encoder"].file)}
                    if fmt == "onnx"
                    else {}
                ),
            },
            "model_config": to_dict(cfg),
            "tokenizer": {"config": tokenizer.to_dict(), "tensors": tensors},
            "feature_config": to_dict(features),
            "decoding": {
                "vocab_size": cfg.vocab_size,
                "bos_token": int(model.bos_id),
                "num_layers": cfg.dec_layers,
                "num_heads": cfg.num_heads,
                "head_dim": cfg.d_model // cfg.num_heads,
                "num_modeled": cfg.num_modeled,
                "future_tokens": cfg.future_tokens,
            },
            "graphs": {n: g.to_json() for n, g in specs.items()},
            "normalisation": (
                "inputs are the raw motionlm.features window arrays (stack_windows): metres, "
                "m/s and radians in the centre agent's frame at t0; masks are bool; the fixed "
                "input scales are inside the encoder graph. Token ids: 0..V-1 motion tokens, "
                "V = BOS (step 0 input). Decoded waypoints are in the window frame; "
                "motionlm.features.from_frame(xy, origin) maps them to the world frame."
            ),
            "parity": checks,
            "source": str(getattr(pre, "path", "") or ""),
            "files": {
                f: {"sha256": sha256_file(tmp / f), "bytes": (tmp / f).stat().st_size}
                for f in files
            },
        }
        (tmp / SPEC_FILE).write_text(json.dumps(spec, indent=2) + "\n")
        tmp.chmod(0o755)  # mkdtemp makes it private
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("wrote %s export to %s", fmt, out)
    return out


def _quantization_details(
    kind: str, plans: dict[str, QuantizationPlan], specs: dict[str, GraphSpec]
) -> dict[str, Any]:
    """export.json "quantization_details": the scheme, and per graph what was quantised."""
    return {
        "kind": kind,
        **INT8_SCHEME,
        "op_types": list(INT8_OP_TYPES),
        "graphs": {name: plan.to_json() for name, plan in plans.items()},
        "float_graphs": {
            name: FLOAT_GRAPH_REASONS.get(name, "not in QUANTIZED_GRAPHS")
            for name in specs
            if name not in plans
        },
    }


def _check_windows(pre: Any, data_dir: str | Path, n: int = 48) -> list:
    """Up to n logged closing windows of a dataset (any windows if it has none)."""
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


def _onnx_opset(path: Path) -> int:
    import onnx

    m = onnx.load(str(path), load_external_data=False)
    return int(next((o.version for o in m.opset_import if o.domain in ("", "ai.onnx")), 0))


# --------------------------------------------------------------------------------------------
# CLI


def add_cli(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="RUN dir, step dir or pretrained_model dir")
    parser.add_argument("--format", choices=FORMATS, default="onnx", dest="fmt")
    parser.add_argument("--out", required=True, help="export directory to write")
    parser.add_argument(
        "--tolerance", type=float, default=1e-4, help="max abs diff allowed vs the eager model"
    )
    parser.add_argument("--no-check", action="store_true", help="skip the parity checks")
    parser.add_argument(
        "--quantize",
        choices=QUANTIZATIONS,
        default=None,
        help="int8: the decoder step's MatMul weights as int8 (onnxruntime dynamic "
        "quantisation; logits head and embedding tables stay float; ONNX only)",
    )
    parser.add_argument(
        "--check-data",
        default=None,
        help="dataset dir: also check parity on its logged closing windows (data_* keys)",
    )


def run_cli(args: argparse.Namespace) -> int:
    from motionlm.checkpoint import load_pretrained

    pre = load_pretrained(args.model)
    out = export_model(
        pre,
        args.out,
        args.fmt,
        args.tolerance,
        check=not args.no_check,
        quantize=args.quantize,
        check_data=args.check_data,
    )
    spec = json.loads((out / SPEC_FILE).read_text())
    total = sum(f["bytes"] for f in spec["files"].values())
    print(f"exported {args.model} -> {out} ({args.fmt}, {total / 1e6:.2f} MB)")
    for k, v in spec["parity"].items():
        print(f"  {k}: {v:.3g}")
    return 0


__all__ = [
    "ENCODER_INPUTS",
    "INT8_OP_TYPES",
    "QUANTIZED_GRAPHS",
    "QUANTIZED_MAX_MEAN_TV",
    "DecoderStepGraph",
    "EncoderGraph",
    "QuantizationPlan",
    "decoder_inputs",
    "decoder_parity",
    "encoder_outputs",
    "encoder_parity",
    "example_batch",
    "example_step",
    "export_model",
    "graph_specs",
    "int8_plan",
    "load_pt2",
    "quantize_graph",
    "quantized_node_names",
    "rollout_parity",
    "token_decode_parity",
    "trace_graphs",
]
