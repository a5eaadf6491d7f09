"""Closed-loop evaluation benchmarks: policy time share and worker scaling.

    python -m bench.bench_eval            # full sizes
    python -m bench.bench_eval --quick    # shorter episodes
    python -m bench.bench_eval --workers-only --out bench/results/eval_workers.json

1. Policy time share: the fraction of episode wall time spent inside `policy.act` for the
   model policy with 16 rollouts per replan (every 0.5 s) on highway-v0 with its default 30
   vehicles (goal < 25%). The model is the checkpoint named by $MOTIONLM_BENCH_MODEL if set,
   else a randomly initialised default-size model saved with `save_pretrained` into a temp
   dir (timing does not depend on the weights; random plans end episodes early, which does
   not change the per-step cost). Baseline: simulator ms per step in the same episodes.
   Measured on CPU with one torch thread (as evaluation workers run), with the ONNX export of
   the same model driving (`motionlm eval --model EXPORT_DIR`, onnxruntime, 1 thread), each
   also with 5-token (2.5 s) plans (`--plan-tokens 5`, cost roughly proportional: the ego
   follows 0.5 s of a plan and sets its target speed from the first 2 s, and the spline
   through the first 2 s of a plan does not depend on tokens after the fifth, so greedy
   driving is unchanged by it), the 5-token onnxruntime run once more with int8 weights
   (`motionlm export --quantize int8`), and on CUDA if present. (Not 3-token plans: a
   replan interval's controls read only waypoints 1-3, but the mode is then chosen over
   1.5 s, and a fine-tuned model crashed in 0.86 of 50 episodes with them, 0.64 with 5.)
   The machine's 1-minute load average is recorded: on a shared machine both numbers move.
2. Worker scaling: expert episodes/s with 2 worker processes vs 1 (goal >= 1.7x). Both sides
   use a warm pool of spawned processes (start-up, one highway-env import per process, is
   reported in the config but not timed), on the same seeds.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import torch

from motionlm.agent.policy import load_policy
from motionlm.eval import closed_loop as cl


def _random_checkpoint(directory: Path) -> Path:
    from motionlm.checkpoint import save_pretrained
    from motionlm.features import FeatureConfig
    from motionlm.model import ModelConfig, MotionLM
    from motionlm.tokenizer import build_tokenizer

    torch.manual_seed(0)
    f = FeatureConfig()
    tok = build_tokenizer({"kind": "verlet"})
    model = MotionLM(ModelConfig.for_features(f, tok.vocab_size))
    return save_pretrained(directory / "pretrained_model", model, tok, f)


def _onnx_export(checkpoint: str, directory: Path, quantize: str | None = None) -> str:
    from motionlm.checkpoint import load_pretrained
    from motionlm.export import export_model

    out = directory / ("onnx" if quantize is None else f"onnx-{quantize}")
    return str(export_model(load_pretrained(checkpoint), out, "onnx", quantize=quantize))


def bench_policy_share(
    quick: bool,
    device: str = "cpu",
    plan_tokens: int | None = None,
    backend: str = "eager",
    quantize: str | None = None,
) -> list[dict]:
    duration = 5 if quick else 15
    seeds = [100000] if quick else [100000, 100001, 100002]
    spec = os.environ.get("MOTIONLM_BENCH_MODEL")
    with tempfile.TemporaryDirectory() as tmp:
        source = spec or "random default-size model"
        path = spec or str(_random_checkpoint(Path(tmp)))
        if backend == "onnxruntime":
            path = _onnx_export(path, Path(tmp), quantize)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # as in evaluation workers
        try:
            kw = {"device": device} if backend == "eager" else {}
            policy = load_policy(path, num_rollouts=16, plan_tokens=plan_tokens, **kw)
            n_params = sum(p.numel() for p in policy_params(policy))
            env = cl.make_eval_env("highway-v0", {"duration": duration}, cl.DEFAULT_MIX)
            rows = [
                cl.run_episode(policy, "highway-v0", s, {"duration": duration}, env=env)[0]
                for s in seeds
            ]
        finally:
            torch.set_num_threads(threads)
    wall = sum(r["wall_s"] for r in rows)
    pol = sum(r["policy_s"] for r in rows)
    steps = sum(r["steps"] for r in rows)
    share = pol / wall
    sim_ms = (wall - pol) / steps * 1e3
    pol_ms = pol / steps * 1e3
    return [
        {
            "name": f"policy_time_share_16_rollouts_{device}"
            + (f"_{plan_tokens}_tokens" if plan_tokens else "")
            + ("_onnxruntime" if backend == "onnxruntime" else "")
            + (f"_{quantize}" if quantize else ""),
            "value": share,
            "unit": "fraction of episode wall time",
            "goal": "< 0.25",
            "met": share < 0.25,
            "baseline": sim_ms,
            "ratio": pol_ms / sim_ms,
            "config": {
                "model": source,
                "backend": backend,
                "quantization": quantize,
                "parameters": n_params,
                "rollouts": 16,
                "top_p": policy.top_p,
                "plan_tokens": plan_tokens or "all (16 = 8 s)",
                "replan_every_s": 0.5,
                "env": "highway-v0 (30 vehicles, stock IDM NPCs)",
                "episodes": len(rows),
                "steps": steps,
                "policy_ms_per_step": pol_ms,
                "policy_ms_per_replan": sum(r["policy_ms_per_replan"] for r in rows) / len(rows),
                "sim_ms_per_step (baseline)": sim_ms,
                "torch_threads": 1,
                "device": device,
                "load_average_1min": os.getloadavg()[0],
            },
        }
    ]


def policy_params(policy) -> list:
    pre = getattr(policy, "pretrained", None)
    return list(pre.model.parameters()) if pre is not None else []


def _timed_pool(workers: int, seeds: list[int], overrides: dict) -> tuple[float, float]:
    factory = functools.partial(load_policy, "expert")
    t0 = time.perf_counter()
    with ProcessPoolExecutor(
        max_workers=workers,
        mp_context=get_context("spawn"),
        initializer=cl._worker_init,
        initargs=(factory, "highway-v0", overrides, cl.DEFAULT_MIX),
    ) as pool:
        # Warm every process (initializer + one tiny episode each) before timing.
        list(pool.map(_warm, range(workers)))
        start_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        list(pool.map(cl._worker_episode, seeds, [False] * len(seeds)))
        run_s = time.perf_counter() - t1
    return run_s, start_s


def _warm(i: int) -> int:
    time.sleep(0.5)  # keep this process busy so the next warm-up lands on another one
    return i


def bench_workers(quick: bool) -> list[dict]:
    n = 4 if quick else 8
    overrides = {"duration": 10 if quick else 20}
    seeds = [100000 + i for i in range(n)]
    t1, s1 = _timed_pool(1, seeds, overrides)
    t2, s2 = _timed_pool(2, seeds, overrides)
    speedup = t1 / t2
    return [
        {
            "name": "eval_workers_2_vs_1",
            "value": n / t2,
            "unit": "episodes/s (2 workers)",
            "goal": ">= 1.7x vs 1 worker",
            "met": speedup >= 1.7,
            "baseline": n / t1,
            "ratio": speedup,
            "config": {
                "policy": "expert",
                "episodes": n,
                "env": f"highway-v0 {overrides}",
                "pool_start_s": {"1": s1, "2": s2},
                "cores": os.cpu_count(),
                "load_average_1min": os.getloadavg()[0],
            },
        }
    ]


def run(quick: bool) -> list[dict]:
    rows = bench_policy_share(quick)
    rows += bench_policy_share(quick, plan_tokens=5)  # 2.5 s plans: the cost knob
    rows += bench_policy_share(quick, backend="onnxruntime")  # the exported runtime in the loop
    rows += bench_policy_share(quick, plan_tokens=5, backend="onnxruntime")
    # int8 weights (`motionlm export --quantize int8`): the fastest runtime configuration.
    rows += bench_policy_share(quick, plan_tokens=5, backend="onnxruntime", quantize="int8")
    if torch.cuda.is_available():
        rows += bench_policy_share(quick, device="cuda")
    return rows + bench_workers(quick)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--workers-only", action="store_true", help="only the worker scaling part")
    ap.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")
    args = ap.parse_args()
    rows = bench_workers(args.quick) if args.workers_only else run(args.quick)
    for row in rows:
        print(json.dumps(row))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(rows, indent=1) + "\n")
