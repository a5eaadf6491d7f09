"""Tokenizer benchmark: encode throughput, share of a training step, reconstruction.

    python -m bench.bench_tokenizer            # full sizes
    python -m bench.bench_tokenizer --quick    # smoke sizes

Entries (both kinds, Verlet default and k-disks V=2048 fitted on synthetic data):
- encode / decode throughput (tokens per second) on a large batch (4096 agents x 16 tokens);
- "share of a training step": greedy encode of one training batch (64 windows x 4 agents x 16
  tokens) over encode + a forward/backward of `MotionLM(ModelConfig.preset("default"))` on the
  same 64 windows, both timed in this run (goal < 5 %);
- reconstruction on synthetic highway-like futures (speed 0-35 m/s, |acc| <= 5 m/s^2,
  |yaw rate| <= 0.1 rad/s): Verlet max error at 8 s (goal <= 0.15 m) and k-disks mean
  error up to 8 s (goal <= 0.05 m).
"""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import torch

from motionlm.tokenizer import KDisksTokenizer, MotionTokenizer, VerletTokenizer, fit_kdisks
from motionlm.tokenizer.stats import local_actions, reconstruction_stats
from tests.fixtures import future_actions, synthetic_futures, synthetic_scene


def _time(fn: Callable[[], Any], reps: int) -> float:
    fn()  # warm-up
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def _entry(name, value, unit, goal=None, met=None, baseline=None, ratio=None, **config) -> dict:
    return {
        "name": name,
        "value": value,
        "unit": unit,
        "goal": goal,
        "met": met,
        "baseline": baseline,
        "ratio": ratio,
        "config": config,
    }


def _training_windows(n: int) -> list:
    from motionlm.features import FeatureConfig, make_window

    cfg = FeatureConfig()
    scenes = [synthetic_scene(A=6, T=200, seed=s) for s in range(4)]
    out = []
    while len(out) < n:
        i = len(out)
        out.append(make_window(scenes[i % 4], 20 + 5 * (i // 24), (i // 4) % 6, cfg))
    return out


def _model_step(windows: list, vocab_size: int) -> tuple[Callable[[], None], str]:
    """A forward + backward closure of the default model on these windows, and its name."""
    from motionlm.features import stack_windows

    batch = stack_windows(windows)
    B, A, T = batch["future_valid"].shape
    tokens = torch.randint(vocab_size, (B, A, T), generator=torch.Generator().manual_seed(0))
    valid = torch.from_numpy(batch["future_valid"])
    try:
        from motionlm.model import ModelConfig, ModelInputs, MotionLM

        model = MotionLM(ModelConfig.preset("default", vocab_size=vocab_size))
        inputs = ModelInputs.from_batch(batch)

        def step() -> None:
            model.zero_grad(set_to_none=True)
            _, loss = model(inputs, tokens, valid)
            loss.backward()

        return step, "MotionLM(ModelConfig.preset('default'))"
    except ImportError:  # stand-in when the model module is absent
        layer = torch.nn.TransformerDecoderLayer(128, 4, 512, batch_first=True)
        net = torch.nn.TransformerDecoder(layer, 4)
        x = torch.randn(B, A * T, 128)
        mem = torch.randn(B, 64, 128)

        def step() -> None:
            net.zero_grad(set_to_none=True)
            net(x, mem).square().mean().backward()

        return step, "stand-in nn.TransformerDecoder(128, 4 layers)"


def run(quick: bool) -> list[dict]:
    torch.manual_seed(0)
    n_big = 1024 if quick else 4096
    reps = 2 if quick else 5
    results: list[dict] = []
    train = synthetic_futures(2048 if quick else 8192, seed=0)
    vocab, radius = fit_kdisks(future_actions(train), 2048, seed=0)
    toks: dict[str, MotionTokenizer] = {
        "verlet": VerletTokenizer(),
        "kdisks": KDisksTokenizer(vocab),
    }
    big = synthetic_futures(n_big, seed=1)
    windows = _training_windows(64)
    model_step, model_name = _model_step(windows, toks["verlet"].vocab_size)
    t_model = _time(model_step, reps)
    from motionlm.tokenizer.stats import windows_to_batch

    tb = windows_to_batch(windows)  # (64, 4, 16)
    for kind, tok in toks.items():
        with torch.no_grad():
            t_enc = _time(
                lambda tok=tok: tok.encode(big.future_xy, big.future_valid, big.start), reps
            )
            enc = tok.encode(big.future_xy, big.future_valid, big.start)
            t_dec = _time(
                lambda tok=tok, enc=enc: tok.decode(enc.tokens, big.start, enc.valid), reps
            )
            t_batch = _time(
                lambda tok=tok: tok.encode(tb.future_xy, tb.future_valid, tb.start), reps
            )
        n_tok = big.future_valid.numel()
        cfg = {"agents": n_big, "tokens_per_agent": 16, "vocab": tok.vocab_size}
        results.append(_entry(f"{kind} encode throughput", n_tok / t_enc, "tokens/s", **cfg))
        results.append(_entry(f"{kind} decode throughput", n_tok / t_dec, "tokens/s", **cfg))
        share = t_batch / (t_batch + t_model)
        results.append(
            _entry(
                f"{kind} encode share of a training step",
                100 * share,
                "%",
                goal="< 5 %",
                met=share < 0.05,
                baseline=t_model,
                ratio=t_batch / t_model,
                batch="64 windows x 4 agents x 16 tokens",
                encode_s=t_batch,
                model_fwd_bwd_s=t_model,
                model=model_name,
                threads=torch.get_num_threads(),
            )
        )
    test = synthetic_futures(1024 if quick else 4096, seed=2)
    rv = reconstruction_stats(toks["verlet"], test)
    rk = reconstruction_stats(toks["kdisks"], test)
    data = "synthetic highway-like (speed 0-35 m/s, |acc|<=5, |yaw rate|<=0.1)"
    results.append(
        _entry(
            "verlet max reconstruction error at 8 s",
            rv["horizons"]["8s"]["max"],
            "m",
            goal="<= 0.15 m",
            met=rv["horizons"]["8s"]["max"] <= 0.15,
            data=data,
            ade_8s=rv["horizons"]["8s"]["ade"],
            share_clipped=rv["share_clipped"],
        )
    )
    results.append(
        _entry(
            "kdisks mean reconstruction error up to 8 s",
            rk["horizons"]["8s"]["ade"],
            "m",
            goal="<= 0.05 m",
            met=rk["horizons"]["8s"]["ade"] <= 0.05,
            data=data,
            vocab=2048,
            radius=radius,
            max_8s=rk["horizons"]["8s"]["max"],
            share_clipped=rk["share_clipped"],
        )
    )
    _ = local_actions  # the same extraction on real windows: `motionlm tokenizer fit`
    return results


if __name__ == "__main__":
    for r in run("--quick" in sys.argv):
        extra = f"  goal {r['goal']} met={r['met']}" if r["goal"] else ""
        print(f"{r['name']:<45} {r['value']:>14.4g} {r['unit']}{extra}")
