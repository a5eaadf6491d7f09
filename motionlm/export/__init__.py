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
`int8_plan` and `motionlm.export.quantize` for the measurements behind it.

Dynamic: B, M, P for the encoder (N is FeatureConfig.num_context); B, R, A (<= max_agents)
and S (including an empty cache, S = 0) for the decoder step. Example
sizes are >= 2 everywhere (sizes 0 and 1 are specialised to constants by torch.export).
Exporting checks the graphs against the eager model on random inputs and the numpy tokenizer
decode against `tokenizer.decode`; any difference above the tolerance is an error, and
nothing is written then (the directory appears complete or not at all).

Normalisation: the graphs take the raw `motionlm.features` window arrays (metres, m/s,
radians in the centre agent's frame at t0); the fixed input scales live inside the encoder.

One module per job (the `motionlm export` command line is `motionlm.cli.export`):

  graphs     EncoderGraph, DecoderStepGraph (the traced modules), graph names, graph_specs
  examples   example inputs for tracing and the parity checks
  tracing    torch.export of both graphs, ONNX conversion, GraphFns of written files, load_pt2
  parity     exported vs eager: encoder, decoder step, rollouts, token decode; check windows
  quantize   int8: the plan, the rewrite, what export.json records
  exporter   export_model: the export directory and its export.json
"""

from motionlm.export.examples import example_batch, example_step, layer_tensors, step_feeds
from motionlm.export.exporter import FORMATS, export_model
from motionlm.export.graphs import (
    ENCODER_INPUTS,
    SCENE_OUTPUTS,
    STEP_SCENE_INPUTS,
    DecoderStepGraph,
    EncoderGraph,
    decoder_inputs,
    encoder_outputs,
    graph_specs,
)
from motionlm.export.parity import (
    check_windows,
    decoder_parity,
    encoder_parity,
    rollout_parity,
    token_decode_parity,
)
from motionlm.export.quantize import (
    INT8_OP_TYPES,
    QUANTIZED_GRAPHS,
    QUANTIZED_MAX_MEAN_TV,
    QuantizationPlan,
    int8_plan,
    quantize_graph,
    quantized_node_names,
)
from motionlm.export.tracing import TracedGraphs, load_pt2, pt2_graph_fn, trace_graphs
from motionlm.runtime import ExportError

__all__ = [
    "ENCODER_INPUTS",
    "FORMATS",
    "INT8_OP_TYPES",
    "QUANTIZED_GRAPHS",
    "QUANTIZED_MAX_MEAN_TV",
    "SCENE_OUTPUTS",
    "STEP_SCENE_INPUTS",
    "DecoderStepGraph",
    "EncoderGraph",
    "ExportError",
    "QuantizationPlan",
    "TracedGraphs",
    "check_windows",
    "decoder_inputs",
    "decoder_parity",
    "encoder_outputs",
    "encoder_parity",
    "example_batch",
    "example_step",
    "export_model",
    "graph_specs",
    "int8_plan",
    "layer_tensors",
    "load_pt2",
    "pt2_graph_fn",
    "quantize_graph",
    "quantized_node_names",
    "rollout_parity",
    "step_feeds",
    "token_decode_parity",
    "trace_graphs",
]
