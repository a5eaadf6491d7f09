"""Which nodes of the decoder step carry the int8 error? Mean TV per quantisation variant.

    python -m experiments.quant_probe CKPT DATA [OUT_DIR] [--per-node]

Exports CKPT as float32 ONNX into OUT_DIR (default /tmp/quant_probe), quantises its decoder
step with onnxruntime's `quantize_dynamic` in variants (the export's own recipe,
`motionlm.export.quantize_graph`, among them) and prints, per variant, `rollout_parity`
against the eager model (3 greedy steps, float32 encoder) on the random check inputs
(`example_batch`) and on up to 48 logged closing windows of DATA: mean / max TV and argmax
agreement. `--per-node` adds one variant per constant-weight MatMul, quantised alone.

The variants separate the causes: full-range int8 weights per channel (what quantize_dynamic
does with per_channel=True) against per tensor and against the 7-bit range (reduce_range),
which avoids the int16 saturation of onnxruntime's u8 x s8 kernel on x86 CPUs without VNNI;
MatMuls against the embedding-table Gathers (which quantize_dynamic stores per-tensor uint8);
the logits head quantised or float.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import torch


def main() -> None:
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    from motionlm.checkpoint import load_pretrained
    from motionlm.export import (
        check_windows,
        example_batch,
        export_model,
        graph_specs,
        int8_plan,
        quantize_graph,
        rollout_parity,
    )
    from motionlm.features import stack_windows
    from motionlm.runtime import SPEC_FILE, onnx_graph_fn

    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    per_node = "--per-node" in sys.argv
    ckpt, data = args[0], args[1]
    out = Path(args[2] if len(args) > 2 else "/tmp/quant_probe")
    logging.getLogger().setLevel(logging.ERROR)  # quantize_dynamic's pre-processing hint
    torch.set_num_threads(1)
    pre = load_pretrained(ckpt)
    model = pre.model.eval()
    f32 = out / "float32"
    if not (f32 / SPEC_FILE).is_file():
        export_model(pre, f32, check=False)
    specs = graph_specs(pre.model_cfg, pre.features, "onnx")
    src = f32 / specs["decoder_step"].file
    plan = int8_plan(onnx.load(str(src)))
    head = [n for n, why in plan.float_nodes.items() if why.startswith("logits head")]
    encoder = onnx_graph_fn(f32 / specs["encoder"].file, specs["encoder"])
    inputs = {
        "random": example_batch(pre.features, pre.model_cfg, 4, 5, 3),
        "windows": stack_windows(check_windows(pre, data)),
    }
    s8 = {"weight_type": QuantType.QInt8}
    mm = {"op_types_to_quantize": ["MatMul"]}
    variants: dict[str, dict | None] = {
        "export recipe (quantize_graph)": None,
        "all ops, per channel, 8-bit": {**s8, "per_channel": True},
        "all ops, per tensor, 8-bit": {**s8, "per_channel": False},
        "all ops, per channel, 7-bit": {**s8, "per_channel": True, "reduce_range": True},
        "MatMul, per channel, 7-bit": {**s8, **mm, "per_channel": True, "reduce_range": True},
        "MatMul, per tensor, 7-bit": {**s8, **mm, "per_channel": False, "reduce_range": True},
        "MatMul, per channel, uint8 weights": {
            **mm,
            "weight_type": QuantType.QUInt8,
            "per_channel": True,
        },
        "head only, per channel, 7-bit": {
            **s8,
            **mm,
            "per_channel": True,
            "reduce_range": True,
            "nodes_to_quantize": head,
        },
        "Gather tables only": {**s8, "op_types_to_quantize": ["Gather"]},
    }
    if per_node:
        for n in plan.quantized:
            variants[f"{plan.modules.get(n, n)} alone, 7-bit"] = {
                **s8,
                **mm,
                "per_channel": True,
                "reduce_range": True,
                "nodes_to_quantize": [n],
            }
    work = out / "variants"
    work.mkdir(parents=True, exist_ok=True)
    for i, (name, kw) in enumerate(variants.items()):
        dst = work / f"{i}.onnx"
        if kw is None:
            dst.write_bytes(src.read_bytes())
            quantize_graph(dst, "int8")
        else:
            quantize_dynamic(str(src), str(dst), **kw)
        fns = {"encoder": encoder, "decoder_step": onnx_graph_fn(dst, specs["decoder_step"])}
        cols = []
        for label, batch in inputs.items():
            r = rollout_parity(model, fns, batch)
            cols.append(
                f"{label}: mean {r['rollout_mean_tv']:.4f} max {r['rollout_max_tv']:.3f} "
                f"argmax {r['rollout_argmax_agreement']:.3f}"
            )
        print(f"{name:48s} " + "  ".join(cols), flush=True)
        dst.unlink()


if __name__ == "__main__":
    main()
