"""Synthetic highway-like futures for tests, benchmarks and a data-free `stats` sanity check.

    batch = synthetic_futures(4096, seed=0)    # FutureBatch: (N, T, 2) futures + start states
    scene = synthetic_scene(A=3, T=120)       # a weaving 3-agent Scene at 10 Hz

Kinematically plausible agents simulated at 10 Hz with a unicycle model: initial speed uniform
in [0, max_speed], acceleration drawn per token step within +-max_acc (speed clamped to
[0, 40] m/s, no reversing), yaw rate per token step within +-max_yaw_rate (lane-change scale).
Each agent starts at a random pose in the common frame, so frame normalisation is exercised.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from motionlm.scene import AgentTracks, RoadMap, Scene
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


def synthetic_scene(A: int = 3, T: int = 120, seed: int = 0) -> Scene:
    """Agents at 15-30 m/s with gentle lane-change weaving, 10 Hz."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) * 0.1
    speed = rng.uniform(15, 30, A)[:, None] + 0.5 * t[None]
    x = np.cumsum(speed * 0.1, axis=1) + 12.0 * np.arange(A)[:, None]
    y = 4.0 * (np.arange(A)[:, None] % 2) + 1.5 * np.sin(0.4 * t[None] + rng.uniform(0, 6, (A, 1)))
    xy = np.stack([x, y], -1).astype(np.float32)
    d = np.gradient(xy, axis=1)
    heading = np.arctan2(d[..., 1], d[..., 0]).astype(np.float32)
    pts = np.stack([np.linspace(0, 600, 20), np.zeros(20)], -1)[None].astype(np.float32)
    return Scene(
        scene_id=f"synthetic-{seed}",
        env="synthetic",
        seed=seed,
        dt=0.1,
        ego=0,
        tracks=AgentTracks(
            xy=xy,
            heading=heading,
            speed=np.linalg.norm(d, axis=-1).astype(np.float32) / 0.1,
            valid=np.ones((A, T), bool),
            crashed=np.zeros((A, T), bool),
            on_road=np.ones((A, T), bool),
            length=np.full(A, 5.0, np.float32),
            width=np.full(A, 2.0, np.float32),
            agent_type=np.zeros(A, np.int8),
            driver=np.zeros(A, np.int8),
            track_id=np.arange(A, dtype=np.int32),
        ),
        road=RoadMap(
            points=pts,
            valid=np.ones((1, 20), bool),
            kind=np.zeros(1, np.int8),
            speed_limit=np.full(1, 30.0, np.float32),
        ),
    )
