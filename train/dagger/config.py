"""DAgger run configuration: DaggerConfig (RUN/config.json), the beta schedule, the seeds.

A rerun of a run directory checks its config against RUN/config.json (`check_run_config`):
keys a run predates count with the value that run used (`_LEGACY_CONFIG`).

With a condition suite (`DaggerConfig.suite`, `motionlm.sim.conditions`) the rollouts and
round evaluations drive in the suite's conditions: `rollout_condition` assigns each rollout
its condition by round robin, `condition_config` is the plain config of one condition.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from motionlm.agent.policy import BUILTIN_POLICIES, DAGGER_ROLLOUT_TOP_P, PLAN_STARTS
from motionlm.config import read_json_object, to_dict
from motionlm.parallel import BACKENDS
from motionlm.sim.conditions import Condition, Suite, SuiteError, suite_from_dict
from motionlm.train.dagger.gates import GateConfig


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
    label_horizon_s: float = 4.0  # expert continuation per labelled state (see package doc)
    replan_every_steps: int = 5  # 0.5 s: mixture switching and label interval
    seed: int = 200000  # rollout seeds: seed + r * episodes + i
    # "replay": the rollouts and round evaluations drive converted real scenes in the log
    # replay (motionlm.sim.replay); env_overrides then holds its keys (data: [DIR, ...], ego,
    # others, ego_control) and the expert is the log re-aligned to the visited state.
    env: str = "highway-v0"
    env_overrides: dict[str, Any] = field(default_factory=dict)
    # NPC driver mix (motionlm.sim.parse_mix). None = highway-env's own NPCs, which is what
    # the closed-loop evaluator (motionlm.eval.closed_loop) drives in: rollouts match eval.
    mix: dict[str, float] | None = None
    # A condition suite (`motionlm.sim.conditions.Suite.to_dict()`; CLI `--suite NAME|FILE
    # [--conditions a,b]`), saved whole in RUN/config.json. Episode i of every round (seed
    # seed + r * episodes + i) drives condition i mod n of the n conditions (round robin: each
    # round with episodes >= n rolls out in every condition), in that condition's env, config
    # (sampled keys drawn from the episode's seed) and NPC mix; each round evaluation runs
    # eval_episodes episodes in each condition. It replaces env / env_overrides / mix (which
    # must stay unset) and is not for env=replay. The suite's own seed / episodes (its
    # held-out test seeds for `motionlm eval --suite`) are not used here.
    suite: dict[str, Any] | None = None
    eval_episodes: int = 8
    eval_seed: int = 100000  # held-out evaluation seeds eval_seed + i
    eval_workers: int = 1
    # Episodes stepped in lockstep per process (rollouts and round evaluations), their learner
    # replans batched into one model call: the same episodes for any value (not a result key:
    # a rerun may change it).
    envs_per_worker: int = 1
    eval_init: bool = True  # also evaluate the --init checkpoint (row "init")
    num_rollouts: int = 8  # learner policy: sampled futures per replan
    # Learner plan choice in rollouts and round evaluation (motionlm.agent.policy.PLAN_CHOICES):
    # "greedy" (argmax tokens, 1 rollout) visits the states the greedy policy drives into;
    # "checked" (with check_brake / check_braking_others, as `motionlm eval --plan-choice
    # checked --check-brake A --check-braking-others`) drives as that planner is deployed, so
    # the rollouts reach the states it ends in (e.g. stopped behind a blocked lane) instead of
    # the crashes the model's own mode would have had there.
    plan_choice: Literal["mode", "greedy", "sample", "checked"] = "mode"
    check_brake: float | None = None  # "checked" only: the fallback's deceleration (m/s^2)
    check_braking_others: bool = False  # "checked" only: other cars also brake on in the check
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
    # Measured (docs/experiments.md): such labels change how often the model brakes, not when.
    rollout_policy: str | None = None
    # Labelled rounds of earlier runs (RUN/rounds/NNN dirs with labels.safetensors) whose
    # labels join every round's fine-tuning beside this run's own, as if they were its
    # earlier rounds (DAgger's aggregate D): a run with another rollout policy or other
    # conditions keeps what an earlier run's labels taught (e.g. the merge's yielding).
    prior_labels: tuple[str, ...] = ()
    # A rollout ends once the ego has been off the road this long (s), as a crash ends it:
    # highway-env drives on off the road, and a learner that left it at 2 s was labelled for
    # 38 s from 15-150 m beside the road (expert continuations steering back across a field),
    # states no policy should learn from. None: drive on to the episode's end.
    offroad_end_s: float | None = 1.0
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
    # about this share of the fine-tuning stream (the rest: good data). At repeat 1 a few
    # hundred labels were under 1 % of the stream and DAgger barely moved.
    label_share: float | None = 0.3
    scenario_lead_s: float = 1.0  # a scenario starts the model this long before the event
    scenario_crash_lead_s: float = 3.0  # ... before a learner crash
    scenario_horizon_s: float = 5.0  # expected: no crash within this
    # Where the rollouts run (motionlm.parallel): worker processes, "local" (a spawn pool;
    # 1 = in this process) or "ray" (Ray actors, `address` as ray.init's: "auto" joins a
    # running cluster). They change how fast a round runs, never what it writes: they are
    # not saved in RUN/config.json and a rerun may change them (RUNTIME_KEYS).
    rollout_workers: int = 1
    backend: Literal["local", "ray"] = "local"
    address: str | None = None

    def __post_init__(self) -> None:
        if self.rounds < 1 or self.episodes < 1:
            raise DaggerError("DaggerConfig: rounds and episodes must be >= 1")
        if not 0.0 <= self.beta0 <= 1.0 or not 0.0 <= self.beta_decay <= 1.0:
            raise DaggerError("DaggerConfig: beta0 and beta_decay must be in [0, 1]")
        if self.label_horizon_s <= 0 or self.replan_every_steps < 1:
            raise DaggerError("DaggerConfig: label_horizon_s > 0 and replan_every_steps >= 1")
        if self.label_repeat < 1:
            raise DaggerError("DaggerConfig: label_repeat must be >= 1")
        if self.offroad_end_s is not None and not self.offroad_end_s > 0:
            raise DaggerError(
                f"DaggerConfig: offroad_end_s must be > 0 or null, got {self.offroad_end_s}"
            )
        if self.label_share is not None and not 0.0 < self.label_share < 1.0:
            raise DaggerError("DaggerConfig: label_share must be in (0, 1) or None")
        if self.plan_choice not in ("mode", "greedy", "sample", "checked"):
            raise DaggerError(
                f"DaggerConfig: plan_choice must be mode, greedy, sample or checked, got "
                f"{self.plan_choice!r}"
            )
        if self.check_brake is not None and not 0.0 < self.check_brake <= 6.0:
            raise DaggerError(
                f"DaggerConfig: check_brake must be in (0, 6] m/s^2 or null, got {self.check_brake}"
            )
        if (self.check_brake is not None or self.check_braking_others) and (
            self.plan_choice != "checked"
        ):
            raise DaggerError(
                "DaggerConfig: check_brake and check_braking_others need plan_choice=checked, "
                f"got plan_choice={self.plan_choice!r}"
            )
        if self.plan_tokens is not None and self.plan_tokens < 1:
            raise DaggerError(f"DaggerConfig: plan_tokens must be >= 1, got {self.plan_tokens}")
        if self.plan_start not in PLAN_STARTS:
            raise DaggerError(
                f"DaggerConfig: plan_start must be one of {PLAN_STARTS}, got {self.plan_start!r}"
            )
        if not 0.0 < self.top_p <= 1.0:
            raise DaggerError(f"DaggerConfig: top_p must be in (0, 1], got {self.top_p}")
        if self.rollout_policy is not None and is_model(self.rollout_policy):
            raise DaggerError(
                "DaggerConfig: rollout_policy must be a built-in policy name "
                f"(constant-velocity, perturbed-expert, ...) or null, got {self.rollout_policy!r}"
            )
        if self.train_from not in ("previous", "init"):
            raise DaggerError(
                f"DaggerConfig: train_from must be 'previous' or 'init', got {self.train_from!r}"
            )
        if self.rollout_workers < 1:
            raise DaggerError(
                f"DaggerConfig: rollout_workers must be >= 1, got {self.rollout_workers}"
            )
        if self.backend not in BACKENDS:
            raise DaggerError(
                f"DaggerConfig: backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}"
            )
        if self.envs_per_worker < 1:
            raise DaggerError(
                f"DaggerConfig: envs_per_worker must be >= 1, got {self.envs_per_worker}"
            )
        if self.eval_episodes < 0 or self.train_steps < 0:
            raise DaggerError("DaggerConfig: eval_episodes and train_steps must be >= 0")
        if self.suite is not None:
            self._check_suite()
        if self.env.strip().lower() == "replay":
            data = self.env_overrides.get("data")
            if not data:
                raise DaggerError(
                    "DaggerConfig: env=replay needs env_overrides.data, the converted datasets "
                    "whose scenes the rollouts replay (CLI: --env replay --replay-data DIR)"
                )
            unknown = sorted(set(self.env_overrides) - set(REPLAY_KEYS))
            if unknown:
                raise DaggerError(
                    f"DaggerConfig: unknown replay env_overrides key {unknown[0]!r}; known: "
                    f"{', '.join(REPLAY_KEYS)}"
                )
            if self.mix:
                raise DaggerError("DaggerConfig: mix (NPC drivers) does not apply to env=replay")
        lo, hi = self.seed, self.seed + 10_000 * self.episodes
        if lo < self.eval_seed + self.eval_episodes and self.eval_seed < hi:
            raise DaggerError(
                f"DaggerConfig: rollout seeds {lo}.. overlap the evaluation seeds "
                f"{self.eval_seed}..{self.eval_seed + self.eval_episodes - 1}"
            )

    def _check_suite(self) -> None:
        if self.env.strip().lower() == "replay":
            raise DaggerError(
                "DaggerConfig: env=replay does not take a suite: the suite's conditions are "
                "highway-env roads (drop suite, or env=replay)"
            )
        set_too = [
            name
            for name, is_set in (
                ("env", self.env != "highway-v0"),
                ("env_overrides", bool(self.env_overrides)),
                ("mix", self.mix is not None),
            )
            if is_set
        ]
        if set_too:
            raise DaggerError(
                f"DaggerConfig: suite sets the env, env config and NPC mix per condition: drop "
                f"{' / '.join(set_too)} (edit the suite's conditions instead)"
            )
        try:
            suite = suite_from_dict(self.suite or {}, "DaggerConfig.suite")
        except SuiteError as e:
            raise DaggerError(str(e)) from e
        if self.episodes < len(suite.conditions):
            raise DaggerError(
                f"DaggerConfig: episodes ({self.episodes}) < the {len(suite.conditions)} "
                f"conditions of suite {suite.name!r}: the round robin would leave a condition "
                "without rollouts every round (raise episodes or select fewer conditions)"
            )


REPLAY_KEYS = ("data", "ego", "others", "ego_control")  # motionlm.sim.replay.make_replay_env
# How the rollouts are spread over workers: not part of a run's identity (see DaggerConfig).
RUNTIME_KEYS = ("rollout_workers", "backend", "address", "envs_per_worker")


def saved_config(cfg: DaggerConfig) -> dict[str, Any]:
    """The config as RUN/config.json stores it: every field but the RUNTIME_KEYS (and no
    "suite" key without a suite: a run's file reads as it did before suites existed)."""
    d = {k: v for k, v in to_dict(cfg).items() if k not in RUNTIME_KEYS}
    if d.get("suite") is None:
        d.pop("suite", None)
    return d


def is_replay(cfg: DaggerConfig) -> bool:
    """The rollouts replay converted real scenes (env "replay")."""
    return cfg.env.strip().lower() == "replay"


def rollout_suite(cfg: DaggerConfig) -> Suite | None:
    """The config's condition suite (None: one env configuration)."""
    if cfg.suite is None:
        return None
    return suite_from_dict(cfg.suite, "DaggerConfig.suite")


def rollout_condition(cfg: DaggerConfig, seed: int) -> Condition:
    """The condition of the rollout with seed `seed` (needs a suite): episode i of a round
    (seed = cfg.seed + r * episodes + i) drives condition i mod n, in the suite's order."""
    suite = rollout_suite(cfg)
    if suite is None:
        raise DaggerError("rollout_condition: the config has no suite")
    i = (int(seed) - cfg.seed) % cfg.episodes
    return suite.conditions[i % len(suite.conditions)]


def condition_config(cfg: DaggerConfig, cond: Condition, seed: int | None) -> DaggerConfig:
    """The plain (suite-less) config that drives in `cond` with its config drawn for `seed`:
    what `make_env`, scenarios and the evaluate hook see for that condition."""
    return dataclasses.replace(
        cfg, suite=None, env=cond.env, env_overrides=cond.overrides(seed), mix=cond.mix_dict()
    )


def eval_condition_config(cfg: DaggerConfig, cond: Condition) -> DaggerConfig:
    """The config of a round evaluation in `cond`: the evaluator takes one env config, so a
    condition with sampled keys is evaluated at the configuration they draw for eval_seed."""
    return condition_config(cfg, cond, cfg.eval_seed)


def beta_schedule(kind: str, beta0: float, r: int, rounds: int, decay: float = 0.5) -> float:
    """The expert's share in round r: linear ``beta0 * (1 - r / R)`` or ``beta0 * decay ** r``."""
    if kind == "linear":
        return float(beta0 * max(0.0, 1.0 - r / rounds))
    if kind == "exp":
        return float(beta0 * decay**r)
    raise DaggerError(f"beta schedule {kind!r}: expected 'linear' or 'exp'")


def round_seeds(cfg: DaggerConfig, r: int) -> list[int]:
    """Round r's rollout seeds: seed + r * episodes + i (disjoint rounds, fixed per round)."""
    return [cfg.seed + r * cfg.episodes + i for i in range(cfg.episodes)]


def label_steps(cfg: DaggerConfig, dt: float = 0.1) -> int:
    """Simulation steps of one expert label (the label horizon at step dt)."""
    return round(cfg.label_horizon_s / dt)


def learner_kwargs(cfg: DaggerConfig) -> dict[str, Any]:
    """`load_policy` keywords of the learner: its decoding in rollouts and round evaluations."""
    kw: dict[str, Any] = {
        "num_rollouts": cfg.num_rollouts,
        "plan_choice": cfg.plan_choice,
        "plan_start": cfg.plan_start,
        "top_p": cfg.top_p,
    }
    if cfg.plan_tokens is not None:
        kw["plan_tokens"] = cfg.plan_tokens
    if cfg.check_brake is not None:
        kw["check_brake"] = cfg.check_brake
    if cfg.check_braking_others:
        kw["check_braking_others"] = True
    return kw


def mix_spec(mix: dict[str, float] | None) -> str:
    """DaggerConfig.mix -> the evaluator's spec: "none" or "label=p,...": rollouts == eval."""
    return "none" if not mix else ",".join(f"{k}={v}" for k, v in mix.items())


def is_model(spec: str) -> bool:
    """Whether a policy spec names a model (a checkpoint or export dir), not a built-in."""
    return str(spec).strip().lower() not in BUILTIN_POLICIES


# What a run used for a key its config.json predates (fixed values: they describe old runs,
# not today's defaults).
_LEGACY_CONFIG: dict[str, Any] = {
    "train_from": "previous",
    "plan_choice": "mode",
    "plan_tokens": None,
    "plan_start": "trained",
    "top_p": 0.95,
    "rollout_policy": None,
    "suite": None,
    "prior_labels": [],
    "offroad_end_s": None,
    "check_brake": None,
    "check_braking_others": False,
}


def check_run_config(run: Path, cfg: DaggerConfig, init: str) -> None:
    """A rerun of RUN must use the config in RUN/config.json (only `rounds` may grow, and
    the RUNTIME_KEYS may change)."""
    p = run / "config.json"
    if not p.exists():
        return
    # Runs started before a key existed ran with its legacy value.
    old = {**_LEGACY_CONFIG, **read_json_object(p, "DAgger run config", DaggerError)}
    new = {"init": str(init), **saved_config(cfg)}
    skip = ("rounds", *RUNTIME_KEYS)
    diff = sorted(k for k in set(old) | set(new) if k not in skip and old.get(k) != new.get(k))
    if diff:
        raise DaggerError(
            f"{p}: this run was started with a different {diff[0]!r} "
            f"({old.get(diff[0])!r} vs {new.get(diff[0])!r}); use a new --out"
        )
