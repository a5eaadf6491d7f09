"""Model benchmarks: KV-cached vs uncached generation, training throughput and MFU.

    python -m bench.bench_model            # full sizes
    python -m bench.bench_model --quick    # fewer repetitions (same sizes: the ratio matters)
    MOTIONLM_BENCH_THREADS=1 python -m bench.bench_model   # on a busy shared machine

1. Generation of 64 rollouts x 8 agents x 16 steps of one scene on the default model: the
   KV-cached sampler vs the reference that recomputes the whole sequence every step, both
   timed in this run (goal: cached >= 5x faster).
2. Training step (forward + backward) on the default model, batch of 32 windows with 4 modeled
   agents x 16 tokens, 16 context agents, 48 polylines x 10 points (road_map's default): tokens/s, and model FLOP
   utilisation = counted FLOPs / time / peak, where FLOPs come from
   torch.utils.flop_counter.FlopCounterMode over one forward + backward (matmuls and attention,
   cross-attention included) and the peak is a 2048^2 fp32 torch.mm measured in the same run
   with the same threads (goal: >= 25% on CPU).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop_count, sdpa_flop_count

from motionlm.features import AGENT_FEATURES, MAP_FEATURES
from motionlm.model import ModelConfig, ModelInputs, MotionLM


def synthetic_batch(B: int, N: int, H: int, M: int, P: int, seed: int = 0) -> dict:
    """A stack_windows-shaped batch of random (but plausible-scale) features."""
    g = np.random.default_rng(seed)
    return dict(
        agent_feat=g.normal(scale=5.0, size=(B, N, H, AGENT_FEATURES)).astype(np.float32),
        agent_valid=g.random((B, N, H)) > 0.1,
        map_feat=g.normal(scale=5.0, size=(B, M, P, MAP_FEATURES)).astype(np.float32),
        map_valid=g.random((B, M, P)) > 0.1,
        start_xy=g.normal(scale=10.0, size=(B, N, 2)).astype(np.float32),
        start_heading=g.normal(scale=0.1, size=(B, N)).astype(np.float32),
        start_valid=np.ones((B, N), bool),
    )


def _median_time(fn: Callable[[], object], reps: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_generation(quick: bool) -> list[dict]:
    """Cached vs uncached sampling, plain (top_p 1) and with MotionLM's nucleus (top_p 0.95)."""
    R, A, T = 64, 8, 16
    cfg = ModelConfig.preset("default", num_modeled=A, max_agents=A, future_tokens=T)
    torch.manual_seed(0)
    model = MotionLM(cfg).eval()
    model.requires_grad_(False)  # FlopCounterMode's module hooks fail on no_grad outputs
    inputs = ModelInputs.from_batch(synthetic_batch(1, 16, cfg.history_len, 48, 10))
    reps = 2 if quick else 5
    rows = []
    for top_p in (1.0, 0.95):

        def gen(use_cache: bool, top_p: float = top_p) -> Callable[[], object]:
            return lambda: model.sample(
                inputs, R, torch.Generator().manual_seed(0), top_p=top_p, use_cache=use_cache
            )

        flops = {}
        for use_cache in (True, False):
            counter = _flop_counter()
            with counter:
                gen(use_cache)()
            flops[use_cache] = float(counter.get_total_flops())
        # Alternate the two paths so both see the same machine load (the machine is shared).
        cached, full = [], []
        for _ in range(reps):
            cached.append(_median_time(gen(True), 1, warmup=0))
            full.append(_median_time(gen(False), 1, warmup=0))
        t_cached, t_full = statistics.median(cached), statistics.median(full)
        ratio = t_full / t_cached
        rows.append(
            {
                "name": f"generation_cached_ms_top_p_{top_p:g}",
                "value": 1e3 * t_cached,
                "unit": "ms",
                "goal": ">= 5x faster than uncached",
                "met": ratio >= 5.0,
                "baseline": 1e3 * t_full,
                "ratio": ratio,
                "config": {
                    "rollouts": R,
                    "agents": A,
                    "steps": T,
                    "top_p": top_p,
                    "vocab": cfg.vocab_size,
                    "params": model.num_parameters(),
                    "threads": torch.get_num_threads(),
                    "gflop_cached": flops[True] / 1e9,
                    "gflop_uncached": flops[False] / 1e9,
                    "flop_ratio": flops[False] / flops[True],
                    "load_avg_1min": os.getloadavg()[0],
                    "baseline": "uncached: full recompute each step",
                },
            }
        )
    return rows


def _sdpa_fwd_flops(q, k, v, *args, out_shape=None, **kwargs) -> int:
    return sdpa_flop_count(q, k, v)  # shapes (B, h, S, dh)


def _sdpa_bwd_flops(grad_out, q, k, v, *args, out_shape=None, **kwargs) -> int:
    return sdpa_backward_flop_count(grad_out, q, k, v)


def _flop_counter() -> FlopCounterMode:
    """FlopCounterMode that also counts the CPU flash-attention kernels (not in its table),
    with the same formulas as the CUDA ones (masked entries are not discounted)."""
    aten = torch.ops.aten
    return FlopCounterMode(
        display=False,
        custom_mapping={
            aten._scaled_dot_product_flash_attention_for_cpu: _sdpa_fwd_flops,
            aten._scaled_dot_product_flash_attention_for_cpu_backward: _sdpa_bwd_flops,
        },
    )


def bench_training(quick: bool) -> list[dict]:
    B, A, T = 32, 4, 16
    cfg = ModelConfig.preset("default", num_modeled=A, future_tokens=T)
    torch.manual_seed(0)
    model = MotionLM(cfg).train()
    inputs = ModelInputs.from_batch(synthetic_batch(B, 16, cfg.history_len, 48, 10))
    tokens = torch.randint(0, cfg.vocab_size, (B, A, T))
    valid = torch.ones(B, A, T, dtype=torch.bool)

    def step() -> None:
        model.zero_grad(set_to_none=True)
        _, loss = model(inputs, tokens, valid, label_smoothing=0.1)
        loss.backward()

    counter = _flop_counter()
    with counter:
        step()
    flops = float(counter.get_total_flops())
    per_op = {str(k): float(v) for k, v in counter.get_flop_counts()["Global"].items()}
    # Interleave step and peak measurements: the shared machine's load drifts over seconds.
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    step()
    steps, mms = [], []
    for _ in range(3 if quick else 8):
        steps.append(_median_time(step, 1, warmup=0))
        mms.append(_median_time(lambda: torch.mm(a, b), 1, warmup=0))
    t_step = statistics.median(steps)
    peak = 2.0 * 2048**3 / statistics.median(mms)
    mfu = flops / t_step / peak
    tok_s = B * A * T / t_step
    config = {
        "batch": B,
        "agents": A,
        "tokens": T,
        "context_agents": 16,
        "polylines": 48,
        "points": 10,
        "params": model.num_parameters(),
        "threads": torch.get_num_threads(),
        "load_avg_1min": os.getloadavg()[0],
    }
    return [
        {
            "name": "train_tokens_per_s",
            "value": tok_s,
            "unit": "tokens/s",
            "goal": None,
            "met": None,
            "baseline": None,
            "ratio": None,
            "config": {**config, "step_ms": 1e3 * t_step},
        },
        {
            "name": "train_mfu",
            "value": mfu,
            "unit": "fraction of measured fp32 matmul peak",
            "goal": ">= 0.25",
            "met": mfu >= 0.25,
            "baseline": peak / 1e9,
            "ratio": mfu,
            "config": {
                **config,
                "gflop_per_step": flops / 1e9,
                "gflop_by_op": {k: round(v / 1e9, 3) for k, v in per_op.items()},
                "achieved_gflops": flops / t_step / 1e9,
                "peak_gflops": peak / 1e9,
                "peak": "torch.mm 2048x2048 fp32",
            },
        },
    ]


def run(quick: bool) -> list[dict]:
    """Threads: MOTIONLM_BENCH_THREADS (default 2, the machine's cores). On a machine shared
    with other jobs use 1: with 2 threads every small op waits for a descheduled thread, which
    slows the cached sampler (many small ops) far more than the uncached one."""
    threads = int(os.environ.get("MOTIONLM_BENCH_THREADS", "2"))
    torch.set_num_threads(max(1, threads))
    return bench_generation(quick) + bench_training(quick)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    for row in run(args.quick):
        print(json.dumps(row))
