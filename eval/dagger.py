"""DAgger and HG-DAgger rounds in highway-env closed loop, with expert labels in token space.

    motionlm dagger --init runs/ft --data data/highway --rounds 3 --episodes 8 --out runs/dagger
    motionlm dagger --init runs/ft --data data/highway --rounds 3 --episodes 8 --out runs/hg \\
        --gate ttc,discrepancy gate.ttc_threshold=2.0 train_steps=300
    motionlm dagger ... --out runs/dagger          # rerun: continues after the last finished round

Each round r (0-based) of R:

1. Roll out N episodes on seeds ``seed + r * N + i`` (default base 200000, disjoint from the
   evaluation seeds 100000+). Plain DAgger mixes: at every replan interval (0.5 s) the expert
   drives with probability beta_r (linear ``beta0 * (1 - r / R)`` or exponential
   ``beta0 * p ** r``), else the learner. HG-DAgger (``--gate``): the learner drives until a
   gate (`motionlm.eval.gates`) fires, then the expert until it releases.
2. Label visited replan states (every state in DAgger, only intervention states in
   HG-DAgger) with the ego's expert continuation from that exact state
   (`Expert.continuation`: a deepcopy of the simulator after ``simplify()``) over the label
   horizon. Default 4 s = 8 tokens: the continuation is a counterfactual, and the longer it
   runs the more it depends on how the NPCs would react to the expert rather than to what was
   logged (and a 4 s look-ahead costs ~0.06 s per state after simplify; 8 s costs twice
   that for labels of little value beyond the decoder's replan interval of 0.5 s).
3. Store the round append-only as RUN/rounds/NNN/: the rollout scenes (`write_dataset`, ego
   driver label "learner"), labels.safetensors (per labelled state: scene index, t0 step,
   expert future xy / heading / speed at 10 Hz in the world frame over the horizon, valid;
   provenance round / seed / step), interventions.jsonl, and new regression scenarios in
   RUN/scenarios/ (`motionlm.scenario`).
4. Fine-tune (`motionlm.train.loop.train`) from the previous round's checkpoint
   (``train_from=init``: from the --init checkpoint, i.e. retrain on the aggregate) on the good
   data plus every round's labelled windows so far (`LabelledWindows`: the window of a
   labelled state whose ego future is *replaced* by the expert continuation, tokenised with
   the checkpoint's tokenizer by the ordinary data pipeline; the other agents' futures are
   masked, so the loss is on the ego slot only for those windows).
5. Evaluate on held-out seeds with the closed-loop evaluator; write RUN/rounds/NNN/DONE last.
   A round is finished when DONE exists; a rerun removes a half-written round and continues.

Outputs: RUN/config.json, RUN/rounds.json + rounds.md (one row per round: beta, labels,
interventions per km, collision rate, progress, hard brakes, wall times) and rounds.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import shutil
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from motionlm.agent.policy import DAGGER_ROLLOUT_TOP_P, PLAN_STARTS, reset_policy
from motionlm.config import (
    apply_overrides,
    load_config,
    read_json,
    read_json_object,
    save_json,
    to_dict,
)
from motionlm.eval.gates import (
    GateConfig,
    InterventionGate,
    lead_ttc,
    parse_gate_kinds,
    plan_discrepancy,
)
from motionlm.scenario import make_scenario, write_scenario
from motionlm.scene import AgentTracks, Scene

log = logging.getLogger(__name__)

LABELS_FILE = "labels.safetensors"
INTERVENTIONS_FILE = "interventions.jsonl"
DONE_FILE = "DONE"
LABELS_FORMAT = "motionlm-dagger-labels"
LABELS_VERSION = 1


class DaggerError(ValueError):
    """Bad DAgger configuration or run directory (names the field / file)."""


@dataclass(frozen=True)
class DaggerConfig:
    """One DAgger / HG-DAgger run. Saved as RUN/config.json; `key=value` overrides apply."""

    rounds: int = 3
    episodes: int = 8  # rollout episodes per round
    beta: Literal["linear", "exp"] = "linear"
    beta0: float = 1.0  # round 0's expert share (1.0: round 0 is expert-driven)
    beta_decay: float = 0.5  # p of the exponential schedule beta0 * p ** r
    gate: GateConfig = field(default_factory=GateConfig)  # kinds=() is plain DAgger
    label_horizon_s: float = 4.0  # expert continuation per labelled state (see module doc)
    replan_every_steps: int = 5  # 0.5 s: mixture switching and label interval
    seed: int = 200000  # rollout seeds: seed + r * episodes + i
    env: str = "highway-v0"
    env_overrides: dict[str, Any] = field(default_factory=dict)
    # NPC driver mix (motionlm.sim.parse_mix). None = highway-env's own NPCs, which is what
    # the closed-loop evaluator (motionlm.eval.closed_loop) drives in: rollouts match eval.
    mix: dict[str, float] | None = None
    eval_episodes: int = 8
    eval_seed: int = 100000  # held-out evaluation seeds eval_seed + i
    eval_workers: int = 1
    eval_init: bool = True  # also evaluate the --init checkpoint (row "init")
    num_rollouts: int = 8  # learner policy: sampled futures per replan
    # Learner plan choice in rollouts and round evaluation (motionlm.agent.policy.PLAN_CHOICES):
    # "greedy" (argmax tokens, 1 rollout) visits the states the greedy policy drives into.
    plan_choice: Literal["mode", "greedy", "sample"] = "mode"
    # Learner decoding as `motionlm eval --plan-tokens / --plan-start` (None: all 16 tokens;
    # "trained": tokens start as the checkpoint's features.start_delta says).
    plan_tokens: int | None = None
    plan_start: Literal["trained", "velocity"] = "trained"
    # Nucleus mass of the learner's rollouts and round evaluations (see DAGGER_ROLLOUT_TOP_P).
    # It is not `motionlm eval`'s default (CLOSED_LOOP_TOP_P): round evaluations compare with
    # `motionlm eval --top-p <this>`.
    top_p: float = DAGGER_ROLLOUT_TOP_P
    # Who drives the rollouts instead of the learner (the mixture and labels stay as they
    # are): None = the learner (DAgger). A baseline name ("constant-velocity": a driver that
    # never brakes) visits the states just before a rear-end crash, which neither the
    # expert's logs nor a mostly-safe learner visit often: every replan is labelled by the
    # expert, as DAgger does, so it is a targeted source of braking labels (like DART /
    # ChauffeurNet's synthesized perturbations). Fine-tuning still starts from --init.
    # Measured (README, session 9): such labels change how often the model brakes, not when.
    rollout_policy: str | None = None
    train_steps: int = 300  # fine-tuning steps per round
    # Where each round's fine-tuning starts: "previous" = the last round's checkpoint (the
    # policy that just drove), "init" = the --init checkpoint, retrained on the whole
    # aggregate every round (Ross et al.'s DAgger retrains on D; no drift across rounds).
    train_from: Literal["previous", "init"] = "previous"
    train_overrides: tuple[str, ...] = ()  # TrainConfig key=value for the fine-tuning
    # Each round's labelled windows enter the sample stream this many times: a round has
    # ~10^2-10^3 labelled states against ~10^4-10^5 good-data windows, so 1 lets them drown.
    label_repeat: int = 1
    # If set, label_repeat is chosen per round so that the labelled windows of all rounds are
    # about this share of the fine-tuning stream (the rest: good data). Measured on
    # data/highway500: 640 labels at repeat 1 were 0.8% of the stream and DAgger barely moved.
    label_share: float | None = 0.3
    scenario_lead_s: float = 1.0  # a scenario starts the model this long before the event
    scenario_crash_lead_s: float = 3.0  # ... before a learner crash
    scenario_horizon_s: float = 5.0  # expected: no crash within this

    def __post_init__(self) -> None:
        if self.rounds < 1 or self.episodes < 1:
            raise DaggerError("DaggerConfig: rounds and episodes must be >= 1")
        if not 0.0 <= self.beta0 <= 1.0 or not 0.0 <= self.beta_decay <= 1.0:
            raise DaggerError("DaggerConfig: beta0 and beta_decay must be in [0, 1]")
        if self.label_horizon_s <= 0 or self.replan_every_steps < 1:
            raise DaggerError("DaggerConfig: label_horizon_s > 0 and replan_every_steps >= 1")
        if self.label_repeat < 1:
            raise DaggerError("DaggerConfig: label_repeat must be >= 1")
        if self.label_share is not None and not 0.0 < self.label_share < 1.0:
            raise DaggerError("DaggerConfig: label_share must be in (0, 1) or None")
        if self.plan_choice not in ("mode", "greedy", "sample"):
            raise DaggerError(
                f"DaggerConfig: plan_choice must be mode, greedy or sample, got "
                f"{self.plan_choice!r}"
            )
        if self.plan_tokens is not None and self.plan_tokens < 1:
            raise DaggerError(f"DaggerConfig: plan_tokens must be >= 1, got {self.plan_tokens}")
        if self.plan_start not in PLAN_STARTS:
            raise DaggerError(
                f"DaggerConfig: plan_start must be one of {PLAN_STARTS}, got {self.plan_start!r}"
            )
        if not 0.0 < self.top_p <= 1.0:
            raise DaggerError(f"DaggerConfig: top_p must be in (0, 1], got {self.top_p}")
        if self.rollout_policy is not None and _is_model(self.rollout_policy):
            raise DaggerError(
                "DaggerConfig: rollout_policy must be a built-in policy name "
                f"(constant-velocity, perturbed-expert, ...) or null, got {self.rollout_policy!r}"
            )
        if self.train_from not in ("previous", "init"):
            raise DaggerError(
                f"DaggerConfig: train_from must be 'previous' or 'init', got {self.train_from!r}"
            )
        if self.eval_episodes < 0 or self.train_steps < 0:
            raise DaggerError("DaggerConfig: eval_episodes and train_steps must be >= 0")
        lo, hi = self.seed, self.seed + 10_000 * self.episodes
        if lo < self.eval_seed + self.eval_episodes and self.eval_seed < hi:
            raise DaggerError(
                f"DaggerConfig: rollout seeds {lo}.. overlap the evaluation seeds "
                f"{self.eval_seed}..{self.eval_seed + self.eval_episodes - 1}"
            )


def beta_schedule(kind: str, beta0: float, r: int, rounds: int, decay: float = 0.5) -> float:
    """The expert's share in round r: linear ``beta0 * (1 - r / R)`` or ``beta0 * decay ** r``."""
    if kind == "linear":
        return float(beta0 * max(0.0, 1.0 - r / rounds))
    if kind == "exp":
        return float(beta0 * decay**r)
    raise DaggerError(f"beta schedule {kind!r}: expected 'linear' or 'exp'")


def round_seeds(cfg: DaggerConfig, r: int) -> list[int]:
    return [cfg.seed + r * cfg.episodes + i for i in range(cfg.episodes)]


def label_steps(cfg: DaggerConfig, dt: float = 0.1) -> int:
    return round(cfg.label_horizon_s / dt)


# ----------------------------------------------------------------------------- rollouts


@dataclass(frozen=True)
class Label:
    """The expert continuation from one visited state of an episode."""

    step: int  # t0: the scene step of the labelled state
    xy: np.ndarray  # (S, 2) float64 world frame, steps t0+1 .. t0+S
    heading: np.ndarray  # (S,) float64
    speed: np.ndarray  # (S,) float64
    reason: str  # "dagger" (every state) or the gate that fired


@dataclass(frozen=True)
class EpisodeLog:
    """One rollout: the scene, labels, interventions and the exact env actions."""

    seed: int
    scene: Scene
    labels: list[Label]
    interventions: list[dict[str, Any]]
    actions: np.ndarray  # (steps, 2) float64 env-normalised actions as passed to env.step
    target_speed: np.ndarray  # (steps,) the ego's target_speed before each env.step
    expert_steps: int  # frames the expert drove
    learner_crashed: bool  # the ego crashed while the learner drove
    crashed: bool
    progress_m: float
    label_time_s: float  # wall time spent in Expert.continuation
    wall_s: float


def _ego_state(env: Any) -> dict[str, float]:
    v = env.unwrapped.vehicle
    return {
        "x": float(v.position[0]),
        "y": float(v.position[1]),
        "heading": float(v.heading),
        "speed": float(v.speed),
    }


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
) -> EpisodeLog:
    """Drive one episode with the DAgger mixture or the HG-DAgger gate; label states.

    The learner shares the episode's SceneRecorder and is asked to act every frame, whoever
    drives (its plan feeds the discrepancy gate, and its replan clock stays aligned with the
    label interval). The mixture coin is a numpy Generator seeded from (seed, round), separate from
    the simulator's RNG, so the same round replays identically.
    """
    from motionlm.sim import SceneRecorder, env_action

    t_start = time.perf_counter()
    env.reset(seed=seed)
    u = env.unwrapped
    dt = 1.0 / float(u.config["policy_frequency"])
    S = label_steps(cfg, dt)
    k = cfg.replan_every_steps
    rec = (recorder_factory or (lambda e: SceneRecorder(e, ego_label="learner")))(env)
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
            expert_drives, reason = gate.update(ttc=lead_ttc(env), discrepancy=disc)
            if reason:
                current = {
                    "round": round_index,
                    "seed": seed,
                    "step": step,
                    "time_s": round(step * dt, 3),
                    "reason": reason,
                    "ttc": _finite(gate._ttc),
                    "discrepancy": _finite(gate._disc),
                    "ego": _ego_state(env),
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
        if terminated or truncated:
            break
    if current is not None:
        current["duration_s"] = round(step * dt - current["time_s"], 3)
    scene = rec.scene(f"dagger-r{round_index:03d}-s{seed}", seed=seed)
    return EpisodeLog(
        seed=seed,
        scene=scene,
        labels=labels,
        interventions=interventions,
        actions=np.stack(actions) if actions else np.zeros((0, 2)),
        target_speed=np.asarray(target_speeds, np.float64),
        expert_steps=expert_steps,
        learner_crashed=learner_crashed,
        crashed=bool(u.vehicle.crashed),
        progress_m=float(u.vehicle.position[0] - x0),
        label_time_s=label_time,
        wall_s=time.perf_counter() - t_start,
    )


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


# ----------------------------------------------------------------------------- storage


def save_labels(path: Path, episodes: Sequence[EpisodeLog], round_index: int, horizon: int) -> int:
    """Write labels.safetensors for a round; returns the number of labelled states."""
    from safetensors.numpy import save_file

    rows = [(si, lab, ep.seed) for si, ep in enumerate(episodes) for lab in ep.labels]
    L = len(rows)
    xy = np.zeros((L, horizon, 2), np.float64)
    heading = np.zeros((L, horizon), np.float64)
    speed = np.zeros((L, horizon), np.float64)
    valid = np.zeros((L, horizon), bool)
    for j, (_, lab, _) in enumerate(rows):
        n = min(horizon, len(lab.xy))
        xy[j, :n], heading[j, :n], speed[j, :n], valid[j, :n] = (
            lab.xy[:n],
            lab.heading[:n],
            lab.speed[:n],
            True,
        )
    reasons = sorted({lab.reason for _, lab, _ in rows})
    tensors = {
        "scene": np.asarray([r[0] for r in rows], np.int32).reshape(L),
        "t0": np.asarray([r[1].step for r in rows], np.int32).reshape(L),
        "xy": xy,
        "heading": heading,
        "speed": speed,
        "valid": valid,
        "round": np.full(L, round_index, np.int32),
        "seed": np.asarray([r[2] for r in rows], np.int64).reshape(L),
        "step": np.asarray([r[1].step for r in rows], np.int32).reshape(L),
        "reason": np.asarray([reasons.index(r[1].reason) for r in rows], np.int32).reshape(L),
    }
    meta = {
        "format": LABELS_FORMAT,
        "version": LABELS_VERSION,
        "round": int(round_index),
        "horizon_steps": int(horizon),
        "frame": "world (highway-env, y down), steps t0+1..t0+S at 10 Hz",
        "reasons": reasons,
        "seeds": [int(ep.seed) for ep in episodes],
    }
    tmp = path.with_name(f".{path.name}.tmp")
    # One metadata key: safetensors writes several keys in hash order (bytes would vary).
    save_file(tensors, str(tmp), metadata={"labels": json.dumps(meta, sort_keys=True)})
    tmp.replace(path)
    return L


def load_labels(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays, metadata) of a labels.safetensors; checks the format."""
    from safetensors import safe_open

    p = Path(path)
    if not p.is_file():
        raise DaggerError(f"labels file {p} does not exist")
    with safe_open(str(p), framework="numpy") as f:
        try:
            meta = json.loads((f.metadata() or {})["labels"])
        except (KeyError, json.JSONDecodeError):
            meta = {}
        if meta.get("format") != LABELS_FORMAT or meta.get("version") != LABELS_VERSION:
            raise DaggerError(
                f"labels file {p}: format {meta.get('format')!r} v{meta.get('version')}, "
                f"expected {LABELS_FORMAT!r} v{LABELS_VERSION}"
            )
        arrays = {k: f.get_tensor(k) for k in f.keys()}
    return arrays, meta


def labelled_scene(
    scene: Scene,
    t0: int,
    history_steps: int,
    xy: np.ndarray,  # (S, 2) world
    heading: np.ndarray,  # (S,)
    speed: np.ndarray,  # (S,)
    valid: np.ndarray,  # (S,) bool
) -> Scene:
    """The scene cropped to steps [t0 - H, t0 + S] with the ego's future replaced by the label.

    Step H of the result is the labelled state. Steps before the episode start are padded
    invalid; after t0 only the ego is valid (its expert continuation): the NPCs' logged
    futures reacted to the learner, not to the counterfactual expert, so they are masked
    and the loss falls on the ego slot only.
    """
    tr = scene.tracks
    H, S = int(history_steps), len(xy)
    A, T = tr.num_agents, tr.num_steps
    src = np.arange(t0 - H, t0 + 1)  # (H+1,) source steps of the history
    ok = (src >= 0) & (src < T)
    srcc = np.clip(src, 0, T - 1)
    n = H + 1 + S

    def crop(a: np.ndarray, fill: Any) -> np.ndarray:
        out = np.full((A, n, *a.shape[2:]), fill, dtype=a.dtype)
        out[:, : H + 1] = np.where(ok.reshape(1, -1, *([1] * (a.ndim - 2))), a[:, srcc], fill)
        return out

    e = scene.ego
    valid_c = crop(tr.valid, False)
    xy_c = crop(tr.xy, 0)
    hd_c = crop(tr.heading, 0)
    sp_c = crop(tr.speed, 0)
    cr_c = crop(tr.crashed, False)
    on_c = crop(tr.on_road, True)
    xy_c[e, H + 1 :] = np.where(valid[:, None], xy, 0)
    from motionlm.scene import wrap_angle

    hd_c[e, H + 1 :] = np.where(valid, wrap_angle(np.asarray(heading)), 0)
    sp_c[e, H + 1 :] = np.where(valid, speed, 0)
    valid_c[e, H + 1 :] = valid
    cr_c[e, H + 1 :] = False
    on_c[e, H + 1 :] = True
    tracks = AgentTracks(
        xy=xy_c.astype(tr.xy.dtype),
        heading=hd_c.astype(tr.heading.dtype),
        speed=sp_c.astype(tr.speed.dtype),
        valid=valid_c,
        crashed=cr_c,
        on_road=on_c,
        length=tr.length,
        width=tr.width,
        agent_type=tr.agent_type,
        driver=tr.driver,
        track_id=tr.track_id,
    )
    return scene.replace(scene_id=f"{scene.scene_id}-label-t{t0:04d}", tracks=tracks)


class LabelledWindows:
    """A DAgger round as a training source: item i = the labelled scene of label i.

    Duck-types `motionlm.dataset.Dataset` for `motionlm.train.data.Source(centre="ego")`:
    `len`, `ds[i] -> Scene` (cropped so the only window is the labelled state, see
    `labelled_scene`), `info` (dt) and `index` (ego per item).

        src = Source(LabelledWindows("runs/dagger/rounds/000", 10), centre="ego", window_t0=10)
    """

    def __init__(self, round_dir: str | Path, history_steps: int, cache: int = 8) -> None:
        from motionlm.dataset import Dataset

        self.root = Path(round_dir)
        self.scenes = Dataset(self.root)
        self.labels, self.meta = load_labels(self.root / LABELS_FILE)
        self.history_steps = int(history_steps)
        self.info = {"dt": float(self.scenes.info.get("dt", 0.1))}
        egos = np.asarray(self.scenes.index.ego)
        self.index = {"ego": egos[self.labels["scene"]] if len(self) else np.zeros(0, int)}
        self._cache: OrderedDict[int, Scene] = OrderedDict()
        self._cache_size = cache

    def __len__(self) -> int:
        return int(self.labels["scene"].shape[0])

    @property
    def fingerprint(self) -> str:
        """sha256 over the round's scenes (motionlm.dataset.fingerprint) and its labels file."""
        import hashlib

        h = hashlib.sha256(self.scenes.fingerprint.encode())
        h.update((self.root / LABELS_FILE).read_bytes())
        return h.hexdigest()

    def _scene(self, i: int) -> Scene:
        sc = self._cache.get(i)
        if sc is None:
            sc = self.scenes[i]
            self._cache[i] = sc
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return sc

    def __getitem__(self, j: int) -> Scene:
        lab = self.labels
        sc = self._scene(int(lab["scene"][j]))
        return labelled_scene(
            sc,
            int(lab["t0"][j]),
            self.history_steps,
            lab["xy"][j],
            lab["heading"][j],
            lab["speed"][j],
            lab["valid"][j],
        )

    def __getstate__(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["_cache"] = OrderedDict()
        return d


# ----------------------------------------------------------------------------- rounds


@dataclass
class RoundHooks:
    """The pieces a round calls; the defaults use the real modules (tests inject fakes).

    make_learner(checkpoint, cfg) -> Policy; finetune(round_dir, init, round_dirs, cfg) ->
    checkpoint path; evaluate(checkpoint, out_dir, cfg) -> metrics dict.
    """

    make_learner: Callable[[str, DaggerConfig], Any]
    finetune: Callable[[Path, str, list[Path], DaggerConfig], str]
    evaluate: Callable[[str, Path, DaggerConfig], dict[str, Any]]
    make_env: Callable[[DaggerConfig], Any] | None = None
    make_expert: Callable[[Any], Any] | None = None


def _make_env(cfg: DaggerConfig) -> Any:
    from motionlm.sim import make_env, parse_mix

    return make_env(
        cfg.env, dict(cfg.env_overrides) or None, mix=parse_mix(cfg.mix) if cfg.mix else None
    )


def default_hooks(data_dir: str | Path | Sequence[str | Path] | None) -> RoundHooks:
    """The real learner (`load_policy`), fine-tuning (`train`) and evaluation (`evaluate`)."""

    def make_learner(ckpt: str, cfg: DaggerConfig) -> Any:
        from motionlm.agent.policy import load_policy

        return load_policy(str(ckpt), **_learner_kwargs(cfg))

    def finetune(rdir: Path, init: str, round_dirs: list[Path], cfg: DaggerConfig) -> str:
        return finetune_round(rdir, init, round_dirs, data_dir, cfg)

    return RoundHooks(make_learner, finetune, evaluate_checkpoint)


def finetune_round(
    rdir: Path,
    init: str,
    round_dirs: list[Path],
    data_dir: str | Path | Sequence[str | Path] | None,
    cfg: DaggerConfig,
) -> str:
    """train/loop.train from `init` on the good data + all rounds' labelled windows."""
    from motionlm.checkpoint import load_pretrained
    from motionlm.train.data import Source
    from motionlm.train.loop import TrainConfig, train

    pre = load_pretrained(init)
    H = pre.features.history_steps
    k = pre.features.steps_per_token
    label_tokens = max(1, label_steps(cfg, pre.features.dt) // k)
    tcfg = TrainConfig.finetune_defaults()
    tcfg = dataclasses.replace(
        tcfg,
        max_steps=max(1, cfg.train_steps),
        warmup_steps=min(tcfg.warmup_steps, max(1, cfg.train_steps // 10)),
        eval_every=0,
        save_every=0,
        keep_last=1,
        seed=cfg.seed,
        progress=False,
        # A labelled window has exactly label_tokens future tokens: let the index keep it.
        min_future_tokens=min(tcfg.min_future_tokens, label_tokens),
    )
    if cfg.train_overrides:
        tcfg = apply_overrides(tcfg, list(cfg.train_overrides))
    sources = [
        # One window per label, at the labelled state (also with window_start_step=0).
        Source(LabelledWindows(d, H), centre="ego", name=f"{d.name} labels", window_t0=H)
        for d in round_dirs
        if _num_labels(d) > 0
    ]
    sources = sources * _label_repeat(cfg, sources, data_dir, pre.features, tcfg)
    result = train(tcfg, data_dir, rdir / "train", init=init, mode="finetune", sources=sources)
    return str(result.checkpoint)


def _label_repeat(
    cfg: DaggerConfig, sources: list[Any], data_dir: Any, features: Any, tcfg: Any
) -> int:
    """cfg.label_repeat, or the repeat that makes the labels ~cfg.label_share of the stream."""
    if cfg.label_share is None or not sources or data_dir is None:
        return cfg.label_repeat
    from motionlm.train.data import WindowIndex, open_sources

    # The same enumeration as the training loop's, so the share is of what it will sample.
    args = (features, tcfg.window_stride, tcfg.min_future_tokens, tcfg.window_start_step)
    dirs = list(data_dir) if isinstance(data_dir, (list, tuple)) else [data_dir]
    good = WindowIndex.build(open_sources(dirs, "good", tcfg.good_labels), *args)
    labels = WindowIndex.build(sources, *args)
    want = cfg.label_share / (1.0 - cfg.label_share) * len(good) / max(1, len(labels))
    repeat = max(1, round(want))
    log.info(
        "labels: %d windows x%d against %d good windows (share %.2f)",
        len(labels),
        repeat,
        len(good),
        repeat * len(labels) / (repeat * len(labels) + len(good)),
    )
    return repeat


def _num_labels(rdir: Path) -> int:
    try:
        arrays, _ = load_labels(rdir / LABELS_FILE)
    except DaggerError:
        return 0
    return int(arrays["scene"].shape[0])


def evaluate_checkpoint(ckpt: str, out: Path, cfg: DaggerConfig) -> dict[str, Any]:
    """Closed-loop evaluation on the held-out seeds (motionlm.eval.closed_loop.evaluate)."""
    from motionlm.eval.closed_loop import evaluate

    if cfg.eval_episodes == 0:
        return {}
    res = evaluate(
        str(ckpt),
        episodes=cfg.eval_episodes,
        seed=cfg.eval_seed,
        env=cfg.env,
        env_overrides=dict(cfg.env_overrides),
        workers=cfg.eval_workers,
        out_dir=out,
        policy_kwargs=_learner_kwargs(cfg) if _is_model(ckpt) else None,
        mix=_mix_spec(cfg.mix),
    )
    return {k: v for k, v in res.items() if not k.startswith("_")}


def _learner_kwargs(cfg: DaggerConfig) -> dict[str, Any]:
    kw: dict[str, Any] = {
        "num_rollouts": cfg.num_rollouts,
        "plan_choice": cfg.plan_choice,
        "plan_start": cfg.plan_start,
        "top_p": cfg.top_p,
    }
    if cfg.plan_tokens is not None:
        kw["plan_tokens"] = cfg.plan_tokens
    return kw


def _mix_spec(mix: dict[str, float] | None) -> str:
    """DaggerConfig.mix -> the evaluator's spec: "none" or "label=p,...": rollouts == eval."""
    return "none" if not mix else ",".join(f"{k}={v}" for k, v in mix.items())


def _is_model(spec: str) -> bool:
    from motionlm.agent.policy import BUILTIN_POLICIES

    return str(spec).strip().lower() not in BUILTIN_POLICIES


def _finished_rounds(run: Path) -> list[int]:
    done = []
    r = 0
    while (run / "rounds" / f"{r:03d}" / DONE_FILE).is_file():
        done.append(r)
        r += 1
    return done


# What a run used for a key its config.json predates (fixed values: they describe old runs,
# not today's defaults).
_LEGACY_CONFIG: dict[str, Any] = {
    "train_from": "previous",
    "plan_choice": "mode",
    "plan_tokens": None,
    "plan_start": "trained",
    "top_p": 0.95,
    "rollout_policy": None,
}


def _check_config(run: Path, cfg: DaggerConfig, init: str) -> None:
    """A rerun must use the same config (only `rounds` may grow)."""
    p = run / "config.json"
    if not p.exists():
        return
    # Runs started before a key existed ran with its legacy value.
    old = {**_LEGACY_CONFIG, **read_json_object(p, "DAgger run config", DaggerError)}
    new = {"init": str(init), **to_dict(cfg)}
    diff = sorted(k for k in set(old) | set(new) if k != "rounds" and old.get(k) != new.get(k))
    if diff:
        raise DaggerError(
            f"{p}: this run was started with a different {diff[0]!r} "
            f"({old.get(diff[0])!r} vs {new.get(diff[0])!r}); use a new --out"
        )


def run_dagger(
    cfg: DaggerConfig,
    init: str | Path,
    out_dir: str | Path,
    data_dir: str | Path | Sequence[str | Path] | None = None,
    hooks: RoundHooks | None = None,
    stop_after: int | None = None,
) -> list[dict[str, Any]]:
    """Run (or continue) the rounds; returns the per-round rows of rounds.json.

    `stop_after`: return after finishing that many rounds in this call (tests, budgets).
    """
    run = Path(out_dir)
    run.mkdir(parents=True, exist_ok=True)
    _check_config(run, cfg, str(init))
    save_json({"init": str(init), **to_dict(cfg)}, run / "config.json")
    hooks = hooks or default_hooks(data_dir)
    # The run's own files first, so a damaged one is named before any evaluation runs.
    rows = _load_rows(run)
    done = _finished_rounds(run)
    ckpt = str(init)
    if done:
        done_file = run / "rounds" / f"{done[-1]:03d}" / DONE_FILE
        finished = read_json_object(done_file, "DAgger round file", DaggerError)
        if not isinstance(finished.get("checkpoint"), str):
            raise DaggerError(f"{done_file}: key 'checkpoint' must name the round's checkpoint")
        ckpt = finished["checkpoint"]
        log.info("%s: rounds 0..%d finished, continuing at round %d", run, done[-1], done[-1] + 1)
    if cfg.eval_init and not any(r.get("round") == "init" for r in rows):
        t0 = time.perf_counter()
        m = hooks.evaluate(str(init), run / "eval_init", cfg)
        rows.insert(0, _row("init", None, m, {}, time.perf_counter() - t0))
        _write_report(run, rows)
    finished_now = 0
    for r in range(len(done), cfg.rounds):
        if stop_after is not None and finished_now >= stop_after:
            break
        rdir = run / "rounds" / f"{r:03d}"
        if rdir.exists():
            log.warning("removing unfinished round %s", rdir)
            shutil.rmtree(rdir)
        ckpt, row = run_round(cfg, r, ckpt, str(init), run, hooks)
        rows = [x for x in rows if x.get("round") != r] + [row]
        _write_report(run, rows)
        finished_now += 1
    return rows


def run_round(
    cfg: DaggerConfig, r: int, ckpt: str, init: str, run: Path, hooks: RoundHooks
) -> tuple[str, dict[str, Any]]:
    """One round: rollouts + labels -> round dataset -> fine-tune -> evaluate -> DONE.
    `ckpt` drives the rollouts; fine-tuning starts from it, or from `init` when
    cfg.train_from == "init"."""
    from motionlm.dataset import write_dataset

    rdir = run / "rounds" / f"{r:03d}"
    beta = (
        0.0 if cfg.gate.kinds else beta_schedule(cfg.beta, cfg.beta0, r, cfg.rounds, cfg.beta_decay)
    )
    t_round = time.perf_counter()
    env = (hooks.make_env or _make_env)(cfg)
    expert = _make_expert(hooks, env)
    if cfg.rollout_policy is not None:
        from motionlm.agent.policy import load_policy

        learner = load_policy(cfg.rollout_policy)
    else:
        learner = hooks.make_learner(ckpt, cfg)
    episodes: list[EpisodeLog] = []
    from tqdm import tqdm

    try:
        for seed in tqdm(round_seeds(cfg, r), desc=f"round {r} rollouts", unit="ep"):
            episodes.append(rollout_episode(env, seed, learner, expert, cfg, beta, r))
    finally:
        env.close()
    t_roll = time.perf_counter() - t_round
    dt = float(episodes[0].scene.dt)
    horizon = label_steps(cfg, dt)
    write_dataset(
        rdir,
        (ep.scene for ep in episodes),
        info_extra={
            "dagger": {
                "round": r,
                "beta": beta,
                "seeds": round_seeds(cfg, r),
                "gate": list(cfg.gate.kinds),
            }
        },
    )
    n_labels = save_labels(rdir / LABELS_FILE, episodes, r, horizon)
    ivs = [iv for ep in episodes for iv in ep.interventions]
    (rdir / INTERVENTIONS_FILE).write_text("".join(json.dumps(iv) + "\n" for iv in ivs))
    n_scen = _write_scenarios(run, cfg, r, episodes, dt)
    # Fine-tune on all rounds so far, then evaluate.
    t1 = time.perf_counter()
    round_dirs = [run / "rounds" / f"{i:03d}" for i in range(r + 1)]
    start = init if cfg.train_from == "init" else ckpt
    new_ckpt = str(hooks.finetune(rdir, start, round_dirs, cfg)) if cfg.train_steps > 0 else ckpt
    t_train = time.perf_counter() - t1
    t2 = time.perf_counter()
    metrics = hooks.evaluate(new_ckpt, rdir / "eval", cfg)
    t_eval = time.perf_counter() - t2
    km = sum(max(ep.progress_m, 0.0) for ep in episodes) / 1000.0
    stats = {
        "beta": beta,
        "episodes": len(episodes),
        "labels": n_labels,
        "interventions": len(ivs),
        "interventions_per_km": len(ivs) / km if km > 0 and cfg.gate.kinds else None,
        "rollout_km": km,
        "expert_share": sum(ep.expert_steps for ep in episodes)
        / max(1, sum(len(ep.actions) for ep in episodes)),
        "rollout_crashes": sum(ep.crashed for ep in episodes),
        "learner_crashes": sum(ep.learner_crashed for ep in episodes),
        "scenarios_added": n_scen,
        "label_time_s": sum(ep.label_time_s for ep in episodes),
        "rollout_s": t_roll,
        "train_s": t_train,
        "eval_s": t_eval,
    }
    row = _row(r, new_ckpt, metrics, stats, time.perf_counter() - t_round)
    save_json({"checkpoint": new_ckpt, **row}, rdir / DONE_FILE)  # last: the round is finished
    log.info("round %d: %s", r, {k: row[k] for k in ("labels", "interventions", "collision_rate")})
    return new_ckpt, row


def _make_expert(hooks: RoundHooks, env: Any) -> Any:
    if hooks.make_expert is not None:
        return hooks.make_expert(env)
    from motionlm.sim import Expert

    return Expert(env)


def _write_scenarios(
    run: Path, cfg: DaggerConfig, r: int, episodes: list[EpisodeLog], dt: float
) -> int:
    """One scenario per intervention and per learner crash; returns how many were added."""
    out = run / "scenarios"
    added = 0
    for ep in episodes:
        events = [
            (iv["step"], iv["reason"], cfg.scenario_lead_s, iv.get("ego"))
            for iv in ep.interventions
        ]
        if ep.learner_crashed:
            events.append((len(ep.actions), "crash", cfg.scenario_crash_lead_s, None))
        ego_xy = ep.scene.tracks.xy[ep.scene.ego].astype(np.float64)  # (T, 2)
        for step, reason, lead, ego in events:
            start = max(0, int(step) - round(lead / dt))
            sc = make_scenario(
                round_index=r,
                env=cfg.env,
                env_overrides=dict(cfg.env_overrides),
                seed=ep.seed,
                actions=ep.actions,
                event_step=int(step),
                reason=reason,
                lead_s=lead,
                dt=dt,
                horizon_s=cfg.scenario_horizon_s,
                ego=ego,
                mix=cfg.mix,
                ego_at_start={"x": float(ego_xy[start, 0]), "y": float(ego_xy[start, 1])},
                target_speed=ep.target_speed,
            )
            path = out / f"{sc.name}.json"
            if not path.exists():
                write_scenario(out, sc)
                added += 1
    return added


# ----------------------------------------------------------------------------- report

_REPORT_KEYS = ("collision_rate", "progress_m", "hard_brake_rate", "offroad_rate", "mean_speed")


def _row(
    r: Any, ckpt: str | None, metrics: dict[str, Any], stats: dict[str, Any], wall: float
) -> dict[str, Any]:
    row: dict[str, Any] = {"round": r, "checkpoint": ckpt}
    row.update({k: metrics.get(k) for k in _REPORT_KEYS})
    row.update(stats)
    row.setdefault("labels", 0)
    row.setdefault("interventions", 0)
    row["wall_s"] = round(wall, 2)
    return row


def _load_rows(run: Path) -> list[dict[str, Any]]:
    p = run / "rounds.json"
    rows = read_json(p, "DAgger rounds file", DaggerError) if p.exists() else []
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise DaggerError(f"DAgger rounds file {p}: expected a JSON list of row objects")
    done = set(_finished_rounds(run))
    return [r for r in rows if r.get("round") == "init" or r.get("round") in done]


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def _write_report(run: Path, rows: list[dict[str, Any]]) -> None:
    from motionlm.config import atomic_write_text

    save_json(rows, run / "rounds.json")
    cols = [
        ("round", "round"),
        ("beta", "beta"),
        ("labels", "expert labels"),
        ("interventions", "interventions"),
        ("interventions_per_km", "interv./km"),
        ("collision_rate", "collision rate"),
        ("progress_m", "progress (m)"),
        ("hard_brake_rate", "hard brakes"),
        ("learner_crashes", "learner crashes (rollouts)"),
        ("scenarios_added", "scenarios +"),
        ("label_time_s", "label s"),
        ("wall_s", "wall s"),
    ]
    lines = [
        f"# DAgger rounds: {run}",
        "",
        "| " + " | ".join(h for _, h in cols) + " |",
        "|" + "---|" * len(cols),
    ]
    lines += ["| " + " | ".join(_fmt(r.get(k)) for k, _ in cols) + " |" for r in rows]
    atomic_write_text(run / "rounds.md", "\n".join(lines) + "\n")
    try:
        _plot(run / "rounds.png", rows)
    except Exception as e:  # a plot must never fail a finished round
        log.warning("rounds.png not written: %s", e)


def _plot(path: Path, rows: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [str(r["round"]) for r in rows]
    x = np.arange(len(rows))
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    for ax, key, title in zip(
        axes,
        ("collision_rate", "progress_m", "labels"),
        ("collision rate (eval)", "progress (m, eval)", "expert labels used"),
    ):
        vals = [np.nan if r.get(key) is None else float(r[key]) for r in rows]
        ax.bar(x, vals, color="#4c72b0")
        ax.set_xticks(x, names)
        ax.set_xlabel("round")
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ----------------------------------------------------------------------------- CLI


def add_cli(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--init", required=True, help="checkpoint (run / step / pretrained_model dir)"
    )
    parser.add_argument(
        "--data",
        required=True,
        action="append",
        help="good-driving dataset the fine-tuning keeps (repeat to concatenate several)",
    )
    parser.add_argument("--rounds", type=int, default=None)
    parser.add_argument("--episodes", type=int, default=None, help="rollout episodes per round")
    parser.add_argument("--out", required=True, help="run directory (rerun it to resume)")
    parser.add_argument("--beta", choices=("linear", "exp"), default=None)
    parser.add_argument("--beta0", type=float, default=None)
    parser.add_argument("--gate", default=None, help="HG-DAgger gates, e.g. ttc,discrepancy")
    parser.add_argument("--label-horizon", type=float, default=None, help="seconds (default 4)")
    parser.add_argument("--seed", type=int, default=None, help="rollout seed base (default 200000)")
    parser.add_argument("--config", default=None, help="JSON file of DaggerConfig fields")
    parser.add_argument("overrides", nargs="*", help="key=value DaggerConfig overrides")


def config_from_args(args: argparse.Namespace) -> DaggerConfig:
    flags = {
        "rounds": args.rounds,
        "episodes": args.episodes,
        "beta": args.beta,
        "beta0": args.beta0,
        "label_horizon_s": args.label_horizon,
        "seed": args.seed,
    }
    ov = [f"{k}={json.dumps(v)}" for k, v in flags.items() if v is not None]
    if args.gate is not None:
        ov.append(f"gate.kinds={json.dumps(list(parse_gate_kinds(args.gate)))}")
    return load_config(
        DaggerConfig, args.config, ov + [o.removeprefix("--") for o in args.overrides]
    )


def run_cli(args: argparse.Namespace) -> int:
    from motionlm.checkpoint import load_pretrained
    from motionlm.dataset import Dataset

    cfg = config_from_args(args)
    data = [Path(d) for d in args.data]
    for d in data:
        if not (d / "meta" / "info.json").exists():
            raise DaggerError(f"--data {d} is not a dataset (no meta/info.json)")
    for d in data:
        # Every byte now: the data is first read by round 0's fine-tuning, after the
        # evaluation and rollouts, and a bad shard should not cost those.
        Dataset(d).check_files(sha256=True)
    load_pretrained(args.init)  # a bad checkpoint file is named before any episode runs
    rows = run_dagger(cfg, args.init, args.out, data_dir=data[0] if len(data) == 1 else data)
    print(Path(args.out, "rounds.md").read_text())
    return 0 if rows else 1
