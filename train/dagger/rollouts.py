"""DAgger rollouts: drive one episode with the DAgger mixture or the HG-DAgger gate, and
label the visited replan states with the expert's continuation from each.

    log = rollout_episode(env, seed, learner, Expert(env), cfg, beta=0.5, round_index=0)
    log.labels          # [Label(step, xy, heading, speed, reason)], world frame, 10 Hz
    log.interventions   # HG-DAgger: one dict per gate firing (step, reason, ttc, ego, ...)
    log.actions         # the exact env actions: a scenario's replayable prefix

    logs = rollout_episodes(envs, seeds, learner_factory, lambda e: Expert(e), cfg, 0.5, 0)
    # len(envs) episodes at a time in lockstep, the learners' replans batched into one model
    # call (motionlm.agent.batching); the same logs as rollout_episode seed by seed
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from motionlm.agent.controller import ego_state
from motionlm.agent.policy import reset_policy
from motionlm.scene import Scene
from motionlm.train.dagger.config import DaggerConfig, label_steps
from motionlm.train.dagger.gates import InterventionGate, lead_ttc, plan_discrepancy


@dataclass(frozen=True)
class Label:
    """The expert continuation from one visited state of an episode."""

    step: int  # t0: the scene step of the labelled state
    xy: np.ndarray  # (S, 2) float64 world frame, steps t0+1 .. t0+S
    heading: np.ndarray  # (S,) float64
    speed: np.ndarray  # (S,) float64
    reason: str  # "dagger" (every state) or the gate that fired


@dataclass(frozen=True)
class RolloutLog:
    """One DAgger rollout: the scene, labels, interventions and the exact env actions.

    Not motionlm.eval.metrics.EpisodeLog (a closed-loop episode's controls and timings, the
    input of the metrics): this one carries what a round stores (labels, scenario prefixes).
    """

    seed: int
    scene: Scene
    labels: list[Label]
    interventions: list[dict[str, Any]]
    actions: np.ndarray  # (steps, 2) float64 env-normalised actions as passed to env.step
    target_speed: np.ndarray  # (steps,) the ego's target_speed before each env.step
    expert_steps: int  # frames the expert drove
    learner_crashed: bool  # the ego crashed while the learner drove
    crashed: bool
    # the rollout ended because the ego was off the road for cfg.offroad_end_s ...
    ended_offroad: bool
    offroad_step: int | None  # ... since this step (None: it did not)
    progress_m: float
    label_time_s: float  # wall time spent in Expert.continuation
    wall_s: float


def chosen_plan(policy: Any) -> np.ndarray | None:
    """The learner's chosen plan (T, 2) world frame at the token rate, from `last_plan`."""
    plan = getattr(policy, "last_plan", None)
    if not isinstance(plan, dict):
        return None
    for key in ("chosen", "chosen_xy", "plan", "chosen_plan"):
        if key in plan and plan[key] is not None:
            return np.asarray(plan[key], np.float64).reshape(-1, 2)
    return None


def rollout_episode(
    env: Any,
    seed: int,
    learner: Any,
    expert: Any,
    cfg: DaggerConfig,
    beta: float,
    round_index: int,
    recorder_factory: Callable[[Any], Any] | None = None,
) -> RolloutLog:
    """Drive one episode with the DAgger mixture or the HG-DAgger gate; label states.

    The learner shares the episode's SceneRecorder and is asked to act every frame, whoever
    drives (its plan feeds the discrepancy gate, and its replan clock stays aligned with the
    label interval). The mixture coin is a numpy Generator seeded from (seed, round), separate from
    the simulator's RNG, so the same round replays identically.
    """
    from motionlm.sim import env_action, make_recorder
    from motionlm.sim.recorder import on_drivable_area

    t_start = time.perf_counter()
    env.reset(seed=seed)
    u = env.unwrapped
    dt = 1.0 / float(u.config["policy_frequency"])
    S = label_steps(cfg, dt)
    k = cfg.replan_every_steps
    rec = (recorder_factory or (lambda e: make_recorder(e, ego_label="learner")))(env)
    reset_policy(learner, env, seed, rec)
    gate = InterventionGate(cfg.gate, dt)
    coin = np.random.default_rng([seed, round_index, 7])
    gated = gate.enabled
    need_disc = "discrepancy" in cfg.gate.kinds
    labels: list[Label] = []
    interventions: list[dict[str, Any]] = []
    actions: list[np.ndarray] = []
    target_speeds: list[float] = []
    expert_drives = False
    expert_steps = 0
    learner_crashed = False
    offroad_steps = 0
    offroad_end = None if cfg.offroad_end_s is None else max(1, round(cfg.offroad_end_s / dt))
    ended_offroad = False
    label_time = 0.0
    x0 = float(u.vehicle.position[0])
    step = 0
    current: dict[str, Any] | None = None
    while True:
        replan = step % k == 0
        cont = None
        if replan and (not gated or need_disc or gate.active):
            t0 = time.perf_counter()
            cont = expert.continuation(env, S)
            label_time += time.perf_counter() - t0
        # The learner's control (and plan) for this frame.
        learner_control = learner.act(env)
        if gated:
            disc = None
            if need_disc and cont is not None:
                plan = chosen_plan(learner)
                if plan is not None:
                    expert_tok = cont[0][k - 1 :: k]  # (S/k, 2) at the token rate
                    disc = plan_discrepancy(plan, expert_tok)
            was_active = gate.active
            expert_drives, reason = gate.update(ttc=lead_ttc(env, rec), discrepancy=disc)
            if reason:
                current = {
                    "round": round_index,
                    "seed": seed,
                    "step": step,
                    "time_s": round(step * dt, 3),
                    "reason": reason,
                    "ttc": _finite(gate._ttc),
                    "discrepancy": _finite(gate._disc),
                    "ego": ego_state(env).to_dict(),
                }
                interventions.append(current)
            elif was_active and not expert_drives and current is not None:
                current["duration_s"] = round(step * dt - current["time_s"], 3)
                current = None
            if expert_drives and replan and cont is None:
                t0 = time.perf_counter()
                cont = expert.continuation(env, S)
                label_time += time.perf_counter() - t0
            if expert_drives and cont is not None:
                labels.append(Label(step, *cont, reason=(current or {}).get("reason", "gate")))
        else:
            if replan:
                expert_drives = bool(coin.random() < beta)
                if cont is not None:
                    labels.append(Label(step, *cont, reason="dagger"))
        if expert_drives:
            control = expert.act(u.vehicle)
            expert_steps += 1
        else:
            control = learner_control
        a = env_action(env, control)
        actions.append(np.asarray(a, np.float64))
        target_speeds.append(float(getattr(u.vehicle, "target_speed", 0.0)))
        _, _, terminated, truncated, _ = env.step(a)
        rec.record()
        step += 1
        if bool(u.vehicle.crashed):
            learner_crashed = not expert_drives
            break
        offroad_steps = 0 if on_drivable_area(u.vehicle) else offroad_steps + 1
        if offroad_end is not None and offroad_steps >= offroad_end:
            ended_offroad = True
            break
        if terminated or truncated:
            break
    if current is not None:
        current["duration_s"] = round(step * dt - current["time_s"], 3)
    scene = rec.scene(f"dagger-r{round_index:03d}-s{seed}", seed=seed)
    return RolloutLog(
        seed=seed,
        scene=scene,
        labels=labels,
        interventions=interventions,
        actions=np.stack(actions) if actions else np.zeros((0, 2)),
        target_speed=np.asarray(target_speeds, np.float64),
        expert_steps=expert_steps,
        learner_crashed=learner_crashed,
        crashed=bool(u.vehicle.crashed),
        ended_offroad=ended_offroad,
        offroad_step=step - offroad_steps if ended_offroad else None,
        progress_m=float(u.vehicle.position[0] - x0),
        label_time_s=label_time,
        wall_s=time.perf_counter() - t_start,
    )


def rollout_episodes(
    envs: Sequence[Any],
    seeds: Sequence[int],
    learner_factory: Callable[[], Any],
    expert_factory: Callable[[Any], Any],
    cfg: DaggerConfig,
    beta: float,
    round_index: int,
    progress: Callable[[int], Any] | None = None,
) -> list[RolloutLog]:
    """`rollout_episode` for every seed, len(envs) = E at a time in lockstep -> logs in seed
    order, identical to rolling the seeds out one by one in one env.

    Chunk k holds seeds[k*E : (k+1)*E]; episode i of a chunk drives envs[i] with its own
    learner (`learner_factory()` once, then replicas sharing the loaded model) and expert
    (`expert_factory(envs[i])`, made once per env as the sequential loop makes it once).
    The learners' replans are batched into one model call per step (`PlanBatcher`); an
    exception in one episode stops its chunk and is raised. `progress(n)` after each chunk.
    """
    from motionlm.agent.batching import PlanBatcher, attach, replicas, run_lockstep

    E = len(envs)
    if E < 1:
        raise ValueError("rollout_episodes: no envs")
    learners = replicas(learner_factory, min(E, len(seeds)))
    experts = [expert_factory(env) for env in envs[: len(learners)]]
    logs: list[RolloutLog] = []
    for k in range(0, len(seeds), E):
        chunk = [int(s) for s in seeds[k : k + E]]
        batcher = PlanBatcher(len(chunk))
        attach(learners[: len(chunk)], batcher)
        tasks = [
            functools.partial(
                rollout_episode, envs[i], s, learners[i], experts[i], cfg, beta, round_index
            )
            for i, s in enumerate(chunk)
        ]
        try:
            logs.extend(run_lockstep(tasks, batcher))
        finally:
            attach(learners[: len(chunk)], None)
        if progress is not None:
            progress(len(chunk))
    return logs


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None
