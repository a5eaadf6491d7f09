"""Sim agents (WOSAC style): the model drives every agent of a logged scene, closed loop.

    pre = load_pretrained("runs/ft")
    sim = simulate_agents(pre, scene, num_rollouts=32, seed=0)     # -> SimRollouts
    sim.x.shape                                                    # (32, N, 80) at 10 Hz
    save_rollouts(sim, "out/rollouts")                             # out/rollouts/<id>.npz

The loop starts at `scene.current_step` (WOMD 10, AV2 49) and simulates every agent valid
there (vehicles, pedestrians, cyclists): the agents WOSAC asks for. Agents that appear in the
log only later are not simulated and are absent from the rollout scene after current_step
(the simulator may not see the log's future).

Every token step (0.5 s) the rolled-out history of every agent becomes windows
(`motionlm.features.make_window`), the model samples one token per modeled agent (jointly
within a window), tokens decode to poses 0.5 s ahead, and poses are interpolated to 10 Hz:
positions by a cubic Hermite segment whose start tangent is the agent's current velocity and
whose end tangent is the segment's chord (velocity is continuous at every segment start),
headings linearly along the wrapped difference.

Agent groups: a window decodes only A = features.num_modeled agents. The simulated agents are
split once, at current_step, into greedy groups: in order (SDC, agents to predict, then the
others by track index) the first unassigned agent centres a window that models it and its
A - 1 nearest unassigned neighbours within `features.agent_radius`. Each agent belongs to
exactly one group, for the whole rollout; every window still sees its N nearest agents as
context, whatever their group. A modeled slot the window cannot give (a group member moved
beyond agent_radius of its centre) moves at constant velocity for that token step.

Batching: all windows x rollouts of one scene go through one model call per token step
(B = G * R windows, one sampled rollout each), which is what makes 32 rollouts affordable.
Deterministic for a seed: one torch Generator drives every sample, in a fixed order.

Elevation: Scene has no z, so `SimRollouts.z` is zeros. A WOSAC submission needs center_z
(the official metric computes 3D distances): fill it from the log's z at current_step per
object (held constant), which needs the Scenario's z that our WOMD reader does not keep.

Horizon: WOSAC wants 80 steps (8 s) after current_step. By default the horizon is clipped to
the steps the log has after current_step (AV2 logs 60), so rollouts can be scored against
the log; `clip_to_log=False` simulates the full horizon anyway.

Only numpy, torch and motionlm core here (no motionlm.eval / motionlm.train).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from motionlm.features import FeatureConfig, make_window, stack_windows
from motionlm.scene import ROLE_PREDICT, ROLE_SDC, Scene, wrap_angle

WOSAC_ROLLOUTS = 32
WOSAC_STEPS = 80  # 8 s at 10 Hz after current_step
SIM_AGENTS_TOP_P = 0.95
"""Nucleus mass of sim-agent sampling: realism scores the *distribution* of rollouts, so the
tail is kept wider than closed-loop driving's 0.5 (motionlm.agent.policy.CLOSED_LOOP_TOP_P)."""


class SimAgentsError(ValueError):
    """Bad input to the sim-agents loop or a bad rollout file (the message names it)."""


@dataclass(frozen=True)
class SimRollouts:
    """R joint rollouts of the N simulated objects, S steps at 10 Hz after current_step."""

    scenario_id: str
    object_id: np.ndarray  # (N,) int64, the log's track ids (WOSAC object_id)
    x: np.ndarray  # (R, N, S) float32, world frame, metres
    y: np.ndarray  # (R, N, S) float32
    z: np.ndarray  # (R, N, S) float32, zeros (Scene has no elevation; see module docstring)
    heading: np.ndarray  # (R, N, S) float32, radians wrapped to (-pi, pi]
    valid: np.ndarray  # (R, N, S) bool (simulated: all True; the log baseline: the log's)
    current_step: int = 10  # the scene step the rollouts start after
    dt: float = 0.1

    @property
    def num_rollouts(self) -> int:
        return int(self.x.shape[0])

    @property
    def num_objects(self) -> int:
        return int(self.x.shape[1])

    @property
    def num_steps(self) -> int:
        return int(self.x.shape[2])

    def validate(self, where: str = "SimRollouts") -> SimRollouts:
        """Check shapes, dtypes and finiteness; SimAgentsError names `where` and the field."""
        oid = np.asarray(self.object_id)
        if oid.ndim != 1 or not np.issubdtype(oid.dtype, np.integer):
            raise SimAgentsError(f"{where}: key 'object_id' must be (N,) integers, got {oid.shape}")
        if len(np.unique(oid)) != len(oid):
            raise SimAgentsError(f"{where}: key 'object_id' has duplicates")
        shape = np.asarray(self.x).shape
        if len(shape) != 3 or shape[1] != len(oid):
            raise SimAgentsError(
                f"{where}: key 'center_x' has shape {shape}, expected (R, N={len(oid)}, S)"
            )
        for key, arr in (("center_x", self.x), ("center_y", self.y), ("center_z", self.z)):
            _check_float(arr, shape, key, where)
        _check_float(self.heading, shape, "heading", where)
        v = np.asarray(self.valid)
        if v.shape != shape or v.dtype != np.bool_:
            raise SimAgentsError(
                f"{where}: key 'valid' must be bool of shape {shape}, got {v.dtype} {v.shape}"
            )
        return self


def _check_float(arr: Any, shape: tuple[int, ...], key: str, where: str) -> None:
    a = np.asarray(arr)
    if a.shape != shape or not np.issubdtype(a.dtype, np.floating):
        raise SimAgentsError(
            f"{where}: key {key!r} must be float of shape {shape}, got {a.dtype} {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise SimAgentsError(f"{where}: key {key!r} has non-finite values")


# ------------------------------------------------------------------------------ helpers


def simulated_agents(scene: Scene) -> np.ndarray:
    """(N,) scene agent indices WOSAC simulates: every agent valid at current_step."""
    cs = _current_step(scene)
    return np.flatnonzero(scene.tracks.valid[:, cs]).astype(np.int64)


def _current_step(scene: Scene) -> int:
    cs = int(scene.current_step)
    if cs < 0:
        raise SimAgentsError(
            f"scene {scene.scene_id!r}: current_step is -1 (a simulated scene); sim agents "
            "needs a logged scenario (WOMD, AV2)"
        )
    return cs


def horizon_for(scene: Scene, horizon_steps: int = WOSAC_STEPS, clip_to_log: bool = True) -> int:
    """Steps to simulate: `horizon_steps`, clipped to the log's steps after current_step."""
    if horizon_steps < 1:
        raise SimAgentsError(f"horizon_steps={horizon_steps}: must be >= 1")
    left = scene.tracks.num_steps - 1 - _current_step(scene)
    S = min(horizon_steps, left) if clip_to_log else horizon_steps
    if S < 1:
        raise SimAgentsError(f"scene {scene.scene_id!r}: no logged step after current_step")
    return int(S)


def _log_velocity(scene: Scene, agents: np.ndarray, t: int) -> np.ndarray:
    """(N, 2) world velocity at step t: the last 0.1 s displacement where both steps are
    logged, else speed along heading."""
    tr = scene.tracks
    sp = tr.speed[agents, t].astype(np.float64)
    h = tr.heading[agents, t].astype(np.float64)
    vel = sp[:, None] * np.stack([np.cos(h), np.sin(h)], -1)
    if t >= 1:
        ok = tr.valid[agents, t - 1] & tr.valid[agents, t]
        diff = (tr.xy[agents, t] - tr.xy[agents, t - 1]).astype(np.float64) / scene.dt
        vel = np.where(ok[:, None], diff, vel)
    return vel


def _rollouts(scene: Scene, agents: np.ndarray, xy, heading, valid, S: int) -> SimRollouts:
    R = xy.shape[0]
    return SimRollouts(
        scenario_id=str(scene.scene_id),
        object_id=scene.tracks.track_id[agents].astype(np.int64),
        x=np.ascontiguousarray(xy[..., 0], np.float32),
        y=np.ascontiguousarray(xy[..., 1], np.float32),
        z=np.zeros((R, len(agents), S), np.float32),
        heading=np.asarray(wrap_angle(heading), np.float32),
        valid=np.asarray(valid, bool),
        current_step=_current_step(scene),
        dt=float(scene.dt),
    ).validate()


# ---------------------------------------------------------------------------- baselines


def logged_rollouts(
    scene: Scene,
    num_rollouts: int = WOSAC_ROLLOUTS,
    horizon_steps: int = WOSAC_STEPS,
    clip_to_log: bool = True,
) -> SimRollouts:
    """The log itself as R identical rollouts (the realism ceiling). Steps where the log has
    no pose hold the last logged one and are marked invalid."""
    cs = _current_step(scene)
    S = horizon_for(scene, horizon_steps, clip_to_log)
    agents = simulated_agents(scene)
    tr = scene.tracks
    steps = np.minimum(np.arange(cs + 1, cs + 1 + S), tr.num_steps - 1)
    v = tr.valid[agents][:, steps] & (np.arange(cs + 1, cs + 1 + S) < tr.num_steps)
    xy = tr.xy[agents][:, steps].astype(np.float64)
    hd = tr.heading[agents][:, steps].astype(np.float64)
    last_xy = tr.xy[agents, cs].astype(np.float64)
    last_h = tr.heading[agents, cs].astype(np.float64)
    for s in range(S):  # hold the last logged pose over gaps
        xy[:, s] = np.where(v[:, s, None], xy[:, s], last_xy)
        hd[:, s] = np.where(v[:, s], hd[:, s], last_h)
        last_xy, last_h = xy[:, s], hd[:, s]
    rep = lambda a: np.repeat(a[None], num_rollouts, axis=0)  # noqa: E731
    return _rollouts(scene, agents, rep(xy), rep(hd), rep(v), S)


def constant_velocity_rollouts(
    scene: Scene,
    num_rollouts: int = WOSAC_ROLLOUTS,
    horizon_steps: int = WOSAC_STEPS,
    clip_to_log: bool = True,
) -> SimRollouts:
    """Every agent keeps its velocity and heading at current_step (R identical rollouts)."""
    cs = _current_step(scene)
    S = horizon_for(scene, horizon_steps, clip_to_log)
    agents = simulated_agents(scene)
    tr = scene.tracks
    vel = _log_velocity(scene, agents, cs)
    t = scene.dt * np.arange(1, S + 1)
    xy = tr.xy[agents, cs].astype(np.float64)[:, None] + vel[:, None] * t[None, :, None]
    hd = np.repeat(tr.heading[agents, cs].astype(np.float64)[:, None], S, axis=1)
    rep = lambda a: np.repeat(a[None], num_rollouts, axis=0)  # noqa: E731
    return _rollouts(
        scene, agents, rep(xy), rep(hd), np.ones((num_rollouts, len(agents), S), bool), S
    )


# ----------------------------------------------------------------------------- sampling


Sampler = Callable[[Mapping[str, np.ndarray], torch.Generator], tuple[np.ndarray, np.ndarray]]
"""sampler(batch, generator) -> (xy (B, A, 2), heading (B, A)): each modeled agent's pose one
token step after t0, in its window's frame. An object with this call, a `features`
(FeatureConfig) and optionally a `device` attribute can replace a checkpoint."""


class ModelSampler:
    """Next-token poses from a loaded checkpoint (`motionlm.checkpoint.Pretrained`)."""

    def __init__(
        self,
        pretrained: Any,
        temperature: float = 1.0,
        top_p: float = SIM_AGENTS_TOP_P,
        top_k: int = 0,
    ) -> None:
        self.pre = pretrained
        self.features: FeatureConfig = pretrained.features
        self.device = pretrained.model.device
        self.temperature, self.top_p, self.top_k = float(temperature), float(top_p), int(top_k)
        pretrained.model.cfg.check_vocab(pretrained.tokenizer.vocab_size)

    def __call__(
        self, batch: Mapping[str, np.ndarray], generator: torch.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        from motionlm.model import ModelInputs
        from motionlm.rollout import start_state

        model, tok = self.pre.model, self.pre.tokenizer
        inputs = ModelInputs.from_batch(dict(batch), model.device)
        with torch.no_grad():
            tokens = model.sample(
                inputs,
                1,
                generator,
                temperature=self.temperature,
                top_k=self.top_k,
                top_p=self.top_p,
                num_steps=1,
            ).cpu()  # (B, 1, A, 1)
            xy, heading = tok.decode(tokens, start_state(batch, tokens.shape[2], 1))
        return xy[:, 0, :, 0].double().numpy(), heading[:, 0, :, 0].double().numpy()


def agent_groups(
    scene: Scene, agents: np.ndarray, t: int, num_modeled: int, radius: float
) -> list[np.ndarray]:
    """Greedy groups of at most `num_modeled` scene agent indices (see module docstring)."""
    tr = scene.tracks
    role = tr.role.astype(np.int64)[agents]
    rank = np.where(role & ROLE_SDC, 0, np.where(role & ROLE_PREDICT, 1, 2))
    order = agents[np.lexsort((agents, rank))]
    xy = tr.xy[:, t].astype(np.float64)
    free = set(int(a) for a in agents)
    groups: list[np.ndarray] = []
    for c in order:
        c = int(c)
        if c not in free:
            continue
        free.discard(c)
        cand = np.array(sorted(free), np.int64)
        members = [c]
        if len(cand) and num_modeled > 1:
            d = np.linalg.norm(xy[cand] - xy[c], axis=-1)
            near = cand[np.argsort(d, kind="stable")][d[np.argsort(d, kind="stable")] <= radius]
            members += [int(m) for m in near[: num_modeled - 1]]
        free.difference_update(members)
        groups.append(np.array(members, np.int64))
    return groups


def _hermite(p0, v0, p1, T: float, k: int) -> np.ndarray:
    """(..., k, 2) positions at T*i/k, i = 1..k, of the cubic from p0 (tangent v0 m/s) to p1
    (tangent: the chord)."""
    s = np.arange(1, k + 1) / k
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    m0, m1 = v0 * T, p1 - p0
    return (
        h00[:, None] * p0[..., None, :]
        + h10[:, None] * m0[..., None, :]
        + h01[:, None] * p1[..., None, :]
        + h11[:, None] * m1[..., None, :]
    )


def simulate_agents(
    model: Any,
    scene: Scene,
    num_rollouts: int = WOSAC_ROLLOUTS,
    seed: int = 0,
    temperature: float = 1.0,
    top_p: float = SIM_AGENTS_TOP_P,
    horizon_steps: int = WOSAC_STEPS,
    clip_to_log: bool = True,
    top_k: int = 0,
) -> SimRollouts:
    """Closed-loop rollouts of every agent valid at current_step (see module docstring).

    model: a `Pretrained` (load_pretrained) or a `Sampler` object with `.features`.
    Returns SimRollouts (R, N, S) with S = horizon_for(scene, horizon_steps, clip_to_log)."""
    if num_rollouts < 1:
        raise SimAgentsError(f"num_rollouts={num_rollouts}: must be >= 1")
    sampler = model if callable(model) else ModelSampler(model, temperature, top_p, top_k)
    f: FeatureConfig = sampler.features
    if abs(scene.dt - f.dt) > 1e-6:
        raise SimAgentsError(
            f"scene {scene.scene_id!r}: dt={scene.dt} does not match the model's dt={f.dt}"
        )
    cs = _current_step(scene)
    S = horizon_for(scene, horizon_steps, clip_to_log)
    k, A, R = f.steps_per_token, f.num_modeled, int(num_rollouts)
    n_tok = math.ceil(S / k)
    tr = scene.tracks
    agents = simulated_agents(scene)
    n_all, total = tr.num_agents, cs + 1 + n_tok * k

    # Rolled-out state of every scene agent: the log up to current_step, then the simulation.
    xy = np.zeros((R, n_all, total, 2), np.float64)
    hd = np.zeros((R, n_all, total), np.float64)
    sp = np.zeros((R, n_all, total), np.float64)
    ok = np.zeros((R, n_all, total), bool)
    xy[:, :, : cs + 1] = tr.xy[:, : cs + 1]
    hd[:, :, : cs + 1] = tr.heading[:, : cs + 1]
    sp[:, :, : cs + 1] = tr.speed[:, : cs + 1]
    ok[:, :, : cs + 1] = tr.valid[:, : cs + 1]
    vel = np.repeat(_log_velocity(scene, agents, cs)[None], R, axis=0)  # (R, N, 2)
    pos_of = {int(a): i for i, a in enumerate(agents)}

    groups = agent_groups(scene, agents, cs, A, f.agent_radius)
    gen = torch.Generator(device=getattr(sampler, "device", "cpu")).manual_seed(int(seed))
    for j in range(n_tok):
        t0 = cs + j * k
        windows: list[Any] = []
        slots: list[tuple[int, int, int, int]] = []  # (rollout, agent index, window row, slot)
        # Only the steps a window reads (its history and the start delta's step): cutting
        # the rest keeps make_window's per-agent gathers small.
        lo = max(0, t0 - max(f.history_steps, k))
        cut = slice(lo, t0 + 1)
        for r in range(R):
            tracks_r = dataclasses.replace(
                tr,
                xy=xy[r, :, cut].astype(np.float32),
                heading=hd[r, :, cut].astype(np.float32),
                speed=sp[r, :, cut].astype(np.float32),
                valid=ok[r, :, cut],
            )
            scene_r = dataclasses.replace(scene, tracks=tracks_r)
            for g in groups:
                w = make_window(scene_r, t0 - lo, int(g[0]), f, priority=[int(a) for a in g[1:]])
                row = len(windows)
                windows.append(w)
                modeled = list(w.agent_index[:A])
                for a in g:
                    if int(a) in modeled:
                        slots.append((r, int(a), row, modeled.index(int(a))))
        batch = stack_windows(windows)
        nxt_xy, nxt_h = sampler(batch, gen)  # (B, A, 2), (B, A) window frame
        nxt_xy, nxt_h = np.asarray(nxt_xy, np.float64), np.asarray(nxt_h, np.float64)
        # Default: constant velocity (for members no window could model).
        p0 = xy[:, agents, t0]  # (R, N, 2)
        h0 = hd[:, agents, t0]
        p1 = p0 + vel * f.token_dt
        h1 = h0.copy()
        if slots:
            rr, aa, bb, ss = (np.array(c) for c in zip(*slots))
            origins = np.stack([windows[b].origin for b in bb])  # (P, 3)
            c, s = np.cos(origins[:, 2]), np.sin(origins[:, 2])
            lx, ly = nxt_xy[bb, ss, 0], nxt_xy[bb, ss, 1]
            ni = np.array([pos_of[a] for a in aa])
            p1[rr, ni] = np.stack(
                [c * lx - s * ly + origins[:, 0], s * lx + c * ly + origins[:, 1]], -1
            )
            h1[rr, ni] = nxt_h[bb, ss] + origins[:, 2]
        seg = _hermite(p0, vel, p1, f.token_dt, k)  # (R, N, k, 2)
        dh = wrap_angle(h1 - h0)
        frac = np.arange(1, k + 1) / k
        steps = np.arange(t0 + 1, t0 + k + 1)
        prev = np.concatenate([p0[:, :, None], seg[:, :, :-1]], axis=2)
        d = seg - prev
        heads = h0[..., None] + dh[..., None] * frac
        for i, a in enumerate(agents):
            xy[:, a, steps] = seg[:, i]
            hd[:, a, steps] = wrap_angle(heads[:, i])
            sp[:, a, steps] = (
                d[:, i, :, 0] * np.cos(heads[:, i]) + d[:, i, :, 1] * np.sin(heads[:, i])
            ) / f.dt
            ok[:, a, steps] = True
        vel = (p1 - p0) / f.token_dt  # the segment's end tangent: the next start velocity
    out_steps = np.arange(cs + 1, cs + 1 + S)
    return _rollouts(
        scene,
        agents,
        xy[:, agents][:, :, out_steps],
        hd[:, agents][:, :, out_steps],
        np.ones((R, len(agents), S), bool),
        S,
    )


# -------------------------------------------------------------------------- file format

ROLLOUT_FORMAT = "motionlm-sim-rollouts"
ROLLOUT_FORMAT_VERSION = 1
ROLLOUT_KEYS: dict[str, str] = {
    "format": "() str, ROLLOUT_FORMAT",
    "format_version": "() int, ROLLOUT_FORMAT_VERSION",
    "scenario_id": "() str -> ScenarioRollouts.scenario_id",
    "object_id": "(N,) int64 -> SimulatedTrajectory.object_id (the same N in every JointScene)",
    "center_x": "(R, N, S) float32 -> joint_scenes[r].simulated_trajectories[n].center_x",
    "center_y": "(R, N, S) float32 -> ... .center_y",
    "center_z": "(R, N, S) float32 -> ... .center_z (zeros: fill from the log for WOSAC)",
    "heading": "(R, N, S) float32 -> ... .heading",
    "valid": "(R, N, S) bool, not in the proto (WOSAC assumes every step valid)",
    "current_step": "() int, the scene step the rollouts start after (WOSAC: 10)",
    "dt": "() float, seconds per step (WOSAC: 0.1)",
}
__doc__ += (
    "\nRollout files (`save_rollouts` / `load_rollouts`): one `<scenario_id>.npz` per scenario,\n"
    "uncompressed, keys (they map one-to-one onto a WOSAC ScenarioRollouts proto with R = 32\n"
    "JointScenes of N SimulatedTrajectory, S = 80 steps; `encode_scenario_rollouts` writes\n"
    "those wire bytes):\n\n" + "\n".join(f"    {k:<15} {v}" for k, v in ROLLOUT_KEYS.items()) + "\n"
)


def rollout_path(out_dir: str | Any, scenario_id: str) -> Any:
    """Where `save_rollouts` writes a scenario: OUT_DIR/<scenario_id>.npz (a safe name)."""
    from pathlib import Path

    safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in str(scenario_id))
    return Path(out_dir) / f"{safe}.npz"


def save_rollouts(sim: SimRollouts, out_dir: str | Any) -> Any:
    """Write `sim` as OUT_DIR/<scenario_id>.npz (keys: ROLLOUT_KEYS); returns the path."""
    import os

    sim.validate()
    path = rollout_path(out_dir, sim.scenario_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(
        tmp,
        format=np.array(ROLLOUT_FORMAT),
        format_version=np.array(ROLLOUT_FORMAT_VERSION, np.int64),
        scenario_id=np.array(str(sim.scenario_id)),
        object_id=np.asarray(sim.object_id, np.int64),
        center_x=np.asarray(sim.x, np.float32),
        center_y=np.asarray(sim.y, np.float32),
        center_z=np.asarray(sim.z, np.float32),
        heading=np.asarray(sim.heading, np.float32),
        valid=np.asarray(sim.valid, bool),
        current_step=np.array(int(sim.current_step), np.int64),
        dt=np.array(float(sim.dt), np.float64),
    )
    os.replace(tmp, path)
    return path


def load_rollouts(path: str | Any) -> SimRollouts:
    """Read a rollout file; SimAgentsError names the file and the bad key."""
    from pathlib import Path

    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise SimAgentsError(f"{path}: not a readable .npz rollout file ({e})") from None
    with data:
        missing = [k for k in ROLLOUT_KEYS if k not in data.files]
        if missing:
            raise SimAgentsError(f"{path}: missing key {missing[0]!r}")
        unknown = sorted(set(data.files) - set(ROLLOUT_KEYS))
        if unknown:
            raise SimAgentsError(f"{path}: unknown key {unknown[0]!r}")
        arr = {k: data[k] for k in ROLLOUT_KEYS}
    if str(arr["format"]) != ROLLOUT_FORMAT:
        raise SimAgentsError(
            f"{path}: key 'format' is {str(arr['format'])!r}, expected {ROLLOUT_FORMAT!r}"
        )
    if int(arr["format_version"]) != ROLLOUT_FORMAT_VERSION:
        raise SimAgentsError(
            f"{path}: key 'format_version' is {int(arr['format_version'])}, this reader "
            f"knows {ROLLOUT_FORMAT_VERSION}"
        )
    for key in ("scenario_id", "current_step", "dt"):
        if arr[key].ndim != 0:
            raise SimAgentsError(
                f"{path}: key {key!r} must be a scalar, got shape {arr[key].shape}"
            )
    sim = SimRollouts(
        scenario_id=str(arr["scenario_id"]),
        object_id=arr["object_id"],
        x=arr["center_x"],
        y=arr["center_y"],
        z=arr["center_z"],
        heading=arr["heading"],
        valid=arr["valid"],
        current_step=int(arr["current_step"]),
        dt=float(arr["dt"]),
    )
    return sim.validate(str(path))


# ------------------------------------------------------------------- protobuf wire bytes
# sim_agents_submission.proto (waymo.open_dataset, proto2): ScenarioRollouts {1: string
# scenario_id, 2: JointScene joint_scenes}; JointScene {1: SimulatedTrajectory
# simulated_trajectories}; SimulatedTrajectory {2..5: packed float center_x, center_y,
# center_z, heading; 6: int32 object_id}.


def _varint(n: int) -> bytes:
    n &= (1 << 64) - 1  # negative int32 values: ten-byte two's complement, as protobuf does
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _len_field(field: int, payload: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def encode_scenario_rollouts(sim: SimRollouts) -> bytes:
    """The WOSAC `ScenarioRollouts` message of `sim`, serialized (protobuf wire format).
    A WOSAC submission needs R = 32 and S = 80 and a real center_z (see module docstring);
    this encoder writes whatever `sim` holds."""
    sim.validate()
    oid = np.asarray(sim.object_id, np.int64)
    if np.any(oid < -(2**31)) or np.any(oid >= 2**31):
        raise SimAgentsError(f"{sim.scenario_id}: key 'object_id' does not fit int32")
    cols = [np.asarray(a, "<f4") for a in (sim.x, sim.y, sim.z, sim.heading)]
    scenes = []
    for r in range(sim.num_rollouts):
        trajs = []
        for n in range(sim.num_objects):
            body = b"".join(_len_field(2 + i, c[r, n].tobytes()) for i, c in enumerate(cols))
            body += _varint(6 << 3 | 0) + _varint(int(oid[n]))
            trajs.append(_len_field(1, body))
        scenes.append(_len_field(2, b"".join(trajs)))
    return _len_field(1, str(sim.scenario_id).encode()) + b"".join(scenes)


def objects_to_score(scene: Scene, agents: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
    """(E,) scene agent indices WOSAC scores: the SDC and the agents to predict among the
    simulated ones (every simulated agent where the log marks none)."""
    sim = simulated_agents(scene) if agents is None else np.asarray(agents, np.int64)
    role = scene.tracks.role.astype(np.int64)[sim]
    scored = sim[(role & (ROLE_SDC | ROLE_PREDICT)) != 0]
    return scored if len(scored) else sim
