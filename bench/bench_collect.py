"""Collection throughput (1 vs 2 workers), dataset size, expert quality, NPC crash rates.

    python -m bench.bench_collect --quick                 # 10 scenes x 10 s, 5 seeds x 40 s
    python -m bench.bench_collect                         # 200 scenes x 40 s, 100 seeds x 40 s
    python -m bench.bench_collect --expert-quality        # only the expert part
    python -m bench.bench_collect --collect --scenes 24   # only throughput, custom size

Expert quality: the expert drives the ego on highway-v0 (30 vehicles, 40 s) with the default
driver mix, seeds 0..N-1; collision rate, mean progress along x, and, for contrast, the share
of NPC agents of each driver label that crashed during those episodes.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from motionlm.dataset import dir_size
from motionlm.sim import DriverMix, Expert, make_env
from motionlm.sim.drivers import driver_label
from motionlm.train.collect import CollectConfig, collect


def _entry(
    name: str,
    value: float,
    unit: str,
    goal: Any = None,
    met: bool | None = None,
    baseline: float | None = None,
    ratio: float | None = None,
    **config: Any,
) -> dict:
    return {
        "name": name,
        "value": float(value),
        "unit": unit,
        "goal": goal,
        "met": met,
        "baseline": baseline,
        "ratio": ratio,
        "config": config,
    }


def bench_throughput(scenes: int, duration: float) -> list[dict]:
    out: list[dict] = []
    rate: dict[int, float] = {}
    size = 0
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            cfg = CollectConfig(
                out=f"{tmp}/w{workers}",
                env="highway",
                scenes=scenes,
                seed=0,
                workers=workers,
                duration=duration,
            )
            t = time.perf_counter()
            root = collect(cfg)
            wall = time.perf_counter() - t
            rate[workers] = scenes / wall
            size = dir_size(root)
            out.append(
                _entry(
                    f"collect_scenes_per_s_w{workers}",
                    rate[workers],
                    "scenes/s",
                    scenes=scenes,
                    duration_s=duration,
                    workers=workers,
                    wall_s=wall,
                )
            )
    speedup = rate[2] / rate[1]
    out.append(
        _entry(
            "collect_speedup_2_workers",
            speedup,
            "x",
            goal=">= 1.7",
            met=speedup >= 1.7,
            baseline=rate[1],
            ratio=speedup,
            scenes=scenes,
            duration_s=duration,
        )
    )
    out.append(
        _entry(
            "dataset_size",
            size / 1e6,
            "MB",
            scenes=scenes,
            duration_s=duration,
            mb_per_scene=size / 1e6 / scenes,
        )
    )
    return out


def expert_quality(seeds: int, duration: float = 40.0, vehicles: int = 30) -> dict[str, Any]:
    """Expert on the ego over seeds 0..seeds-1; returns rates and per-label NPC crash shares."""
    env = make_env("highway", {"vehicles_count": vehicles, "duration": duration}, mix=DriverMix())
    crashes = 0
    progress: list[float] = []
    n_label: dict[str, int] = {}
    c_label: dict[str, int] = {}
    t = time.perf_counter()
    for s in range(seeds):
        env.reset(seed=s)
        u = env.unwrapped
        ex = Expert(env)
        x0 = float(u.vehicle.position[0])
        npcs = [v for v in u.road.vehicles if v is not u.vehicle]
        done = False
        while not done:
            _, _, term, trunc, _ = ex.step_env(env)
            done = term or trunc
        crashes += int(u.vehicle.crashed)
        progress.append(float(u.vehicle.position[0] - x0))
        for v in npcs:
            lab = driver_label(v)
            n_label[lab] = n_label.get(lab, 0) + 1
            c_label[lab] = c_label.get(lab, 0) + int(v.crashed)
    wall = time.perf_counter() - t
    return {
        "episodes": seeds,
        "collision_rate": crashes / seeds,
        "ego_crashes": crashes,
        "mean_progress_m": float(np.mean(progress)),
        "min_progress_m": float(np.min(progress)),
        "npc_crash_share": {k: c_label[k] / n_label[k] for k in sorted(n_label)},
        "npc_count": dict(sorted(n_label.items())),
        "wall_s": wall,
    }


def bench_expert(seeds: int) -> list[dict]:
    q = expert_quality(seeds)
    cfg = {"episodes": seeds, "duration_s": 40.0, "vehicles": 30, "env": "highway-v0"}
    out = [
        _entry(
            "expert_collision_rate",
            q["collision_rate"],
            "fraction",
            goal="0",
            met=q["ego_crashes"] == 0,
            **cfg,
        ),
        _entry("expert_mean_progress", q["mean_progress_m"], "m", **cfg, min_m=q["min_progress_m"]),
    ]
    for lab, share in q["npc_crash_share"].items():
        out.append(
            _entry(f"npc_crash_share_{lab}", share, "fraction", **cfg, agents=q["npc_count"][lab])
        )
    return out


def run(quick: bool) -> list[dict]:
    if quick:
        return bench_throughput(10, 10.0) + bench_expert(5)
    return bench_throughput(200, 40.0) + bench_expert(100)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--expert-quality", action="store_true", help="only the expert part")
    p.add_argument("--collect", action="store_true", help="only the throughput part")
    p.add_argument("--scenes", type=int, default=None, help="throughput scenes (override)")
    p.add_argument("--duration", type=float, default=None, help="throughput scene seconds")
    p.add_argument("--seeds", type=int, default=None, help="expert-quality episodes (override)")
    p.add_argument("--out", type=Path, default=None, help="write the entries as JSON here")
    a = p.parse_args()
    both = not (a.expert_quality or a.collect)
    res: list[dict] = []
    if a.collect or both:
        n = a.scenes or (10 if a.quick else 200)
        d = a.duration or (10.0 if a.quick else 40.0)
        res += bench_throughput(n, d)
    if a.expert_quality or both:
        res += bench_expert(a.seeds or (5 if a.quick else 100))
    text = json.dumps(res, indent=1)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
