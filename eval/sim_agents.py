"""Sim-agent evaluation: closed-loop rollouts of every agent, saved and scored for realism.

    res = evaluate_sim_agents("runs/ft", ["data/womd_val"], "out/sim", num_rollouts=32)
    # out/sim/rollouts/<scenario_id>.npz   (motionlm.agent.sim_agents' rollout format)
    # out/sim/realism.json, out/sim/realism.md

model_spec: "logged" (the log itself: the ceiling), "constant-velocity" (every agent keeps
its current velocity) or a checkpoint directory (`motionlm.checkpoint.load_pretrained`).
data_dirs: motionlm datasets (`motionlm convert` output), raw WOMD TFRecord files or folders,
or AV2 scenario folders; only logged scenarios (current_step >= 0) are used, in the order of
data_dirs then of the scenes inside each. `scenes`: scene ids or positions in that order
(None: all; `max_scenes` caps the count).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from motionlm.agent.sim_agents import (
    SIM_AGENTS_TOP_P,
    WOSAC_ROLLOUTS,
    WOSAC_STEPS,
    constant_velocity_rollouts,
    logged_rollouts,
    save_rollouts,
    simulate_agents,
)
from motionlm.eval.realism import FEATURES, WOSAC_2024, config_json, mean_realism, scene_realism
from motionlm.scene import Scene

BASELINES = {
    "logged": "logged",
    "log": "logged",
    "constant-velocity": "constant-velocity",
    "constant_velocity": "constant-velocity",
    "cv": "constant-velocity",
}


class SimAgentsEvalError(ValueError):
    """A model spec or data path cannot be used (the message names it)."""


def iter_logged_scenes(data_dirs: Sequence[str | Path]) -> Iterator[Scene]:
    """Logged scenes (current_step >= 0) of every data path, in order."""
    from motionlm.dataset import Dataset
    from motionlm.realdata import list_records, read_record

    for d in data_dirs:
        p = Path(d)
        if (p / "meta" / "info.json").is_file():
            for sc in Dataset(p):
                if sc.current_step >= 0:
                    yield sc
            continue
        if not p.exists():
            raise SimAgentsEvalError(f"{p}: no such dataset, WOMD file or AV2 folder")
        is_womd = (p.is_file() and ".tfrecord" in p.name) or (
            p.is_dir() and any(".tfrecord" in f.name for f in p.rglob("*") if f.is_file())
        )
        for ref in list_records("womd" if is_womd else "av2", [str(p)]):
            yield read_record(ref)


def _chosen(all_scenes: Iterator[Scene], scenes: Sequence[str | int] | None, max_scenes):
    want = None if scenes is None else [str(s) for s in scenes]
    n = 0
    for i, sc in enumerate(all_scenes):
        if max_scenes is not None and n >= max_scenes:
            return
        if want is None or str(sc.scene_id) in want or str(i) in want:
            n += 1
            yield sc


def evaluate_sim_agents(
    model_spec: str | Path,
    data_dirs: Sequence[str | Path],
    out_dir: str | Path,
    num_rollouts: int = WOSAC_ROLLOUTS,
    scenes: Sequence[str | int] | None = None,
    seed: int = 0,
    horizon_steps: int = WOSAC_STEPS,
    temperature: float = 1.0,
    top_p: float = SIM_AGENTS_TOP_P,
    device: str = "cpu",
    max_scenes: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Roll out, save and score the chosen scenes; returns what realism.json holds."""
    from tqdm import tqdm

    out = Path(out_dir)
    roll_dir = out / "rollouts"
    kind = BASELINES.get(str(model_spec).strip().lower())
    pre = None
    if kind is None:
        from motionlm.checkpoint import load_pretrained

        pre = load_pretrained(model_spec, device=device)
        kind = "model"
    rows, t_sim = [], 0.0
    bar = tqdm(
        _chosen(iter_logged_scenes(data_dirs), scenes, max_scenes),
        desc="sim agents",
        unit="scene",
        disable=not progress,
    )
    for sc in bar:
        t = time.perf_counter()
        if kind == "logged":
            sim = logged_rollouts(sc, num_rollouts, horizon_steps)
        elif kind == "constant-velocity":
            sim = constant_velocity_rollouts(sc, num_rollouts, horizon_steps)
        else:
            sim = simulate_agents(
                pre,
                sc,
                num_rollouts,
                seed=seed,
                temperature=temperature,
                top_p=top_p,
                horizon_steps=horizon_steps,
            )
        dt = time.perf_counter() - t
        t_sim += dt
        path = save_rollouts(sim, roll_dir)
        row = scene_realism(sc, sim)
        row.update(
            rollout_file=str(path.relative_to(out)),
            num_simulated=sim.num_objects,
            simulate_s=round(dt, 3),
        )
        rows.append(row)
        bar.set_postfix(meta=f"{row['metametric']:.3f}")
    if not rows:
        raise SimAgentsEvalError(
            f"no logged scenario (current_step >= 0) selected in {[str(d) for d in data_dirs]}"
        )
    res = {
        "model": str(model_spec),
        "kind": kind,
        "data": [str(d) for d in data_dirs],
        "config": {
            "num_rollouts": num_rollouts,
            "seed": seed,
            "horizon_steps": horizon_steps,
            "temperature": temperature,
            "top_p": top_p,
            "estimators": config_json(),
        },
        "mean": mean_realism(rows),
        "scenes": rows,
        "simulate_s": round(t_sim, 3),
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "realism.json").write_text(json.dumps(res, indent=2, allow_nan=True) + "\n")
    (out / "realism.md").write_text(realism_markdown(res))
    return res


def realism_markdown(res: dict[str, Any]) -> str:
    """realism.md: the mean meta-metric and likelihoods, then one row per scene."""
    m = res["mean"]
    short = {n: n.replace("distance_to_", "d_").replace("_indication", "") for n in FEATURES}
    head = ["scene", "meta", *(short[n] for n in FEATURES), "minADE"]
    lines = [
        f"# Sim-agent realism: {res['model']}",
        "",
        f"{m['num_scenes']} scenes, {res['config']['num_rollouts']} rollouts, seed "
        f"{res['config']['seed']}; local WOSAC-style metric (eval/realism.py: 2D, our road "
        "edges and time to collision), not the leaderboard's.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]

    def row(name: str, r: dict[str, Any]) -> str:
        vals = [f"{r['metametric']:.4f}", *(f"{r['likelihood'][n]:.3f}" for n in FEATURES)]
        return "| " + " | ".join([name, *vals, f"{r['min_ade']:.2f}"]) + " |"

    lines.append(row("**mean**", m))
    lines += [row(r["scenario_id"], r) for r in res["scenes"]]
    lines += ["", "Weights (2024): " + ", ".join(f"{n} {WOSAC_2024[n].weight}" for n in FEATURES)]
    return "\n".join(lines) + "\n"
