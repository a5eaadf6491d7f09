"""Closed-loop evaluation: drive highway-env with a policy, log the episode, score it.

    row, log = run_episode(load_policy("expert"), "highway-v0", seed=100000)
    summary = evaluate("runs/ft", episodes=20, seed=100000, out_dir="runs/eval", workers=2)
    # runs/eval/{metrics.json, episodes.jsonl, report.md, metrics.png, topdown.png}

Seeds: episode i of an evaluation uses env reset seed S + i, and the policy's sampling
generator is seeded from the same number, so one seed always gives the same metrics.
Collection (`motionlm collect`) uses seeds 0, 1, ...; evaluation defaults to
EVAL_SEED = 100000 and up, held out from any training data.

Workers are separate processes (spawn context, so no highway-env / torch state is shared;
highway-env mutates class attributes per env type). Each worker builds the policy once;
results come back ordered by seed, so the output does not depend on the worker count.
The workers come from `motionlm.parallel.run_ordered`: a local process pool, or Ray actors
(backend="ray", the `motionlm[ray]` extra) on this machine or a cluster, same output.

`envs_per_worker` = E > 1: each worker steps E environments in lockstep
(`run_episodes_lockstep`, `motionlm.agent.batching`): a pool task is a chunk of E seeds, and
at each replan the E episodes' windows are encoded and sampled in ONE model call. Each
episode keeps its own sampling generator, so the episodes are identical to sequential ones
(only the wall-time fields differ; in lockstep an episode's policy_s includes waiting for the
others' simulator steps before the batched call).
"""

from __future__ import annotations

import functools
import json
import logging
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from motionlm.agent.policy import load_policy, policy_fingerprint, policy_kind
from motionlm.config import atomic_write_text, save_json
from motionlm.eval.metrics import EpisodeLog, aggregate_metrics, compute_metrics
from motionlm.parallel import RunStats, check_backend, run_ordered

log = logging.getLogger(__name__)

EVAL_SEED = 100_000  # evaluation seeds start here (collection uses 0..)
KEEP_LOGS = 3  # episodes whose full logs are kept for the report's top-down plot
# NPC population: highway-env's stock IDM cars (the usual benchmark, and what DAgger rollouts
# drive in); "default" is the labelled driver mix `motionlm collect` uses.
DEFAULT_MIX = "none"


class EvalError(ValueError):
    """Bad evaluation arguments (episode count, env name, output dir)."""


REPLAY_ENV = "replay"  # the log replay over converted real scenes (motionlm.sim.replay)
REPLAY_KEYS = ("data", "ego", "others", "ego_control")  # its env_overrides


def env_canon(env_name: str) -> str:
    """'replay', or highway-env's canonical name ('highway' -> 'highway-v0')."""
    if str(env_name).strip().lower() == REPLAY_ENV:
        return REPLAY_ENV
    from motionlm.sim.env import canonical_env_name

    return canonical_env_name(env_name)


def make_eval_env(env_name: str, env_overrides: dict[str, Any] | None, mix: str | None) -> Any:
    """make_env with the NPC driver mix: "default", "none"/None (stock IDM) or "a=p,b=q".
    "replay": `motionlm.sim.replay.make_replay_env(**env_overrides)` (data=[DIR, ...], ego,
    others, ego_control; the driver mix does not apply)."""
    if env_canon(env_name) == REPLAY_ENV:
        from motionlm.sim.replay import make_replay_env

        over = dict(env_overrides or {})
        unknown = sorted(set(over) - set(REPLAY_KEYS))
        if unknown:
            raise EvalError(
                f"unknown replay env config key {unknown[0]!r}; known: {', '.join(REPLAY_KEYS)}"
            )
        if not over.get("data"):
            raise EvalError("--env replay needs --data DIR [DIR ...] (converted datasets)")
        return make_replay_env(**over)
    from motionlm.sim.drivers import parse_mix
    from motionlm.sim.env import make_env

    key = None if mix is None else str(mix).strip().lower()
    drivers = None if key in (None, "none", "") else parse_mix(None if key == "default" else mix)
    return make_env(env_name, env_overrides, mix=drivers)


def run_episode(
    policy: Any,
    env_name: str = "highway-v0",
    seed: int = EVAL_SEED,
    env_overrides: dict[str, Any] | None = None,
    record: bool = False,
    max_steps: int | None = None,
    env: Any = None,
    mix: str | None = DEFAULT_MIX,
    reset_options: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], EpisodeLog]:
    """One episode: reset(seed) -> act / step until terminated or truncated -> metrics row.

    record=True keeps the policy's plans (`last_plan` at every replan) in the log for
    rerun / top-down plots. `env` reuses an environment made with the same name/overrides.
    `mix`: NPC drivers ("none" = highway-env's stock IDM cars, the default; "default" = the
    labelled collection mix; or "label=p,..." as `motionlm collect --mix`).
    `reset_options` go to env.reset (the log replay: {"scene": i} picks scene i).
    Returns (row: {"seed", "policy", "steps", "wall_s", <metric>: value, ...}, EpisodeLog);
    a replay row also names the replayed scene ("scene").
    """
    from motionlm.sim import env_action, make_recorder

    canon = env_canon(env_name)
    env = env if env is not None else make_eval_env(canon, env_overrides, mix)
    t_start = time.perf_counter()
    if reset_options is None:
        env.reset(seed=int(seed))
    else:
        env.reset(seed=int(seed), options=dict(reset_options))
    recorder = make_recorder(env, ego_label=getattr(policy, "ego_label", "learner"))
    try:
        policy.reset(env, int(seed), recorder=recorder)
    except TypeError:  # a policy without the recorder keyword
        policy.reset(env, int(seed))
    controls: list[np.ndarray] = []
    policy_ms: list[float] = []
    replan_ms: list[float] = []
    plans: list[dict] = []
    step = 0
    done = False
    while not done and (max_steps is None or step < max_steps):
        t0 = time.perf_counter()
        action = np.asarray(policy.act(env), np.float64)
        ms = (time.perf_counter() - t0) * 1e3
        policy_ms.append(ms)
        if getattr(policy, "replanned", True):
            replan_ms.append(ms)
            if record and policy.last_plan is not None:
                plans.append({**policy.last_plan, "step": step})
        controls.append(action)
        _, _, terminated, truncated, _ = env.step(env_action(env, action))
        recorder.record()
        step += 1
        done = bool(terminated or truncated)
    scene = recorder.scene(scene_id=f"{canon}-{policy.name}-{seed}", seed=int(seed), env_name=canon)
    extras_fn = getattr(env.unwrapped, "episode_extras", None)
    extras = extras_fn() if extras_fn is not None else {}
    T = scene.tracks.num_steps
    ctrl = np.full((T, 2), np.nan)
    if controls:
        ctrl[: len(controls)] = np.stack(controls)
    pms = np.full(T, np.nan)
    pms[: len(policy_ms)] = policy_ms
    ep = EpisodeLog(
        scene=scene,
        controls=ctrl,
        replan_ms=np.asarray(replan_ms, np.float64),
        policy_ms=pms,
        policy=str(policy.name),
        seed=int(seed),
        wall_s=time.perf_counter() - t_start,
        plans=tuple(plans),
        **extras,
    )
    row: dict[str, Any] = {"seed": int(seed), "policy": str(policy.name), "steps": step}
    if ep.source_scene:
        row["scene"] = ep.source_scene
    row.update(compute_metrics(ep))
    row["wall_s"] = ep.wall_s
    row["policy_s"] = float(np.sum(policy_ms)) / 1e3
    return row, ep


def run_episodes_lockstep(
    policies: Sequence[Any],
    env_name: str,
    seeds: Sequence[int],
    env_overrides: dict[str, Any] | None = None,
    records: Sequence[bool] | None = None,
    envs: Sequence[Any] | None = None,
    mix: str | None = DEFAULT_MIX,
    reset_options: Sequence[dict[str, Any] | None] | None = None,
    batcher: Any = None,
) -> list[tuple[dict[str, Any], EpisodeLog]]:
    """len(seeds) episodes stepped in lockstep in this process -> [(row, log)] in seed order,
    identical to `run_episode` on each seed (but the wall-time fields).

    Episode i drives `policies[i]` (distinct objects: `motionlm.agent.batching.replicas`) in
    `envs[i]` (made here when None) with `records[i]` / `reset_options[i]`. Model policies'
    replans go through one `PlanBatcher` (`batcher`, made here when None; its `stats` count
    the batched calls): at each replan every waiting episode's window is planned in one call.
    An exception in one episode stops the others and is raised here.
    """
    from motionlm.agent.batching import PlanBatcher, attach, run_lockstep

    n = len(seeds)
    if len(policies) < n or (envs is not None and len(envs) < n):
        raise EvalError(f"run_episodes_lockstep: {n} seeds need {n} policies and envs")
    canon = env_canon(env_name)
    envs = (
        list(envs)
        if envs is not None
        else [make_eval_env(canon, env_overrides, mix) for _ in range(n)]
    )
    recs = list(records) if records is not None else [False] * n
    opts = list(reset_options) if reset_options is not None else [None] * n
    batcher = batcher if batcher is not None else PlanBatcher(n)
    attach(policies[:n], batcher)
    tasks = [
        functools.partial(
            run_episode,
            policies[i],
            canon,
            int(seeds[i]),
            env_overrides,
            record=bool(recs[i]),
            env=envs[i],
            mix=mix,
            reset_options=opts[i],
        )
        for i in range(n)
    ]
    try:
        return run_lockstep(tasks, batcher)
    finally:
        attach(policies[:n], None)


# ------------------------------------------------------------------------------ workers

_WORKER: dict[str, Any] = {}


def _worker_init(
    factory: Callable[[], Any],
    env_name: str,
    env_overrides: dict | None,
    mix: str | None,
    threads: int = 1,
    envs_per_worker: int = 1,
) -> None:
    import torch

    from motionlm.agent.batching import replicas

    # One intra-op thread per episode process: on small CPUs several threads per process
    # oversubscribe the cores (10x slower), and results must not depend on the worker count.
    torch.set_num_threads(threads)
    E = max(1, int(envs_per_worker))
    # E policies sharing one loaded model (replicas) and E environments: lockstep chunks.
    _WORKER["policies"] = replicas(factory, E)
    _WORKER["envs"] = [make_eval_env(env_name, env_overrides, mix) for _ in range(E)]
    _WORKER["policy"], _WORKER["env"] = _WORKER["policies"][0], _WORKER["envs"][0]
    _WORKER["args"] = (env_name, env_overrides)


def _worker_episode(
    seed: int, keep: bool, options: dict | None = None
) -> tuple[dict[str, Any], EpisodeLog | None]:
    env_name, env_overrides = _WORKER["args"]
    row, ep = run_episode(
        _WORKER["policy"],
        env_name,
        seed,
        env_overrides,
        record=keep,
        env=_WORKER["env"],
        reset_options=options,
    )
    return row, ep if keep else None


def _worker_episodes(
    seeds: list[int], keeps: list[bool], options: list[dict | None]
) -> list[tuple[dict[str, Any], EpisodeLog | None]]:
    """One pool task: a chunk of up to envs_per_worker seeds, stepped in lockstep."""
    if len(seeds) == 1:
        return [_worker_episode(seeds[0], keeps[0], options[0])]
    env_name, env_overrides = _WORKER["args"]
    results = run_episodes_lockstep(
        _WORKER["policies"],
        env_name,
        seeds,
        env_overrides,
        records=keeps,
        envs=_WORKER["envs"],
        reset_options=options,
    )
    return [(row, ep if keep else None) for (row, ep), keep in zip(results, keeps)]


def _episode_init(
    policy_factory: Callable[[], Any],
    env_name: str,
    env_overrides: dict | None,
    mix: str | None,
    envs_per_worker: int = 1,
) -> int:
    """A runner worker's state: the policy and env of `_worker_init` (one torch thread, as
    every episode process runs); returns the thread count to restore in-process."""
    import torch

    threads = torch.get_num_threads()
    _worker_init(policy_factory, env_name, env_overrides, mix, 1, envs_per_worker)
    return threads


def _episode_close(threads: int) -> None:
    import torch

    _WORKER.clear()
    torch.set_num_threads(threads)


def _episode_task(
    _state: int, item: tuple[list[int], list[bool], list[dict | None]]
) -> list[tuple[dict, Any]]:
    return _worker_episodes(*item)


def _run(
    policy_factory: Callable[[], Any],
    env_name: str,
    seeds: list[int],
    env_overrides: dict[str, Any] | None,
    workers: int,
    keep: set[int],
    progress: bool = False,
    mix: str | None = DEFAULT_MIX,
    options: list[dict | None] | None = None,
    backend: str = "local",
    address: str | None = None,
    stats: RunStats | None = None,
    envs_per_worker: int = 1,
) -> tuple[list[dict[str, Any]], list[EpisodeLog]]:
    """The episodes of `seeds` on `workers` workers of `backend` (motionlm.parallel), in seed
    order; `stats` (if given) receives the run's worker restarts."""
    keeps = [s in keep for s in seeds]
    opts = list(options) if options is not None else [None] * len(seeds)
    E = max(1, min(int(envs_per_worker), len(seeds)))  # each task: a chunk of E seeds
    cut = lambda xs: [xs[i : i + E] for i in range(0, len(xs), E)]  # noqa: E731
    run = run_ordered(
        _episode_task,
        list(zip(cut(seeds), cut(keeps), cut(opts))),
        workers=workers,
        backend=backend,
        init=_episode_init,
        init_args=(policy_factory, env_name, env_overrides, mix, E),
        close=_episode_close,
        address=address,
        progress=progress,
        desc="episodes",
    )
    if stats is not None:
        stats.__dict__.update(run.stats.__dict__)
    results = [x for chunk in run.results for x in chunk]
    rows = [r for r, _ in results]
    logs = [e for _, e in results if e is not None]
    return rows, logs


def run_episodes(
    policy_factory: Callable[[], Any],
    env_name: str,
    seeds: Iterable[int],
    env_overrides: dict[str, Any] | None = None,
    workers: int = 1,
    mix: str | None = DEFAULT_MIX,
    envs_per_worker: int = 1,
) -> list[dict[str, Any]]:
    """Metric rows of one episode per seed, in seed order. `policy_factory` must be picklable
    (e.g. `functools.partial(load_policy, "runs/ft")`) when workers > 1. `envs_per_worker`:
    episodes each worker steps in lockstep (batched replans; the same rows)."""
    rows, _ = _run(
        policy_factory,
        env_name,
        list(seeds),
        env_overrides,
        workers,
        set(),
        mix=mix,
        envs_per_worker=envs_per_worker,
    )
    return rows


def evaluate(
    policy_spec: str,
    episodes: int,
    seed: int = EVAL_SEED,
    env: str = "highway-v0",
    env_overrides: dict[str, Any] | None = None,
    workers: int = 1,
    out_dir: str | Path = "runs/eval",
    rrd: str | Path | None = None,
    scenarios: str | Path | None = None,
    policy_kwargs: dict[str, Any] | None = None,
    report: bool = True,
    progress: bool = False,
    mix: str | None = DEFAULT_MIX,
    backend: str = "local",
    address: str | None = None,
    envs_per_worker: int = 1,
) -> dict[str, Any]:
    """Evaluate a policy spec on seeds seed..seed+episodes-1 and write DIR/metrics.json,
    DIR/episodes.jsonl, DIR/report.md (+ PNGs) and, with `rrd`, the first episode's rerun
    recording. Returns the metrics.json dict.

    env="replay" (`motionlm.sim.replay`): env_overrides={"data": [DIR, ...], "ego", "others",
    "ego_control"}; the scenes are the datasets' in order (dirs as given, each in its index
    order) and episode i replays scene i mod n with seed seed+i (the policy's sampling seed).

    backend "local" (a spawn process pool) or "ray" (Ray actors; `address` as `ray.init`'s,
    "auto" for a running cluster): the same episodes.jsonl either way. metrics.json records
    the backend and "worker_restarts" (Ray workers that died and whose episodes re-ran).

    `envs_per_worker` = E: each worker steps E episodes in lockstep with batched replans
    (`run_episodes_lockstep`); the episodes are the same for any E.
    """
    backend = check_backend(backend)
    if int(envs_per_worker) < 1:
        raise EvalError(f"--envs-per-worker must be >= 1, got {envs_per_worker}")
    if scenarios is not None:
        raise EvalError("evaluate: scenario replay goes through evaluate_scenarios()")
    if int(episodes) < 1:
        raise EvalError(f"--episodes must be >= 1, got {episodes}")
    canon = env_canon(env)  # unknown env -> ValueError listing the known ones
    policy_kind(policy_spec)  # "not a model: ..." here, not inside a worker process
    replay = canon == REPLAY_ENV
    if int(workers) > 1 or replay or backend == "ray":
        make_eval_env(canon, env_overrides, mix).close()  # unknown config keys fail here too
    policy_kwargs = dict(policy_kwargs or {})
    # The model files' digest and the resolved controller, read before the episodes run (a
    # run dir trained further meanwhile would otherwise be recorded with the new files).
    fingerprint = policy_fingerprint(policy_spec, **policy_kwargs)
    factory = functools.partial(load_policy, policy_spec, **policy_kwargs)
    seeds = [int(seed) + i for i in range(int(episodes))]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    options = [{"scene": i} for i in range(len(seeds))] if replay else None
    stats = RunStats()
    rows, logs = _run(
        factory,
        canon,
        seeds,
        env_overrides,
        int(workers),
        set(seeds[:KEEP_LOGS]),
        progress,
        mix,
        options,
        backend,
        address,
        stats,
        int(envs_per_worker),
    )
    wall = time.perf_counter() - t0
    name = rows[0]["policy"]
    summary: dict[str, Any] = aggregate_metrics(rows)
    summary["policy"] = name
    summary["wall_s"] = wall
    summary["episodes_per_s"] = len(rows) / wall if wall > 0 else float("nan")
    summary["policy_time_share"] = float(
        sum(r["policy_s"] for r in rows) / max(sum(r["wall_s"] for r in rows), 1e-9)
    )
    # How it ran, not what it measured (kept out of "config": results do not depend on it).
    summary["backend"] = backend
    summary["worker_restarts"] = stats.restarts
    if backend == "ray":
        summary["ray_connect_s"] = stats.connect_s
    summary["config"] = {
        "policy_spec": str(policy_spec),
        "policy_kwargs": policy_kwargs,
        **fingerprint,
        "env": canon,
        "env_overrides": dict(env_overrides or {}),
        "mix": mix,
        "workers": int(workers),
        "envs_per_worker": int(envs_per_worker),
        "seed": int(seed),
    }
    summary["seeds"] = seeds
    save_json(_jsonable(summary), out / "metrics.json")
    atomic_write_text(
        out / "episodes.jsonl", "".join(json.dumps(_jsonable(r)) + "\n" for r in rows)
    )
    if rrd is not None and logs:
        from motionlm.eval.viz import save_episode

        save_episode(rrd, logs[0])
    if report:
        from motionlm.eval.report import write_report

        write_report(out, {name: summary}, logs={name: logs})
    summary["_logs"] = logs  # for callers combining reports (not written to disk)
    log.info(
        "%s on %s: %d episodes, collision %.3f, progress %.1f m (%s)",
        name,
        canon,
        len(rows),
        summary["collision_rate"],
        summary["progress_m"],
        out,
    )
    return summary


def evaluate_with_baselines(
    policy_spec: str, baselines: list[str], out_dir: str | Path, **kw: Any
) -> dict[str, dict[str, Any]]:
    """Evaluate the policy into DIR/ and each baseline into DIR/<baseline>/ on the same seeds;
    DIR/metrics.json gains a "baselines" key and DIR/report.md a combined table."""
    from motionlm.eval.report import write_report

    out = Path(out_dir)
    main = evaluate(policy_spec, out_dir=out, **kw)
    results = {main["policy"]: main}
    base_kw = {k: v for k, v in kw.items() if k != "rrd"}
    for b in baselines:
        r = evaluate(b, out_dir=out / _dirname(b), **{**base_kw, "policy_kwargs": None})
        results[r["policy"]] = r
    combined = {n: {k: v for k, v in r.items() if k != "_logs"} for n, r in results.items()}
    md = {k: v for k, v in combined[main["policy"]].items()}
    md["baselines"] = {n: _drop(r, ("config", "seeds")) for n, r in list(combined.items())[1:]}
    save_json(_jsonable(md), out / "metrics.json")
    write_report(out, combined, logs={main["policy"]: main["_logs"]})
    return results


def _dirname(spec: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in Path(str(spec)).name)


def _drop(d: dict, keys: tuple[str, ...]) -> dict:
    return {k: v for k, v in d.items() if k not in keys}


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and obj != obj:
        return None  # NaN -> null (JSON has no NaN)
    return obj
