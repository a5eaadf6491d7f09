"""int8 quantisation of ONNX graphs (`motionlm export --quantize int8`): which nodes
(`int8_plan`), the rewrite (`quantize_graph`) and what export.json records about it.

What it does: onnxruntime.quantization.quantize_dynamic on the decoder-step graph only,
restricted to INT8_OP_TYPES and to the nodes `int8_plan` names. Each quantised MatMul
becomes DynamicQuantizeLinear (the activation: uint8, asymmetric, one scale for the whole
tensor, computed at every call) -> MatMulInteger (int32) -> Cast / Mul by the two scales;
its constant weight is stored as int8, symmetric, one scale per output column, in the
7-bit range [-64, 64] (reduce_range). Everything else stays float32 (`int8_plan` lists the
weighted nodes left float, with the reason).

Why 7-bit weights: onnxruntime's uint8 x int8 MatMulInteger kernel for x86 CPUs without
VNNI (AVX2, AVX-512 without VNNI) multiplies with vpmaddubsw, which adds two u8 * s8
products into a saturating int16: with full-range int8 weights (255 * 127 * 2 > 32767)
sums clip. Per-channel scales put every column at the full range, so it clips most there:
on an AVX2 CPU a random 16 x 32 MatMul had a relative error of 0.35 per channel (0.012 per
tensor), and the mean TV (the check below) of a d_model=16 decoder with large weights was 0.12 per
channel (0.02 per tensor, 0.014 with 7-bit weights). With weights in [-64, 64] a pair sums
to at most 255 * 64 * 2 = 32640: exact on every kernel, so the parity measured at export
holds on whichever CPU runs the export.

Why the head and the embedding tables stay float (`python -m experiments.quant_probe CKPT DATA
--per-node`, a default-size model pretrained 200 steps on 20 highway scenes, 35 logged
windows): the logits head quantised alone gave a mean TV of 0.0015, every other MatMul
alone <= 0.0005 and all of them together 0.0008; quantising the head did not make a
decoder step measurably faster (3.2 ms either way: one thread, 16 rollouts, AVX2).
quantize_dynamic stores a Gather's table as ONE per-tensor uint8 tensor even with
per_channel=True (its Gather path quantises the table as an activation), and a lookup gains
no speed from it; the tables are small (V + 1 and T rows of D).

A quantised export is checked by what the sampler sees: the next-token distributions of a
few greedy steps, exported encoder + decoder vs eager, must be within a mean total-variation
distance of QUANTIZED_MAX_MEAN_TV, on the random check inputs and, with `check_data`, on logged closing windows
(`motionlm.features.closing_windows`). The encoder stays float32: it runs once per replan
(the decoder step once per token and rollout) and reads raw features; on the model above,
the same recipe applied to the encoder gave a mean TV of 0.014 and a max of 0.31 on the
logged windows, against 0.0008 and 0.0035 for the decoder step's.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

from motionlm.runtime import QUANTIZATIONS, ExportError, GraphSpec

# Bound on a quantised export's mean next-token TV distance to the eager model (rollout_parity).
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
    MatMuls (attention) and other weighted ops stay float (see the module docstring)."""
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
    and the module docstring) and return what was quantised. The written graph is checked: its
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
