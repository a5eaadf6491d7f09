"""Hand-built scenes and synthetic data for the tests and benchmarks (no simulator).

    from tests.fixtures import hand_scene, lane_lines, straight_scene, toy_scenes
    from tests.fixtures import synthetic_futures, synthetic_scene, future_actions

Test modules and bench/ import it as `tests.fixtures`: pytest (importlib import mode) resolves
the `tests` package from the rootdir, and bench runs from the repository root (`python -m
bench.run`). It is not part of the installed package.

- `hand_scene`: a validated Scene from track arrays, with the defaults every hand-built scene
  shares (5 x 2 m cars, all valid, on the road, not crashed, expert-labelled, straight lines);
- `lane_lines`: straight polylines along x (lane centres or lines) for its road;
- `straight_scene`: A agents at one speed on alternating lanes 10 m apart;
- `toy_scenes`: highway-like scenes with lane changes, bad drivers, crashes and a late agent;
- `synthetic_scene`: a weaving scene; `synthetic_futures`: kinematically plausible agent
  futures as a tokenizer FutureBatch; `future_actions`: their per-step local actions.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from motionlm.scene import DRIVER_LABELS, AgentTracks, RoadMap, Scene, wrap_angle
from motionlm.tokenizer.base import StartState
from motionlm.tokenizer.stats import FutureBatch


def lane_lines(ys, x0: float, x1: float, points: int) -> np.ndarray:
    """(len(ys), points, 2) float32: one straight polyline along x from x0 to x1 per y."""
    px = np.linspace(x0, x1, points)
    ys = np.asarray(ys, np.float64)
    return np.stack(
        [np.broadcast_to(px, (len(ys), points)), np.broadcast_to(ys[:, None], (len(ys), points))],
        -1,
    ).astype(np.float32)


def hand_scene(
    xy: np.ndarray,  # (A, T, 2) metres
    road_points: np.ndarray,  # (M, P, 2)
    *,
    heading: np.ndarray | None = None,  # (A, T); None: 0 (along +x)
    speed: np.ndarray | float = 0.0,  # (A, T), (A, 1) or a scalar, broadcast to (A, T)
    valid: np.ndarray | None = None,  # (A, T) bool; None: all valid
    crashed: np.ndarray | None = None,  # (A, T) bool; None: nobody
    on_road: np.ndarray | None = None,  # (A, T) bool; None: always
    driver: np.ndarray | None = None,  # (A,) DRIVER_LABELS indices; None: 0
    agent_type: np.ndarray | None = None,  # (A,) AGENT_TYPES indices; None: 0 (car)
    role: np.ndarray | None = None,  # (A,) ROLE_* bit flags; None: 0
    track_id: np.ndarray | None = None,  # (A,); None: 0..A-1
    length: float | np.ndarray = 5.0,  # scalar or (A,)
    width: float | np.ndarray = 2.0,
    road_valid: np.ndarray | None = None,  # (M, P) bool; None: all points
    road_kind: np.ndarray | None = None,  # (M,) MAP_KINDS indices; None: 0
    speed_limit: float = 30.0,
    scene_id: str = "hand-0",
    env: str = "hand",
    seed: int = 0,
    dt: float = 0.1,
    ego: int = 0,
) -> Scene:
    """A validated Scene from hand-built tracks (see the module docstring for the defaults)."""
    xy = np.asarray(xy)
    A, T = xy.shape[:2]
    M, P = np.asarray(road_points).shape[:2]

    def mask(m: np.ndarray | None, default: bool) -> np.ndarray:
        return np.full((A, T), default) if m is None else np.asarray(m, bool)

    return Scene(
        scene_id=scene_id,
        env=env,
        seed=seed,
        dt=dt,
        ego=ego,
        tracks=AgentTracks(
            xy=xy.astype(np.float32),
            heading=(
                np.zeros((A, T), np.float32) if heading is None else np.asarray(heading, np.float32)
            ),
            speed=np.broadcast_to(np.asarray(speed, np.float32), (A, T)).copy(),
            valid=mask(valid, True),
            crashed=mask(crashed, False),
            on_road=mask(on_road, True),
            length=np.broadcast_to(np.asarray(length, np.float32), (A,)).copy(),
            width=np.broadcast_to(np.asarray(width, np.float32), (A,)).copy(),
            agent_type=(
                np.zeros(A, np.int8) if agent_type is None else np.asarray(agent_type, np.int8)
            ),
            driver=np.zeros(A, np.int8) if driver is None else np.asarray(driver, np.int8),
            track_id=np.arange(A, dtype=np.int32) if track_id is None else np.asarray(track_id),
            role=np.zeros(A, np.uint8) if role is None else np.asarray(role, np.uint8),
        ),
        road=RoadMap(
            points=np.asarray(road_points, np.float32),
            valid=np.ones((M, P), bool) if road_valid is None else np.asarray(road_valid, bool),
            kind=np.zeros(M, np.int8) if road_kind is None else np.asarray(road_kind, np.int8),
            speed_limit=np.full(M, speed_limit, np.float32),
        ),
    ).validate()


def straight_scene(A: int = 3, T: int = 120, speed: float = 20.0, dt: float = 0.1) -> Scene:
    """A agents at `speed` along x, 10 m apart, on lanes y = 0 / 4 (alternating); heading 0."""
    t = np.arange(T) * dt
    xy = np.zeros((A, T, 2), np.float32)
    for a in range(A):
        xy[a, :, 0] = 10.0 * a + speed * t
        xy[a, :, 1] = 4.0 * (a % 2)
    return hand_scene(xy, lane_lines((0.0, 4.0), 0, 300, 10), speed=speed, dt=dt)


def toy_scenes(
    num_scenes: int,
    num_agents: int = 6,
    num_steps: int = 150,
    seed: int = 0,
    dt: float = 0.1,
    bad_share: float = 0.3,
) -> list[Scene]:
    """Highway-like hand-built scenes for tests and benchmarks (no simulator).

    Agents drive along x on three 4 m lanes at 15-30 m/s with a constant acceleration in
    [-1, 1] m/s^2; a random half of them changes lane (a smooth 4 m move over 4 s). Agent 0 is
    the ego, labelled "expert"; others are expert or, with probability `bad_share`, a
    sub-optimal label, and a sub-optimal agent crashes (sticky flag) with probability 0.5
    from a random step. A random agent appears late. Deterministic for a seed.
    """
    out = []
    bad = [DRIVER_LABELS.index(x) for x in ("idm", "aggressive", "noisy", "reckless")]
    for i in range(num_scenes):
        rng = np.random.default_rng([seed, i])
        A, T = num_agents, num_steps
        t = np.arange(T) * dt  # (T,)
        v0 = rng.uniform(15.0, 30.0, A)
        acc = rng.uniform(-1.0, 1.0, A)
        lane = rng.integers(0, 3, A)
        x = 15.0 * np.arange(A)[:, None] + v0[:, None] * t + 0.5 * acc[:, None] * t**2  # (A, T)
        change = rng.random(A) < 0.5
        t_c = rng.uniform(1.0, max(t[-1] - 5.0, 1.5), A)
        direction = np.where(lane == 2, -1.0, np.where(lane == 0, 1.0, rng.choice([-1.0, 1.0], A)))
        s = np.clip((t[None] - t_c[:, None]) / 4.0, 0.0, 1.0)  # (A, T) progress of the change
        smooth = s * s * (3 - 2 * s)
        y = 4.0 * lane[:, None] + change[:, None] * direction[:, None] * 4.0 * smooth
        xy = np.stack([x, y], -1)  # (A, T, 2)
        vel = np.gradient(xy, dt, axis=1)
        heading = wrap_angle(np.arctan2(vel[..., 1], vel[..., 0]))
        speed = np.linalg.norm(vel, axis=-1)
        valid = np.ones((A, T), bool)
        late = rng.integers(1, A)
        valid[late, : rng.integers(0, T // 3)] = False
        driver = np.zeros(A, np.int8)
        is_bad = rng.random(A) < bad_share
        is_bad[0] = False
        driver[is_bad] = rng.choice(bad, int(is_bad.sum()))
        crashed = np.zeros((A, T), bool)
        for a in np.nonzero(is_bad & (rng.random(A) < 0.5))[0]:
            crashed[a, rng.integers(T // 2, T) :] = True
        out.append(
            hand_scene(
                xy * valid[..., None],
                lane_lines(np.arange(3) * 4.0, x.min() - 50, x.max() + 50, 10),
                heading=heading * valid,
                speed=speed * valid,
                valid=valid,
                crashed=crashed & valid,
                driver=driver,
                scene_id=f"toy-{seed}-{i:04d}",
                env="toy",
                seed=int(seed * 100_000 + i),
                dt=dt,
            )
        )
    return out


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
    """(n,) agents with T future tokens (plus one token step of past for prev_xy).

    Kinematically plausible agents simulated at token_dt / substeps with a unicycle model:
    initial speed uniform in [0, max_speed], acceleration drawn per token step within +-max_acc
    (speed clamped to [0, 40] m/s, no reversing), yaw rate per token step within
    +-max_yaw_rate (lane-change scale). Each agent starts at a random pose in the common
    frame, so frame normalisation is exercised."""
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


def future_actions(b: FutureBatch) -> torch.Tensor:
    """(n * T, 3) the per-step actions (dx, dy, dheading) of a FutureBatch in the previous
    pose's frame (t0 -> 1st token, then token to token; every step valid, as
    `synthetic_futures` makes them): what `motionlm.tokenizer.stats.local_actions` extracts
    from windows."""
    xy = torch.cat([b.start.xy[:, None], b.future_xy], 1).double()
    h = torch.cat([b.start.heading[:, None], b.future_heading], 1).double()
    d = xy[:, 1:] - xy[:, :-1]
    c, s = torch.cos(h[:, :-1]), torch.sin(h[:, :-1])
    dh = torch.remainder(h[:, 1:] - h[:, :-1] + math.pi, 2 * math.pi) - math.pi
    a = torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], dh], -1)
    return a.reshape(-1, 3).float()


def synthetic_scene(A: int = 3, T: int = 120, seed: int = 0) -> Scene:
    """Agents at 15-30 m/s (accelerating 0.5 m/s^2) with gentle lane-change weaving, 10 Hz."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) * 0.1
    speed = rng.uniform(15, 30, A)[:, None] + 0.5 * t[None]
    x = np.cumsum(speed * 0.1, axis=1) + 12.0 * np.arange(A)[:, None]
    y = 4.0 * (np.arange(A)[:, None] % 2) + 1.5 * np.sin(0.4 * t[None] + rng.uniform(0, 6, (A, 1)))
    xy = np.stack([x, y], -1).astype(np.float32)
    d = np.gradient(xy, axis=1)
    return hand_scene(
        xy,
        lane_lines((0.0,), 0, 600, 20),
        heading=np.arctan2(d[..., 1], d[..., 0]),
        speed=np.linalg.norm(d, axis=-1) / 0.1,
        scene_id=f"synthetic-{seed}",
        env="synthetic",
        seed=seed,
    )


def typed_scenes(num_scenes: int = 3, seed: int = 0, fast_speed: float = 48.0) -> list[Scene]:
    """Real-log-like scenes (9.1 s at 10 Hz, current_step 10, every driver "logged") with one
    agent of each moving type: a fast car at `fast_speed` m/s (48 m/s moves 24 m per 0.5 s
    token, beyond the default Verlet range of +-22 m), a car turning at 10 m/s, a truck at
    20 m/s, a cyclist at 5 m/s and a pedestrian walking at 1.4 m/s that appears at step 20.
    Agent 1 (the turning car) is the SDC. Deterministic for a seed."""
    from motionlm.scene import AGENT_TYPES, ROLE_SDC

    out = []
    T, dt = 91, 0.1
    t = np.arange(T) * dt
    for i in range(num_scenes):
        rng = np.random.default_rng([seed, i])
        fast = np.stack([fast_speed * t, np.zeros(T)], -1)
        yaw = 0.15 * t  # a gentle left curve: 0.15 rad/s at 10 m/s
        turn = np.stack([np.sin(yaw) / 0.15 * 10.0, (1 - np.cos(yaw)) / 0.15 * 10.0 + 8.0], -1)
        truck = np.stack([20.0 * t + 40.0, np.full(T, -4.0)], -1)
        cyc = np.stack([5.0 * t + 10.0, np.full(T, 12.0) + 0.2 * np.sin(t)], -1)
        walk = 1.4 * t + rng.uniform(0, 1)
        ped = np.stack([walk + 5.0, 16.0 + 0.3 * np.sin(0.8 * t)], -1)
        xy = np.stack([fast, turn, truck, cyc, ped]) + rng.uniform(-5, 5, 2)  # (5, T, 2)
        valid = np.ones((5, T), bool)
        valid[4, :20] = False
        d = np.gradient(xy, dt, axis=1)
        kinds = [AGENT_TYPES.index(k) for k in ("car", "car", "truck", "cyclist", "pedestrian")]
        sc = hand_scene(
            xy * valid[..., None],
            lane_lines((0.0, -4.0, 8.0), -50.0, 500.0, 60),
            heading=wrap_angle(np.arctan2(d[..., 1], d[..., 0])) * valid,
            speed=np.linalg.norm(d, axis=-1) * valid,
            valid=valid,
            driver=np.full(5, DRIVER_LABELS.index("logged")),
            agent_type=kinds,
            role=[0, ROLE_SDC, 0, 0, 0],
            length=np.array([4.8, 4.8, 10.0, 1.8, 0.6]),
            width=np.array([2.0, 2.0, 2.6, 0.8, 0.6]),
            scene_id=f"typed-{seed}-{i:03d}",
            env="logged",
            seed=seed * 1000 + i,
            dt=dt,
        )
        out.append(sc.replace(current_step=10).validate())
    return out


# The smallest training run the CLI accepts quickly: `motionlm pretrain ... *TINY_TRAIN`
# (key=value overrides; 2-layer 32-wide model, no worker processes, small validation).
TINY_TRAIN: tuple[str, ...] = (
    "model.d_model=32",
    "model.num_heads=2",
    "model.enc_layers=1",
    "model.dec_layers=1",
    "model.num_latents=8",
    "features.num_context=6",
    "features.num_polylines=4",
    "num_workers=0",
    "progress=false",
    "num_threads=1",
    "val_windows=16",
    "val_rollout_windows=2",
    "val_rollouts=4",
)
