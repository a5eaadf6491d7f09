"""DAgger rounds: rollouts + labels -> round dataset -> fine-tune -> evaluate -> DONE.

    hooks = default_hooks(data_dir, closed_loop_evaluation(motionlm.eval.closed_loop.evaluate))
    rows = run_dagger(cfg, "runs/ft", "runs/dagger", hooks)   # rerun: continues

RUN/rounds/NNN/ is written append-only; DONE (with the round's checkpoint) is written last,
so a round is finished when DONE exists and a rerun removes a half-written round. The round
evaluation is a hook: this package never imports motionlm.eval.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import shutil
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from motionlm.agent.policy import load_policy
from motionlm.agent.policy import make_expert as default_expert
from motionlm.config import apply_overrides, read_json, read_json_object, save_json
from motionlm.parallel import run_ordered
from motionlm.scenario import make_scenario, write_scenario
from motionlm.train.dagger.config import (
    DaggerConfig,
    DaggerError,
    beta_schedule,
    check_run_config,
    condition_config,
    eval_condition_config,
    is_model,
    is_replay,
    label_steps,
    learner_kwargs,
    mix_spec,
    rollout_condition,
    rollout_suite,
    round_seeds,
    saved_config,
)
from motionlm.train.dagger.labels import LABELS_FILE, LabelledWindows, num_labels, save_labels
from motionlm.train.dagger.report import CONDITION_KEYS, round_row, write_report
from motionlm.train.dagger.rollouts import RolloutLog, rollout_episodes

log = logging.getLogger(__name__)

INTERVENTIONS_FILE = "interventions.jsonl"
DONE_FILE = "DONE"


# evaluate(checkpoint, out_dir, cfg) -> metrics dict (collision_rate, progress_m, ...).
Evaluate = Callable[[str, Path, DaggerConfig], dict[str, Any]]


@dataclass
class RoundHooks:
    """The pieces a round calls: `default_hooks` builds the real ones, tests inject fakes.

    make_learner(checkpoint, cfg) -> Policy; finetune(round_dir, init, round_dirs, cfg) ->
    checkpoint path; evaluate(checkpoint, out_dir, cfg) -> metrics dict; make_env(cfg) and
    make_expert(env) default to motionlm.sim's make_env and Expert. With a suite, make_env and
    evaluate get one condition's plain config (`condition_config`: suite None, the
    condition's env / env_overrides / mix), once per configuration and per condition.
    """

    make_learner: Callable[[str, DaggerConfig], Any]
    finetune: Callable[[Path, str, list[Path], DaggerConfig], str]
    evaluate: Evaluate
    make_env: Callable[[DaggerConfig], Any] | None = None
    make_expert: Callable[[Any], Any] | None = None


def _make_env(cfg: DaggerConfig) -> Any:
    if is_replay(cfg):
        from motionlm.sim.replay import make_replay_env

        return make_replay_env(**dict(cfg.env_overrides))
    from motionlm.sim import make_env, parse_mix

    return make_env(
        cfg.env, dict(cfg.env_overrides) or None, mix=parse_mix(cfg.mix) if cfg.mix else None
    )


def default_hooks(
    data_dir: str | Path | Sequence[str | Path] | None, evaluate: Evaluate
) -> RoundHooks:
    """The real learner (`load_policy`) and fine-tuning on `data_dir` + the labels
    (`finetune_round`), with the caller's round evaluation (the CLI passes
    `closed_loop_evaluation(motionlm.eval.closed_loop.evaluate)`)."""

    def finetune(rdir: Path, init: str, round_dirs: list[Path], cfg: DaggerConfig) -> str:
        return finetune_round(rdir, init, round_dirs, data_dir, cfg)

    return RoundHooks(load_learner, finetune, evaluate)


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
        if num_labels(d) > 0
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
    good = WindowIndex.build(open_sources(dirs, "good", tcfg.good_labels, tcfg.good_driving), *args)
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


def closed_loop_evaluation(evaluate: Callable[..., dict[str, Any]]) -> Evaluate:
    """The round evaluation through a closed-loop evaluator with the signature of
    `motionlm.eval.closed_loop.evaluate` (passed in: train does not import eval): the
    held-out seeds, env and NPC mix of the config, the learner's decoding for models."""

    def evaluate_checkpoint(ckpt: str, out: Path, cfg: DaggerConfig) -> dict[str, Any]:
        if cfg.eval_episodes == 0:
            return {}
        if cfg.suite is not None:
            raise DaggerError(
                "closed_loop_evaluation: a suite config is evaluated per condition through "
                "rounds.evaluate_round (it passes each condition's plain config)"
            )
        res = evaluate(
            str(ckpt),
            episodes=cfg.eval_episodes,
            seed=cfg.eval_seed,
            env=cfg.env,
            env_overrides=dict(cfg.env_overrides),
            workers=cfg.eval_workers,
            backend=cfg.backend,
            address=cfg.address,
            **({"envs_per_worker": cfg.envs_per_worker} if cfg.envs_per_worker > 1 else {}),
            out_dir=out,
            policy_kwargs=learner_kwargs(cfg) if is_model(ckpt) else None,
            mix=mix_spec(cfg.mix),
        )
        return {k: v for k, v in res.items() if not k.startswith("_")}

    return evaluate_checkpoint


def evaluate_round(hooks: RoundHooks, ckpt: str, out: Path, cfg: DaggerConfig) -> dict[str, Any]:
    """A round (or the init) evaluation through `hooks.evaluate`. Without a suite: one call.
    With one: one call per condition (eval_episodes episodes each, seeds eval_seed.., into
    out/<condition>/) with that condition's plain config (`eval_condition_config`); the result
    holds each condition's metrics under "conditions" and, for the round's headline columns,
    their mean over the conditions (None where a condition lacks the metric)."""
    suite = rollout_suite(cfg)
    if suite is None:
        return hooks.evaluate(ckpt, out, cfg)
    if cfg.eval_episodes == 0:
        return {}
    per: dict[str, dict[str, Any]] = {}
    for cond in suite.conditions:
        per[cond.name] = hooks.evaluate(
            ckpt, out / _dirname(cond.name), eval_condition_config(cfg, cond)
        )
    metrics: dict[str, Any] = {}
    for key in CONDITION_KEYS:
        vals = [m.get(key) for m in per.values()]
        ok = [float(v) for v in vals if isinstance(v, (int, float))]
        metrics[key] = sum(ok) / len(ok) if ok and len(ok) == len(vals) else None
    metrics["conditions"] = per
    return metrics


def _dirname(name: str) -> str:
    """A condition name as a directory name."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "condition"


def prior_label_dirs(cfg: DaggerConfig) -> list[Path]:
    """cfg.prior_labels as dirs; DaggerError naming the first without its labels file."""
    dirs = [Path(p) for p in cfg.prior_labels]
    for d in dirs:
        if not (d / LABELS_FILE).is_file():
            raise DaggerError(
                f"prior_labels: {d / LABELS_FILE} does not exist (expected a DAgger round dir, "
                "RUN/rounds/NNN, of a finished run)"
            )
    return dirs


def _finished_rounds(run: Path) -> list[int]:
    """0, 1, ... up to the first round without its DONE file."""
    done = []
    r = 0
    while (run / "rounds" / f"{r:03d}" / DONE_FILE).is_file():
        done.append(r)
        r += 1
    return done


def _load_rows(run: Path) -> list[dict[str, Any]]:
    p = run / "rounds.json"
    rows = read_json(p, "DAgger rounds file", DaggerError) if p.exists() else []
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise DaggerError(f"DAgger rounds file {p}: expected a JSON list of row objects")
    done = set(_finished_rounds(run))
    return [r for r in rows if r.get("round") == "init" or r.get("round") in done]


def run_dagger(
    cfg: DaggerConfig,
    init: str | Path,
    out_dir: str | Path,
    hooks: RoundHooks,
    stop_after: int | None = None,
) -> list[dict[str, Any]]:
    """Run (or continue) the rounds; returns the per-round rows of rounds.json.

    `hooks` (`default_hooks`): the learner, fine-tuning and evaluation of each round.
    `stop_after`: return after finishing that many rounds in this call (tests, budgets).
    """
    run = Path(out_dir)
    run.mkdir(parents=True, exist_ok=True)
    check_run_config(run, cfg, str(init))
    prior_label_dirs(cfg)  # a missing one is named before any rollout runs
    save_json({"init": str(init), **saved_config(cfg)}, run / "config.json")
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
        m = evaluate_round(hooks, str(init), run / "eval_init", cfg)
        rows.insert(0, round_row("init", None, m, {}, time.perf_counter() - t0))
        write_report(run, rows)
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
        write_report(run, rows)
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
    make_learner = None if cfg.rollout_policy is not None else hooks.make_learner
    setup = (cfg, ckpt, hooks.make_env, hooks.make_expert, make_learner)
    workers = min(cfg.rollout_workers, cfg.episodes)
    if cfg.backend == "local" and workers > 1:
        _check_picklable(setup)
    seeds = round_seeds(cfg, r)
    # A task = envs_per_worker seeds stepped in lockstep in one worker (batched learner
    # replans, `rollout_episodes`); tasks spread over the workers: the same episodes.
    E = max(1, min(cfg.envs_per_worker, len(seeds)))
    rollouts = run_ordered(
        _rollout_task,
        [(seeds[i : i + E], beta, r) for i in range(0, len(seeds), E)],
        workers=workers,
        backend=cfg.backend,
        init=_rollout_init,
        init_args=(*setup, E),
        close=_rollout_close,
        address=cfg.address,
        progress=True,
        desc=f"round {r} rollouts",
    )
    episodes: list[RolloutLog] = [ep for chunk in rollouts.results for ep in chunk]
    t_roll = time.perf_counter() - t_round
    dt = float(episodes[0].scene.dt)
    horizon = label_steps(cfg, dt)
    info: dict[str, Any] = {
        "round": r,
        "beta": beta,
        "seeds": round_seeds(cfg, r),
        "gate": list(cfg.gate.kinds),
    }
    # With a suite: each rollout's condition and the config it drove in (scene order).
    conds = scene_conditions(cfg, seeds) if cfg.suite is not None else None
    if conds is not None:
        info["suite"] = str(cfg.suite["suite"]["name"])
        info["scene_conditions"] = conds
    write_dataset(rdir, (ep.scene for ep in episodes), info_extra={"dagger": info})
    names = None if conds is None else [c["condition"] for c in conds]
    n_labels = save_labels(rdir / LABELS_FILE, episodes, r, horizon, conditions=names)
    ivs = [iv for ep in episodes for iv in ep.interventions]
    (rdir / INTERVENTIONS_FILE).write_text("".join(json.dumps(iv) + "\n" for iv in ivs))
    n_scen = _write_scenarios(run, cfg, r, episodes, dt)
    # Fine-tune on all rounds so far, then evaluate.
    t1 = time.perf_counter()
    round_dirs = prior_label_dirs(cfg) + [run / "rounds" / f"{i:03d}" for i in range(r + 1)]
    start = init if cfg.train_from == "init" else ckpt
    new_ckpt = str(hooks.finetune(rdir, start, round_dirs, cfg)) if cfg.train_steps > 0 else ckpt
    t_train = time.perf_counter() - t1
    t2 = time.perf_counter()
    metrics = evaluate_round(hooks, new_ckpt, rdir / "eval", cfg)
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
        "ended_offroad": sum(ep.ended_offroad for ep in episodes),
        "scenarios_added": n_scen,
        "label_time_s": sum(ep.label_time_s for ep in episodes),
        "rollout_s": t_roll,
        "worker_restarts": rollouts.restarts,
        "train_s": t_train,
        "eval_s": t_eval,
    }
    if names is not None:
        stats["condition_episodes"] = dict(Counter(names))
        stats["condition_labels"] = {n: 0 for n in stats["condition_episodes"]}
        for name, ep in zip(names, episodes, strict=True):
            stats["condition_labels"][name] += len(ep.labels)
    row = round_row(r, new_ckpt, metrics, stats, time.perf_counter() - t_round)
    save_json({"checkpoint": new_ckpt, **row}, rdir / DONE_FILE)  # last: the round is finished
    log.info("round %d: %s", r, {k: row[k] for k in ("labels", "interventions", "collision_rate")})
    return new_ckpt, row


# ------------------------------------------------------------------------ rollout workers
# One rollout worker (this process, a pool process or a Ray actor, motionlm.parallel): its
# env, expert and learner are built once from the config and the checkpoint; each item is
# one seed. A rollout depends only on its seed (env.reset(seed), the learner reseeded, the
# mixture coin from (seed, round)), so the round's files do not depend on the worker count.
# With a suite the envs are built per condition configuration on first use and cached (the
# last MAX_CONDITION_ENVS configurations, each with as many envs as a task needed).

RolloutSetup = tuple[
    DaggerConfig, str, Any, Any, Any
]  # cfg, ckpt, make_env, make_expert, make_learner

MAX_CONDITION_ENVS = 4  # condition configurations a worker keeps envs for (least recent out)


@dataclass
class _RolloutWorker:
    """A rollout worker's state: E envs, the learner (loaded once) and one expert per env.

    With a suite `envs` is empty and `cached` maps a condition configuration (its JSON key)
    to the envs built for it, most recently used last."""

    cfg: DaggerConfig
    envs: list[Any]
    learner: Any
    experts: dict[int, Any]
    make_env: Callable[[DaggerConfig], Any] | None = None
    make_expert: Callable[[Any], Any] | None = None
    cached: OrderedDict[str, list[Any]] = field(default_factory=OrderedDict)
    threads: int = 0  # the process's torch intra-op threads before `_rollout_init` (restored)

    def learner_factory(self) -> Any:
        return self.learner

    def expert_for(self, env: Any) -> Any:
        return self.experts[id(env)]

    def envs_for(self, seeds: list[int]) -> list[Any]:
        """One env per seed: the worker's envs, or (suite) each seed's condition's env."""
        if self.cfg.suite is None:
            return self.envs[: len(seeds)]
        cfgs = [_episode_config(self.cfg, s) for s in seeds]
        keys = [json.dumps([c.env, c.env_overrides, c.mix], sort_keys=True) for c in cfgs]
        need = Counter(keys)
        for key in need:
            if key in self.cached:
                self.cached.move_to_end(key)
        # Make room: drop the least recently used configurations this task does not drive.
        new = sum(1 for key in need if key not in self.cached)
        for old in [k for k in self.cached if k not in need]:
            if len(self.cached) + new <= MAX_CONDITION_ENVS:
                break
            for env in self.cached.pop(old):
                self.experts.pop(id(env), None)
                env.close()
        used: Counter[str] = Counter()
        out = []
        for key, ccfg in zip(keys, cfgs, strict=True):
            pool = self.cached.setdefault(key, [])
            if used[key] == len(pool):
                env = (self.make_env or _make_env)(ccfg)
                self.experts[id(env)] = _make_expert(self.make_expert, env)
                pool.append(env)
            out.append(pool[used[key]])
            used[key] += 1
        return out

    def all_envs(self) -> list[Any]:
        return [*self.envs, *(env for pool in self.cached.values() for env in pool)]


def _rollout_init(
    cfg: DaggerConfig,
    ckpt: str,
    make_env: Callable[[DaggerConfig], Any] | None,
    make_expert: Callable[[Any], Any] | None,
    make_learner: Callable[[str, DaggerConfig], Any] | None,
    envs_per_worker: int = 1,
) -> _RolloutWorker:
    import torch

    # One intra-op thread per rollout worker, as evaluation's episode workers: two spawned
    # workers with a thread per core each oversubscribe a small CPU (a roundabout round's
    # rollouts ran 10-15x slower than the same episodes under `motionlm eval`), and the
    # rollouts must not depend on the worker count.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    envs = []
    if cfg.suite is None:
        envs = [(make_env or _make_env)(cfg) for _ in range(max(1, int(envs_per_worker)))]
    experts = {id(env): _make_expert(make_expert, env) for env in envs}
    learner = load_policy(cfg.rollout_policy) if make_learner is None else make_learner(ckpt, cfg)
    return _RolloutWorker(cfg, envs, learner, experts, make_env, make_expert, threads=threads)


def _rollout_task(state: _RolloutWorker, item: tuple[list[int], float, int]) -> list[RolloutLog]:
    """One task: a chunk of seeds, in lockstep over the worker's envs (`rollout_episodes`)."""
    seeds, beta, r = item
    return rollout_episodes(
        state.envs_for(seeds),
        seeds,
        state.learner_factory,
        state.expert_for,
        state.cfg,
        beta,
        r,
    )


def _rollout_close(state: _RolloutWorker) -> None:
    import torch

    for env in state.all_envs():
        env.close()
    if state.threads:
        torch.set_num_threads(state.threads)


def _check_picklable(setup: RolloutSetup) -> None:
    """Local rollout workers are spawned processes: the hooks they build from must pickle."""
    import pickle

    try:
        pickle.dumps(setup)
    except Exception as e:
        raise DaggerError(
            "rollout_workers > 1 with backend 'local' sends the hooks make_env / make_expert / "
            "make_learner to worker processes: they must be picklable (module-level functions, "
            f"e.g. motionlm.train.dagger.load_learner), got: {e}"
        ) from e


def load_learner(ckpt: str, cfg: DaggerConfig) -> Any:
    """The default learner: `load_policy(ckpt)` with the config's decoding (picklable, so
    rollout worker processes can build it)."""
    return load_policy(str(ckpt), **learner_kwargs(cfg))


def _make_expert(make_expert: Callable[[Any], Any] | None, env: Any) -> Any:
    """The hook's expert, else the env's own (`motionlm.agent.policy.make_expert`)."""
    if make_expert is not None:
        return make_expert(env)
    return default_expert(env)


def scene_conditions(cfg: DaggerConfig, seeds: Sequence[int]) -> list[dict[str, Any]]:
    """Per rollout seed (in order): its condition, env, env config and NPC mix (needs a
    suite), as the round's info.json records them ("dagger" / "scene_conditions")."""
    rows = []
    for s in seeds:
        cond = rollout_condition(cfg, int(s))
        rows.append(
            {"seed": int(s), "condition": cond.name, "env": cond.env,
             "env_config": cond.overrides(int(s)), "mix": cond.mix}
        )  # fmt: skip
    return rows


def _episode_config(cfg: DaggerConfig, seed: int) -> DaggerConfig:
    """The plain config an episode drove in: cfg itself, or its condition's with a suite."""
    if cfg.suite is None:
        return cfg
    return condition_config(cfg, rollout_condition(cfg, seed), seed)


def _write_scenarios(
    run: Path, cfg: DaggerConfig, r: int, episodes: list[RolloutLog], dt: float
) -> int:
    """One scenario per intervention, per learner crash and per rollout ended off the road
    (expected "on_road"); returns how many were added."""
    out = run / "scenarios"
    added = 0
    for ep in episodes:
        ecfg = _episode_config(cfg, ep.seed)  # with a suite: the episode's condition
        events = [
            (iv["step"], iv["reason"], cfg.scenario_lead_s, iv.get("ego"))
            for iv in ep.interventions
        ]
        if ep.learner_crashed:
            events.append((len(ep.actions), "crash", cfg.scenario_crash_lead_s, None))
        if ep.ended_offroad and ep.offroad_step is not None:
            events.append((ep.offroad_step, "offroad", cfg.scenario_crash_lead_s, None))
        # (T, 2) from the first driven step: a replayed log's scene starts with its history
        ego_xy = ep.scene.tracks.xy[ep.scene.ego, max(ep.scene.current_step, 0) :]
        ego_xy = ego_xy.astype(np.float64)
        for step, reason, lead, ego in events:
            start = max(0, int(step) - round(lead / dt))
            sc = make_scenario(
                round_index=r,
                env=ecfg.env,
                env_overrides=dict(ecfg.env_overrides),
                seed=ep.seed,
                actions=ep.actions,
                event_step=int(step),
                reason=reason,
                lead_s=lead,
                dt=dt,
                horizon_s=cfg.scenario_horizon_s,
                ego=ego,
                mix=ecfg.mix,
                ego_at_start={"x": float(ego_xy[start, 0]), "y": float(ego_xy[start, 1])},
                target_speed=ep.target_speed,
                expected="on_road" if reason == "offroad" else "no_crash",
            )
            path = out / f"{sc.name}.json"
            if not path.exists():
                write_scenario(out, sc)
                added += 1
    return added
