"""Closed loop on real scenes: log-replay simulator, sim agents and the model as the ego.

    python -m bench.run --only replay                   # full sizes (< 10 min on 2 cores)
    python -m bench.bench_replay --quick                # smoke sizes (< 2 min)
    python -m bench.bench_replay --out /tmp/replay.json

Inputs: the two real fixtures, converted in this process with `motionlm data convert` into
a temporary folder (WOMD: the one-Scenario TFRecord, 83 tracks, 80 steps after
current_step 10; AV2: the scenario folder, 58 tracks, 60 steps after current_step 49).

1. Replay simulator (`motionlm.sim.replay` through `motionlm.eval.closed_loop.evaluate`,
   env="replay", others="log", report=False): with ego_control="log" every agent, the ego
   included, is set to its logged state each step, so the time is the simulator's own
   (event checks: collision, off-road, red light), the recorder's and the metrics'. Episodes
   replay the one scene again and again (one untimed episode first pays the imports).
   steps/s = policy steps of all episodes / evaluate's wall time, which includes making the
   env and the policy (and with workers=2 spawning the pool, each process importing torch:
   `setup_overhead_s` in the config); agent-steps/s multiplies by the scene's tracks. Rows at
   1 and 2 workers, and at one worker for the `logged` baseline (ego_control="policy": the
   ego follows its log through the plan controller and the kinematic bicycle) and the
   lane-`idm` baseline. The worker scaling (goal >= 1.7x on 2 cores) is measured on warm
   pools of 1 and 2 processes running the evaluator's own worker functions on the same
   episodes (start-up reported, not timed), as bench_eval does for highway-env; the
   end-to-end evaluate() ratio is in its config.
2. Sim agents (`motionlm.agent.sim_agents.simulate_agents`): a randomly initialised model of
   the default training size (TrainConfig's model / features / verlet tokenizer, synchronised
   as `motionlm train` does; timing does not depend on the weights) drives every agent valid
   at current_step, 32 rollouts (quick: 4) over the log's horizon. agent-steps/s = simulated
   agents x rollouts x steps / wall. One worker: one copy of the scene in this process; two
   worker processes (spawn, torch.set_num_threads(1) each, warmed by loading the model before
   the clock starts) simulate one copy each (seeds 0 and 1). The sampler is wrapped with a
   timer: `model_share` is the share of wall time inside the model call (encoder, one
   decoding step, token decoding), the rest is window building, stacking and pose updates.
3. Model as the ego (`ModelPolicy`, 16 rollouts per replan every 0.5 s, the same random
   default-size model) in the replay with the others logged: steps/s and evaluate's
   policy_time_share (share of episode wall time in `policy.act`).

CPU, one torch thread per process (as evaluation workers run). The machine is shared: every
entry records the 1-minute load average.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import torch

from bench.bench_convert import _entry as _base_entry

DATASETS = ("womd", "av2")
GOAL_WORKER_SPEEDUP = 1.7


def _entry(name: str, value: float, unit: str, **kw: Any) -> dict:
    """bench_convert's entry, with the 1-minute load average in its config."""
    kw.setdefault("load_average_1min", os.getloadavg()[0])
    return _base_entry(name, value, unit, **kw)


# ------------------------------------------------------------------ inputs


def convert_fixtures(root: Path) -> dict[str, Path]:
    """Both real fixtures converted with `motionlm data convert`: {"womd": DIR, "av2": DIR}."""
    from motionlm.cli import main
    from tests.realdata_paths import AV2_DIR, WOMD_FILE

    src = root / "womd-src"
    src.mkdir(parents=True)
    (src / Path(WOMD_FILE).name).symlink_to(Path(WOMD_FILE).resolve())
    shutil.copytree(AV2_DIR, root / "av2-src" / Path(AV2_DIR).name)
    out = {}
    for fmt in DATASETS:
        out[fmt] = root / fmt
        rc = main(["data", "convert", "--format", fmt, str(root / f"{fmt}-src"), "--out",
                   str(out[fmt])])  # fmt: skip
        if rc not in (0, None):
            raise RuntimeError(f"motionlm data convert --format {fmt} exited with {rc}")
    return out


def _scene(data: Path) -> Any:
    from motionlm.dataset import Dataset

    return Dataset(data)[0]


def random_checkpoint(directory: Path) -> Path:
    """A random-weight model of the default training size, saved as `motionlm train` would."""
    from motionlm.checkpoint import save_pretrained
    from motionlm.model import MotionLM
    from motionlm.tokenizer import build_tokenizer
    from motionlm.train.loop import TrainConfig, sync_model_config

    cfg = TrainConfig()
    tok = build_tokenizer(dict(cfg.tokenizer))
    torch.manual_seed(0)
    model = MotionLM(sync_model_config(cfg.model, cfg.features, tok))
    return save_pretrained(directory / "pretrained_model", model, tok, cfg.features)


# ------------------------------------------------------------------ 1 + 3: evaluate()


def _evaluate(spec: str, data: Path, episodes: int, workers: int, ego_control: str, out: Path):
    """evaluate() on the replay; (summary, rows of episodes.jsonl)."""
    from motionlm.eval.closed_loop import evaluate

    over = {"data": [str(data)], "ego_control": ego_control, "others": "log"}
    threads = torch.get_num_threads()
    try:
        s = evaluate(spec, episodes, env="replay", env_overrides=over, workers=workers,
                     out_dir=out, report=False)  # fmt: skip
    finally:
        torch.set_num_threads(threads)
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    return s, rows


def _warm(i: int) -> int:
    time.sleep(0.5)  # busy this process so the next warm-up call lands on the other one
    return i


def _replay_init(factory: Any, over: dict, scenes: int) -> None:
    """The evaluator's worker initializer, then one untimed episode of each scene (the first
    episode of a scene in a process builds its road geometry and pays lazy imports)."""
    from motionlm.eval import closed_loop as cl

    cl._worker_init(factory, "replay", over, None)
    for i in range(scenes):
        cl._worker_episode(0, False, {"scene": i})


def _replay_pool(workers: int, data: dict[str, Path], episodes: int) -> dict[str, tuple]:
    """Logged-ego episodes in a warm pool of `workers` spawned evaluation processes (the
    closed-loop evaluator's own initializer and episode function, both datasets in one replay
    env, each process warmed by `_replay_init`): {dataset: (steps, wall s)}, plus "_start"
    (pool start-up and warm-up s, not in the rates)."""
    import functools

    from motionlm.agent.policy import load_policy
    from motionlm.eval import closed_loop as cl

    over = {"data": [str(p) for p in data.values()], "ego_control": "log", "others": "log"}
    factory = functools.partial(load_policy, "logged")
    t0 = time.perf_counter()
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_replay_init,
                             initargs=(factory, over, len(data))) as pool:  # fmt: skip
        list(pool.map(_warm, range(workers)))
        out: dict[str, tuple] = {"_start": (time.perf_counter() - t0,)}
        for i, ds in enumerate(data):
            seeds = [cl.EVAL_SEED + k for k in range(episodes)]
            t = time.perf_counter()
            res = list(pool.map(cl._worker_episode, seeds, [False] * episodes,
                                [{"scene": i}] * episodes))  # fmt: skip
            out[ds] = (sum(r["steps"] for r, _ in res), time.perf_counter() - t)
    return out


def bench_replay_sim(data: dict[str, Path], tmp: Path, quick: bool) -> list[dict]:
    episodes = 4 if quick else 16
    out: list[dict] = []
    first = next(iter(data.values()))
    _evaluate("logged", first, 1, 1, "log", tmp / "eval-warm-up")  # imports, lazy caches
    pools = {w: _replay_pool(w, data, episodes) for w in (1, 2)}
    for ds, path in data.items():
        agents = _scene(path).tracks.num_agents
        res = {}
        for name, spec, ctl, w in (
            ("log", "logged", "log", 1),
            ("log", "logged", "log", 2),
            ("logged_policy", "logged", "policy", 1),
            ("idm_policy", "idm", "policy", 1),
        ):
            s, rows = _evaluate(spec, path, episodes, w, ctl, tmp / f"eval-{ds}-{name}-{w}")
            steps = sum(r["steps"] for r in rows)
            ep_wall = sum(r["wall_s"] for r in rows)
            res[name, w] = steps / s["wall_s"]
            cfg = dict(
                dataset=ds,
                policy=spec,
                ego_control=ctl,
                others="log",
                workers=w,
                episodes=episodes,
                steps=steps,
                agents=agents,
                wall_s=s["wall_s"],
                in_episode_steps_per_s=steps / ep_wall,
                setup_overhead_s=max(s["wall_s"] - ep_wall / w, 0.0),
                policy_time_share=s["policy_time_share"],
                measured="evaluate() wall time: env and policy set-up (with workers=2 the "
                "spawned pool's start-up) included",
            )
            tag = f"replay_{ds}_{name}_w{w}"
            out.append(_entry(f"{tag}_steps_per_s", res[name, w], "steps/s", **cfg))
            out.append(
                _entry(f"{tag}_agent_steps_per_s", res[name, w] * agents, "agent-steps/s", **cfg)
            )
        end_to_end = res["log", 2] / res["log", 1]
        (steps1, wall1), (steps2, wall2) = pools[1][ds], pools[2][ds]
        rate1, rate2 = steps1 / wall1, steps2 / wall2
        ratio = rate2 / rate1
        out.append(
            _entry(
                f"replay_{ds}_log_warm_pool_steps_per_s_w2",
                rate2,
                "steps/s",
                baseline=rate1,
                ratio=ratio,
                dataset=ds,
                episodes=episodes,
                agents=agents,
                agent_steps_per_s_w1=rate1 * agents,
                agent_steps_per_s_w2=rate2 * agents,
                pool_start_s={"1": pools[1]["_start"][0], "2": pools[2]["_start"][0]},
            )
        )
        out.append(
            _entry(
                f"replay_{ds}_log_speedup_2_workers",
                ratio,
                "x",
                goal=f">= {GOAL_WORKER_SPEEDUP:g}",
                met=ratio >= GOAL_WORKER_SPEEDUP,
                baseline=rate1,
                ratio=ratio,
                dataset=ds,
                episodes=episodes,
                measured="warm pools (start-up not timed), the evaluator's worker functions",
                evaluate_end_to_end_ratio=end_to_end,
            )
        )
    return out


def bench_model_ego(data: dict[str, Path], ckpt: Path, tmp: Path, quick: bool) -> list[dict]:
    episodes = 1 if quick else 2
    out = []
    for ds, path in data.items():
        s, rows = _evaluate(str(ckpt), path, episodes, 1, "policy", tmp / f"eval-{ds}-model")
        steps = sum(r["steps"] for r in rows)
        pol_s = sum(r["policy_s"] for r in rows)
        ep_wall = sum(r["wall_s"] for r in rows)
        out.append(
            _entry(
                f"replay_{ds}_model_ego_steps_per_s",
                steps / s["wall_s"],
                "steps/s",
                baseline=None,
                dataset=ds,
                model="random default-size model",
                num_rollouts=16,
                replan_every_s=0.5,
                others="log",
                workers=1,
                episodes=episodes,
                steps=steps,
                wall_s=s["wall_s"],
                policy_ms_per_step=pol_s / steps * 1e3,
                sim_ms_per_step=(ep_wall - pol_s) / steps * 1e3,
                policy_time_share=s["policy_time_share"],
            )
        )
        out.append(
            _entry(
                f"replay_{ds}_model_ego_policy_time_share",
                s["policy_time_share"],
                "fraction of episode wall time",
                dataset=ds,
                num_rollouts=16,
                episodes=episodes,
                steps=steps,
            )
        )
    return out


# ------------------------------------------------------------------ 2: sim agents


class TimedSampler:
    """A sim-agents sampler that adds the time spent inside the model call to `seconds`."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.features = inner.features
        self.device = inner.device
        self.seconds = 0.0
        self.calls = 0

    def __call__(self, batch: Any, generator: torch.Generator) -> Any:
        t = time.perf_counter()
        out = self.inner(batch, generator)
        self.seconds += time.perf_counter() - t
        self.calls += 1
        return out


_WORKER: dict[str, Any] = {}


def _sim_init(ckpt: str) -> None:
    from motionlm.agent.sim_agents import ModelSampler
    from motionlm.checkpoint import load_pretrained

    torch.set_num_threads(1)
    _WORKER["sampler"] = ModelSampler(load_pretrained(ckpt))


def _sim_copies(data: str, copies: int, rollouts: int, seed: int) -> tuple[float, float, int]:
    """Simulate `copies` copies of the dataset's scene 0: (wall s, model s, agent-steps)."""
    from motionlm.agent.sim_agents import simulate_agents

    scene = _scene(Path(data))
    sampler = TimedSampler(_WORKER["sampler"])
    work = 0
    t = time.perf_counter()
    for k in range(copies):
        sim = simulate_agents(sampler, scene, rollouts, seed=seed + k)
        work += sim.num_rollouts * sim.num_objects * sim.num_steps
    return time.perf_counter() - t, sampler.seconds, work


def bench_sim_agents(data: dict[str, Path], ckpt: Path, quick: bool) -> list[dict]:
    from motionlm.agent.sim_agents import horizon_for, simulated_agents

    rollouts = 4 if quick else 32
    copies = 2  # with 2 workers one per process; 1 worker: one copy (rates are per wall s)
    out: list[dict] = []
    threads = torch.get_num_threads()
    try:
        _sim_init(str(ckpt))
        one = {ds: _sim_copies(str(p), 1, rollouts, 0) for ds, p in data.items()}
    finally:
        _WORKER.clear()
        torch.set_num_threads(threads)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(2, mp_context=get_context("spawn"), initializer=_sim_init,
                             initargs=(str(ckpt),)) as pool:  # fmt: skip
        list(pool.map(_warm, range(2)))
        start_s = time.perf_counter() - t0
        two = {}
        for ds, p in data.items():
            t = time.perf_counter()
            parts = list(pool.map(_sim_copies, [str(p)] * copies, [1] * copies,
                                  [rollouts] * copies, range(copies)))  # fmt: skip
            two[ds] = (time.perf_counter() - t, sum(m for _, m, _ in parts),
                       sum(n for _, _, n in parts), sum(w for w, _, _ in parts))  # fmt: skip
    for ds, p in data.items():
        scene = _scene(p)
        wall1, model1, work = one[ds]
        wall2, model2, work2, busy2 = two[ds]
        rate1, rate2 = work / wall1, work2 / wall2
        common = dict(
            dataset=ds,
            model="random default-size model",
            simulated_agents=len(simulated_agents(scene)),
            rollouts=rollouts,
            steps=horizon_for(scene),
            scene_copies=copies,
            torch_threads=1,
        )
        out.append(
            _entry(
                f"sim_agents_{ds}_agent_steps_per_s_w1",
                rate1,
                "agent-steps/s",
                workers=1,
                wall_s=wall1,
                model_share=model1 / wall1,
                **{**common, "scene_copies": 1},
            )
        )
        out.append(
            _entry(
                f"sim_agents_{ds}_agent_steps_per_s_w2",
                rate2,
                "agent-steps/s",
                workers=2,
                wall_s=wall2,
                model_share=model2 / busy2,
                pool_start_s=start_s,
                **common,
            )
        )
        ratio = rate2 / rate1
        out.append(
            _entry(
                f"sim_agents_{ds}_speedup_2_workers",
                ratio,
                "x",
                goal=f">= {GOAL_WORKER_SPEEDUP:g}",
                met=ratio >= GOAL_WORKER_SPEEDUP,
                baseline=rate1,
                ratio=ratio,
                measured="warm pool (model loaded before timing)",
                **common,
            )
        )
        out.append(
            _entry(
                f"sim_agents_{ds}_model_share",
                model1 / wall1,
                "fraction of wall time in the model call",
                window_and_update_share=1 - model1 / wall1,
                workers=1,
                **common,
            )
        )
    return out


def run(quick: bool) -> list[dict]:
    with tempfile.TemporaryDirectory(prefix="motionlm-bench-replay-") as tmp_name:
        tmp = Path(tmp_name)
        data = convert_fixtures(tmp / "data")
        ckpt = random_checkpoint(tmp / "model")
        rows = bench_replay_sim(data, tmp, quick)
        rows += bench_sim_agents(data, ckpt, quick)
        rows += bench_model_ego(data, ckpt, tmp, quick)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer episodes, 4 sim-agent rollouts")
    p.add_argument("--out", type=Path, default=None, help="also write the entries as JSON here")
    a = p.parse_args()
    rows = run(a.quick)
    text = json.dumps(rows, indent=1)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
