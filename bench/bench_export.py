"""Export benchmarks: one replan (encode + 16 rollouts x 16 steps sampling + decode) per backend.

    python -m bench.bench_export            # full: more repetitions
    python -m bench.bench_export --quick    # fewer repetitions (same sizes: the ratio matters)

The default model (ModelConfig.for_features(FeatureConfig()), Verlet tokenizer, random weights:
latency does not depend on them) is exported to ONNX and torch.export in a temporary
directory, then one replan of a batch-1 window (16 context agents, 48 polylines x 10 points,
A = 4 agents, T = 16 tokens, 16 rollouts, top-p 0.95) is timed for

  * eager torch: `motionlm.rollout.predict` (the model's own KV-cached sampler + tokenizer),
  * torch.export: the .pt2 programs via `ep.module()` driven by the numpy loop of
    `motionlm.runtime` (`motionlm.export.load_pt2`),
  * onnxruntime: `motionlm.runtime.load_exported` (sequential, no spinning pool threads),
  * onnxruntime with int8 weights (`export_model(..., quantize="int8")`: the decoder step's
    MatMuls with a constant weight except the logits head; random weights: the speed, not
    the accuracy, which the export's own distributional check reports).

and one decoder step alone (B = 1 scene, 16 rollouts, A = 4, S = 8 * A cached positions, the
graph call through `ExportedModel.run_graph`), float32 vs int8: the call int8 can speed up.

Each is timed with 1 and with 2 threads (torch.set_num_threads / intra-op threads, the same
for all backends): on this 2-core shared machine 1 thread is the faster setting for all of
them. Backends are timed round-robin in the same run (this 2-core machine is shared and noisy), so the
ratios compare like with like. Goal: onnxruntime >= 2x faster than eager. Artefact sizes are
the export directories' file sizes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from motionlm.checkpoint import Pretrained
from motionlm.export import (
    example_batch,
    example_step,
    export_model,
    load_pt2,
    step_feeds,
    trace_graphs,
)
from motionlm.features import FeatureConfig
from motionlm.model import ModelConfig, MotionLM
from motionlm.rollout import predict
from motionlm.runtime import load_exported
from motionlm.tokenizer import build_tokenizer

ROLLOUTS = 16
STEP_CACHED_STEPS = 8  # the timed decoder step attends S = 8 * A cached positions
THREADS = 2
POINTS = 10  # motionlm.sim.road_map's default points per polyline


def _dir_bytes(d: Path) -> int:
    return sum(p.stat().st_size for p in d.rglob("*") if p.is_file())


def _time_round_robin(fns: dict, reps: int) -> dict[str, list[float]]:
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(2):  # warm-up
        for fn in fns.values():
            fn()
    for _ in range(reps):  # round-robin so load spikes hit every backend alike
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return times


def run(quick: bool) -> list[dict]:
    features = FeatureConfig()
    tok = build_tokenizer({"kind": "verlet"})
    cfg = ModelConfig.for_features(features, tok.vocab_size)
    torch.manual_seed(0)
    model = MotionLM(cfg).eval()
    pre = Pretrained(model=model, tokenizer=tok, features=features, model_cfg=cfg)
    reps = 5 if quick else 20
    conf = {
        "batch": 1,
        "rollouts": ROLLOUTS,
        "agents": cfg.num_modeled,
        "tokens": cfg.future_tokens,
        "context_agents": features.num_context,
        "polylines": features.num_polylines,
        "points": POINTS,
        "params": model.num_parameters(),
        "top_p": 0.95,
        "reps": reps,
    }
    out: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="bench_export_") as tmp:
        torch.set_num_threads(THREADS)
        t0 = time.perf_counter()
        traced = trace_graphs(model, features)
        onnx_dir = export_model(pre, Path(tmp) / "onnx", "onnx", traced=traced)
        int8_dir = export_model(pre, Path(tmp) / "int8", "onnx", traced=traced, quantize="int8")
        pt2_dir = export_model(pre, Path(tmp) / "pt2", "pt2", traced=traced, check=False)
        export_s = time.perf_counter() - t0
        pt2 = load_pt2(pt2_dir)
        batch = example_batch(features, cfg, batch=1, points=POINTS, seed=0)
        gen = torch.Generator().manual_seed(0)
        rng = np.random.default_rng(0)
        greedy_same = None
        A = cfg.num_modeled
        step_ex = example_step(model, 1, A, STEP_CACHED_STEPS * A, seed=0, rollouts=ROLLOUTS)
        feeds = step_feeds(step_ex, cfg.dec_layers)
        for threads in (1, THREADS):
            # torch (eager and the .pt2 programs) and onnxruntime get the same thread count.
            torch.set_num_threads(threads)
            ort = load_exported(onnx_dir, threads=threads)
            ort8 = load_exported(int8_dir, threads=threads)
            fns = {
                "eager": lambda: predict(model, tok, batch, ROLLOUTS, gen, top_p=0.95),
                "pt2": lambda: pt2.predict(batch, ROLLOUTS, rng, top_p=0.95),
                "onnxruntime": lambda ort=ort: ort.predict(batch, ROLLOUTS, rng, top_p=0.95),
                "onnxruntime_int8": lambda m=ort8: m.predict(batch, ROLLOUTS, rng, top_p=0.95),
            }
            times = _time_round_robin(fns, reps)
            ms = {k: 1e3 * statistics.median(v) for k, v in times.items()}
            for name in ("eager", "pt2", "onnxruntime", "onnxruntime_int8"):
                ratio = ms["eager"] / ms[name]
                is_ort = name == "onnxruntime"
                out.append(
                    {
                        "name": f"replan_ms_{name}_{threads}thread",
                        "value": ms[name],
                        "unit": "ms",
                        "goal": "onnxruntime >= 2x faster than eager" if is_ort else None,
                        "met": (ratio >= 2.0) if is_ort else None,
                        "baseline": ms["eager"],
                        "ratio": ratio,
                        "config": {
                            **conf,
                            "backend": name,
                            "threads": threads,
                            "min_ms": 1e3 * min(times[name]),
                        },
                    }
                )
            steps = {
                "onnxruntime": lambda m=ort: m.run_graph("decoder_step", feeds),
                "onnxruntime_int8": lambda m=ort8: m.run_graph("decoder_step", feeds),
            }
            step_times = _time_round_robin(steps, 10 * reps)
            step_ms = {k: 1e3 * statistics.median(v) for k, v in step_times.items()}
            for name in steps:
                out.append(
                    {
                        "name": f"decoder_step_ms_{name}_{threads}thread",
                        "value": step_ms[name],
                        "unit": "ms",
                        "goal": None,
                        "met": None,
                        "baseline": step_ms["onnxruntime"],
                        "ratio": step_ms["onnxruntime"] / step_ms[name],
                        "config": {
                            "batch": 1,
                            "rollouts": ROLLOUTS,
                            "agents": A,
                            "cached_positions": STEP_CACHED_STEPS * A,
                            "params": conf["params"],
                            "backend": name,
                            "threads": threads,
                            "reps": 10 * reps,
                            "min_ms": 1e3 * min(step_times[name]),
                        },
                    }
                )
            if greedy_same is None:
                greedy_same = bool(
                    np.array_equal(
                        ort.predict(batch, 2, greedy=True).tokens,
                        np.asarray(predict(model, tok, batch, 2, gen, temperature=0.0).tokens),
                    )
                )
        sizes = {
            "onnx": _dir_bytes(onnx_dir),
            "onnx_int8": _dir_bytes(int8_dir),
            "pt2": _dir_bytes(pt2_dir),
        }
    for fmt, size in sizes.items():
        out.append(
            {
                "name": f"artefact_bytes_{fmt}",
                "value": size,
                "unit": "bytes",
                "goal": None,
                "met": None,
                "baseline": None,
                "ratio": None,
                "config": {"params": conf["params"], "fp32_param_bytes": 4 * conf["params"]},
            }
        )
    out.append(
        {
            "name": "export_seconds_onnx_and_pt2",
            "value": export_s,
            "unit": "s",
            "goal": None,
            "met": None,
            "baseline": None,
            "ratio": None,
            "config": {"greedy_tokens_equal_eager": greedy_same},
        }
    )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    for e in run(args.quick):
        print(json.dumps(e))


if __name__ == "__main__":
    main()
