"""Synthetic highway-like futures for tests, benchmarks and a data-free `stats` sanity check.

    batch = synthetic_futures(4096, seed=0)    # FutureBatch: (N, T, 2) futures + start states

Kinematically plausible agents simulated at 10 Hz with a unicycle model: initial speed uniform
in [0, max_speed], acceleration drawn per token step within +-max_acc (speed clamped to
[0, 40] m/s, no reversing), yaw rate per token step within +-max_yaw_rate (lane-change scale).
Each agent starts at a random pose in the common frame, so frame normalisation is exercised.
"""

from __future__ import annotations

import math

import torch

from motionlm.tokenizer.base import StartState
from motionlm.tokenizer.stats import FutureBatch


def synthetic_futures(
    n: int,
    T: int = 16,
    token_dt: float = 0.5,
    seed: int = 0,
    max_speed: float = 35.0,
    max_acc: float = 5.0,
    max_yaw_rate: float = 0.1,
    substeps: int = 5,
    spread: float = 50.0,
) -> FutureBatch:
    """(n,) agents with T future tokens (plus one token step of past for prev_xy)."""
    g = torch.Generator().manual_seed(seed)
    dt = token_dt / substeps
    steps = (T + 1) * substeps  # one token step before t0, then T after

    def u(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=g, dtype=torch.float64) * 2 - 1

    acc = (u(n, T + 1) * max_acc).repeat_interleave(substeps, 1)  # (n, steps)
    yaw = (u(n, T + 1) * max_yaw_rate).repeat_interleave(substeps, 1)
    v0 = (u(n) + 1) / 2 * max_speed
    v = torch.cumsum(acc * dt, 1) + v0[:, None]
    v = v.clamp(0.0, 40.0)  # (n, steps) speed after each substep
    h = torch.cumsum(yaw * dt, 1) + u(n)[:, None] * math.pi
    d = torch.stack([v * torch.cos(h), v * torch.sin(h)], -1) * dt
    xy = torch.cumsum(d, 1) + (u(n, 2) * spread)[:, None, :]  # (n, steps, 2)
    xy = torch.cat([xy[:, :1] - d[:, :1], xy], 1)  # prepend the pose before the first substep
    h = torch.cat([h[:, :1], h], 1)
    idx = torch.arange(0, steps + 1, substeps)  # token-rate samples: prev, t0, 1..T
    xs, hs = xy[:, idx], h[:, idx]
    hs = torch.remainder(hs + math.pi, 2 * math.pi) - math.pi
    start = StartState(xy=xs[:, 1].float(), heading=hs[:, 1].float(), prev_xy=xs[:, 0].float())
    return FutureBatch(
        future_xy=xs[:, 2:].float(),
        future_heading=hs[:, 2:].float(),
        future_valid=torch.ones(n, T, dtype=torch.bool),
        start=start,
    )
