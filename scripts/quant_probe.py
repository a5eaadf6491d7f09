"""Does int8 quantisation move probability off braking tokens? (states where braking matters)

    python scripts/quant_probe.py runs/ft_v7 data/highway500 [OUT_DIR]

Exports the checkpoint as float32 ONNX into OUT_DIR (default /tmp/quant_probe), quantises the
decoder/encoder graphs with onnxruntime's dynamic int8 quantisation in variants, and compares
each with the eager model on two input sets: the random arrays the export check uses
(`example_batch`) and logged closing windows (`eval.open_loop.closing_windows`: a good driver
8-35 m behind a car it closes on at > 4 m/s, where the data brakes). Per variant: the
`rollout_parity` numbers (3 greedy-teacher-forced steps) and the centre agent's first-token
probability of braking harder than 2 m/s^2 (mean over windows), eager vs exported.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import torch


def braking_tokens(tokenizer, token_dt: float, accel: float = -2.0) -> np.ndarray:
    """(V,) bool: tokens whose first step changes the along-track delta by < accel * dt^2."""
    from motionlm.tokenizer import StartState

    v = 25.0
    start = StartState(
        torch.zeros(1, 2), torch.zeros(1), torch.tensor([[-v * token_dt, 0.0]], dtype=torch.float32)
    )
    cand = tokenizer.candidates_xy(tokenizer.init_state(start))[0]  # (V, 2)
    ddx = cand[:, 0].double().numpy() - v * token_dt
    return ddx < accel * token_dt**2


def first_token_probs(model, fns, batch) -> tuple[np.ndarray, np.ndarray]:
    """(B, V) first-token distributions of slot 0: eager, exported."""
    from motionlm.export import (
        ENCODER_INPUTS,
        STEP_SCENE_INPUTS,
        DecoderStepGraph,
        EncoderGraph,
        cache_names,
        cross_names,
        decoder_inputs,
        encoder_outputs,
    )

    layers = model.cfg.dec_layers
    names = encoder_outputs(layers)
    with torch.no_grad():
        ins = [torch.from_numpy(batch[n]) for n in ENCODER_INPUTS]
        want = dict(zip(names, (t.numpy() for t in EncoderGraph(model).eval()(*ins)), strict=True))
        got = fns["encoder"]({n: batch[n] for n in ENCODER_INPUTS})
        B, A = want["agent_emb"].shape[:2]
        h, dh = model.cfg.num_heads, model.cfg.d_model // model.cfg.num_heads
        empty = np.zeros((B, 1, h, 0, dh), np.float32)
        out = []
        for side, enc in (("want", want), ("got", got)):
            feeds = {
                "step_tokens": np.full((B, 1, A), int(model.bos_id), np.int64),
                "step": np.asarray(0, np.int64),
            }
            feeds.update({n: enc[n] for n in (*STEP_SCENE_INPUTS, *cross_names(layers))})
            feeds.update(dict.fromkeys(cache_names(layers), empty))
            if side == "want":
                g = DecoderStepGraph(model).eval()
                logits = g(*[torch.from_numpy(feeds[n]) for n in decoder_inputs(layers)])[0].numpy()
            else:
                logits = fns["decoder_step"](feeds)["logits"]
            x = logits[:, 0].astype(np.float64)
            p = np.exp(x - x.max(-1, keepdims=True))
            out.append(p / p.sum(-1, keepdims=True))
    return out[0], out[1]


def head_matmul(path: Path) -> str:
    """Name of the last MatMul of a float ONNX graph (the decoder's output projection)."""
    import onnx

    nodes = [n.name for n in onnx.load(str(path)).graph.node if n.op_type == "MatMul"]
    return nodes[-1]


def input_matmuls(path: Path) -> list[str]:
    """MatMuls of a float ONNX graph that read raw features (not a normalised or activated
    hidden state): the first layer of each input MLP."""
    import onnx

    g = onnx.load(str(path)).graph
    producer = {o: n.op_type for n in g.node for o in n.output}
    hidden = {"LayerNormalization", "Gelu", "Reshape", "MatMul", "Add", "Transpose"}
    return [
        n.name for n in g.node if n.op_type == "MatMul" and producer.get(n.input[0]) not in hidden
    ]


def main() -> None:
    from onnxruntime.quantization import QuantType, quantize_dynamic

    from motionlm.checkpoint import load_pretrained
    from motionlm.dataset import Dataset
    from motionlm.export import _graph_fns, example_batch, export_model, graph_specs, rollout_parity
    from motionlm.features import closing_windows, stack_windows

    ckpt, data = sys.argv[1], sys.argv[2]
    out = Path(sys.argv[3] if len(sys.argv) > 3 else "/tmp/quant_probe")
    pre = load_pretrained(ckpt)
    model = pre.model.eval()
    f32 = out / "float32"
    if not (f32 / "export.json").is_file():
        export_model(pre, f32, check=False)
    specs = graph_specs(pre.model_cfg, pre.features, "onnx")
    head = head_matmul(f32 / specs["decoder_step"].file)
    inputs = input_matmuls(f32 / specs["encoder"].file)
    variants: dict[str, dict] = {
        "float32": {},
        "int8 (all MatMuls, per channel)": {"per_channel": True},
        "int8, output head float": {"per_channel": True, "exclude": [head]},
        "int8, decoder float (encoder int8)": {"per_channel": True, "decoder_float": True},
        "int8 decoder, encoder float": {"per_channel": True, "encoder_float": True},
        "int8, encoder input layers float": {"per_channel": True, "enc_exclude": inputs},
    }
    brake = braking_tokens(pre.tokenizer, pre.features.token_dt)
    ds = Dataset(data)
    wins = closing_windows(ds, pre.features)
    real = stack_windows(wins)
    rand = example_batch(pre.features, pre.model_cfg, 4, 5, 3)
    rows = {}
    for name, v in variants.items():
        d = out / f"v{len(rows)}"
        if d.exists():
            shutil.rmtree(d)
        shutil.copytree(f32, d)
        if v:
            for g in ("encoder", "decoder_step"):
                if g == "decoder_step" and v.get("decoder_float"):
                    continue
                if g == "encoder" and v.get("encoder_float"):
                    continue
                src = d / specs[g].file
                tmp = src.with_suffix(".f32.onnx")
                src.rename(tmp)
                quantize_dynamic(
                    str(tmp),
                    str(src),
                    weight_type=QuantType.QInt8,
                    per_channel=v["per_channel"],
                    nodes_to_exclude=v.get("exclude" if g == "decoder_step" else "enc_exclude", []),
                )
                tmp.unlink()
        fns = _graph_fns(d, "onnx", specs)
        pw, pg = first_token_probs(model, fns, real)
        rows[name] = {
            "random_inputs": rollout_parity(model, fns, rand),
            "closing_windows": rollout_parity(model, fns, real),
            "p_brake_eager": float(pw[:, brake].sum(-1).mean()),
            "p_brake_export": float(pg[:, brake].sum(-1).mean()),
            "decoder_bytes": (d / specs["decoder_step"].file).stat().st_size,
        }
        print(name, json.dumps(rows[name]), flush=True)
    res = {"checkpoint": ckpt, "closing_windows": len(wins), "braking_tokens": int(brake.sum())}
    res["variants"] = rows
    (out / "quant_probe.json").write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
