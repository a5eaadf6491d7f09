"""DAgger and HG-DAgger rounds in highway-env closed loop, with expert labels in token space.

Installed as `motionlm.train.dagger`.

    motionlm dagger --init runs/ft --data data/highway --rounds 3 --episodes 8 --out runs/dagger
    motionlm dagger --init runs/ft --data data/highway --rounds 3 --episodes 8 --out runs/hg \\
        --gate ttc,discrepancy gate.ttc_threshold=2.0 train_steps=300
    motionlm dagger ... --out runs/dagger          # rerun: continues after the last finished round

Each round r (0-based) of R:

1. Roll out N episodes on seeds ``seed + r * N + i`` (default base 200000, disjoint from the
   evaluation seeds 100000+). Plain DAgger mixes: at every replan interval (0.5 s) the expert
   drives with probability beta_r (linear ``beta0 * (1 - r / R)`` or exponential
   ``beta0 * p ** r``), else the learner. HG-DAgger (``--gate``): the learner drives until a
   gate (`gates`) fires, then the expert until it releases (`rollouts`). The episodes run
   on ``rollout_workers`` workers (`motionlm.parallel`: a local process pool, or Ray actors
   with ``backend=ray``), each building its env, expert and learner once; the episodes
   come back in seed order, so the round's files do not depend on where they ran.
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
   provenance round / seed / step; `labels`), interventions.jsonl, and new regression
   scenarios in RUN/scenarios/ (`motionlm.scenario`).
4. Fine-tune (`motionlm.train.loop.train` via `rounds.finetune_round`) from the previous
   round's checkpoint (``train_from=init``: from the --init checkpoint, i.e. retrain on the
   aggregate) on the good data plus every round's labelled windows so far
   (`LabelledWindows`: the window of a labelled state whose ego future is *replaced* by the
   expert continuation, tokenised with the checkpoint's tokenizer by the ordinary data
   pipeline; the other agents' futures are masked, so the loss is on the ego slot only for
   those windows).
5. Evaluate on held-out seeds with the `evaluate` hook (`motionlm dagger` passes the
   closed-loop evaluator, `motionlm.eval.closed_loop.evaluate`, through
   `closed_loop_evaluation`: this package never imports motionlm.eval); write
   RUN/rounds/NNN/DONE last. A round is finished when DONE exists; a rerun removes a
   half-written round and continues.

Condition suites (``--suite NAME|FILE [--conditions a,b]``, `DaggerConfig.suite`,
`motionlm.sim.conditions`): episode i of every round drives condition i mod n of the n
(selected) conditions, in its env (highway / merge / roundabout), config (sampled keys drawn
from the episode's seed) and NPC mix, labelled by the expert in that env; the round's
info.json ("dagger" / "scene_conditions") and labels metadata ("conditions") name each
scene's condition. Every round evaluation (and the init's) runs eval_episodes episodes in
each condition (seeds eval_seed..) into eval/<condition>/; the row's "conditions" holds
their metrics, its headline metrics their mean, and rounds.md a table per condition.

Outputs: RUN/config.json, RUN/rounds.json + rounds.md (one row per round: beta, labels,
interventions per km, collision rate, progress, hard brakes, wall times) and rounds.png
(`report`).

From Python::

    from motionlm.eval.closed_loop import evaluate
    from motionlm.train.dagger import DaggerConfig, closed_loop_evaluation, default_hooks, run_dagger

    hooks = default_hooks("data/highway", closed_loop_evaluation(evaluate))
    rows = run_dagger(DaggerConfig(rounds=3, episodes=8), "runs/ft", "runs/dagger", hooks)

Modules: `config` (DaggerConfig, beta schedule, seeds), `gates` (HG-DAgger gates),
`rollouts` (`rollout_episode`, `rollout_episodes` in lockstep, `RolloutLog`), `labels`
(labels file, `LabelledWindows`),
`rounds` (`run_dagger`, `run_round`, `finetune_round`, hooks), `report` (rounds.md / .png),
`probe` (`probe_run`: a finished run's label content, where its visited states go against the
good data and how well each model fits labels vs data; `motionlm dagger-probe`).
The command line is `motionlm.cli.dagger`.
"""

from __future__ import annotations

from motionlm.train.dagger.config import (
    DaggerConfig,
    DaggerError,
    beta_schedule,
    condition_config,
    label_steps,
    learner_kwargs,
    rollout_condition,
    round_seeds,
)
from motionlm.train.dagger.gates import GateConfig, GateError, InterventionGate, parse_gate_kinds
from motionlm.train.dagger.labels import (
    LABELS_FILE,
    LabelledWindows,
    labelled_scene,
    load_labels,
    save_labels,
)
from motionlm.train.dagger.rollouts import Label, RolloutLog, rollout_episode, rollout_episodes
from motionlm.train.dagger.rounds import (
    DONE_FILE,
    INTERVENTIONS_FILE,
    Evaluate,
    RoundHooks,
    closed_loop_evaluation,
    default_hooks,
    evaluate_round,
    finetune_round,
    load_learner,
    run_dagger,
    run_round,
)

__all__ = [
    "DONE_FILE",
    "INTERVENTIONS_FILE",
    "LABELS_FILE",
    "DaggerConfig",
    "DaggerError",
    "Evaluate",
    "GateConfig",
    "GateError",
    "InterventionGate",
    "Label",
    "LabelledWindows",
    "RolloutLog",
    "RoundHooks",
    "beta_schedule",
    "closed_loop_evaluation",
    "condition_config",
    "default_hooks",
    "evaluate_round",
    "finetune_round",
    "label_steps",
    "labelled_scene",
    "learner_kwargs",
    "load_labels",
    "load_learner",
    "parse_gate_kinds",
    "rollout_condition",
    "rollout_episode",
    "rollout_episodes",
    "round_seeds",
    "run_dagger",
    "run_round",
    "save_labels",
]
