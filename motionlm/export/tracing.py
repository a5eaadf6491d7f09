"""Tracing and conversion: torch.export programs of the two graphs, ONNX files from them, and
GraphFns that run the written files (onnxruntime, or torch for .pt2) for the parity checks
and `load_pt2`."""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from motionlm.export.examples import example_batch, example_step, layer_tensors
from motionlm.export.graphs import (
    ENCODER_INPUTS,
    STEP_SCENE_INPUTS,
    DecoderStepGraph,
    EncoderGraph,
    decoder_inputs,
)
from motionlm.features import FeatureConfig
from motionlm.runtime import (
    SPEC_FILE,
    ExportedModel,
    ExportError,
    GraphSpec,
    onnx_graph_fn,
    read_spec,
    token_decoder_for,
)

log = logging.getLogger(__name__)

MAX_BATCH = 1 << 16
MAX_CACHE = 1 << 14


def _dynamic_shapes(model_cfg: Any) -> tuple[dict[str, Any], tuple[Any, ...]]:
    from torch.export import Dim

    B = Dim("B", min=1, max=MAX_BATCH)
    # N stays static (= FeatureConfig.num_context): slicing the first A of N agents makes
    # torch.export guard on N != A, which a dynamic N cannot satisfy over its whole range.
    M = Dim("M", min=1, max=4096)
    P = Dim("P", min=3, max=4096)  # the lane graph (motionlm.lanes) specialises P < 3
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
    """GraphFns of the graph files written to `d` (the export's own backend)."""
    if backend == "pt2":
        return {n: pt2_graph_fn(d / g.file, g) for n, g in specs.items()}
    return {n: onnx_graph_fn(d / g.file, g) for n, g in specs.items()}
