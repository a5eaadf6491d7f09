"""Condition suites in closed loop: every policy on every condition, one table and one plot.

    from motionlm.sim.conditions import load_suite
    res = evaluate_suite(["runs/ft", "constant-velocity"], load_suite("default"), "runs/suite")
    # runs/suite/<condition>/<policy>/{metrics.json, episodes.jsonl}  one evaluation per cell
    # runs/suite/{suite.json, suite.md, suite.png}                     the suite's summary

A *cell* is one (condition, policy) pair: `motionlm.eval.closed_loop.evaluate` on the
condition's env, config and driver mix, seeds suite.seed .. suite.seed + episodes - 1 (the same
seeds in every cell, so the policies drive the same starts). The expert is evaluated in every
condition even when not asked for: progress is reported as a percentage of the expert's in the
same condition (a 2-lane road or a roundabout has less road to cover than the training
highway, so metres alone do not compare across conditions).

Per cell: collision, off-road and hard-brake rates, progress (m and % of the expert's) and mean
absolute jerk, each with its standard error over episodes (a rate p over n episodes:
sqrt(p (1 - p) / n); a mean: the sample standard deviation / sqrt(n); the progress percentage's
SE treats the expert's mean as exact). Goals against the expert in the same condition
(`GOALS`): collision rate at most 0.02 above the expert's, off-road rate no higher, progress at
least 95 % of the expert's; a cell passes when all three hold.

Paired comparison (`compare`, CLI `--compare POLICY`). Every cell drives the same seeds, so
two policies can be compared episode by episode: per condition, the mean of the per-seed
differences (collision and off-road as 0/1 per episode, progress as % of the expert's mean)
and its standard error, the sample std of the differences / sqrt(n). That SE leaves out the
start-to-start spread both policies share, so it is smaller than the cells' own SEs combined.
A policy is "better" in a condition where some metric improves by more than 2 SE and none
worsens by more than 2 SE ("worse" the other way round, "mixed" where one metric improves
and another worsens, else "no difference"): "better than BC by more than two standard
errors", measured on the same starts.

Sampled config keys. `evaluate` takes one config per call and a contiguous seed range, so a
condition whose keys are drawn per seed would need one call per episode, and the policies would
still be compared on configurations that change from seed to seed. An eval suite therefore
must not sample: a condition with `sample` keys is a SuiteError before anything runs (the
covering collection suites sample; the evaluation suites fix their configs).

Resume. A cell whose DIR/metrics.json already holds the same configuration (seeds, policy
spec and kwargs, env, overrides, driver mix, and the policy's fingerprint: the digest of the
model files the spec resolves to and the resolved controller settings) and whose
episodes.jsonl has its rows is read back, not re-run, so an interrupted suite continues where
it stopped. A metrics.json with a different configuration is an error naming the file and
the keys that differ (`overwrite=True` re-runs it): a run dir trained further under the same
path, or a changed controller default, is not silently reused.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from motionlm.agent.policy import (
    BUILTIN_POLICIES,
    MODEL_SPEC_KINDS,
    policy_fingerprint,
    policy_kind,
)
from motionlm.config import atomic_write_text, save_json
from motionlm.eval.closed_loop import _dirname, _jsonable, evaluate
from motionlm.sim.conditions import Condition, Suite, SuiteError

log = logging.getLogger(__name__)

REFERENCE = "expert"  # the policy progress is measured against, evaluated in every condition
MODEL_KINDS = MODEL_SPEC_KINDS  # the specs `policy_kwargs` apply to
PLAN_DIAGNOSTICS = ("expert-plan", "expert-tokens")  # take the model's replan period only

# (episode row key, cell key, kind): the per-episode values a cell summarises. Rates count the
# episodes whose value is > 0 (as `aggregate_metrics`); means skip NaN.
CELL_METRICS: tuple[tuple[str, str, str], ...] = (
    ("collision", "collision_rate", "rate"),
    ("offroad", "offroad_rate", "rate"),
    ("progress_m", "progress_m", "mean"),
    ("hard_brake", "hard_brake_rate", "rate"),
    ("mean_abs_jerk", "mean_abs_jerk", "mean"),
)
# Goals against the expert in the same condition.
GOALS: dict[str, float] = {
    "collision_margin": 0.02,  # collision_rate <= expert's + 0.02
    "offroad_margin": 0.0,  # offroad_rate <= expert's
    "progress_pct": 95.0,  # progress >= 95 % of the expert's
}
# (episode row key, paired key, kind, sign): what `paired_stats` compares; sign +1 = higher is
# better. Rates compare the per-episode 0/1 outcome; progress compares % of the expert's mean.
PAIRED_METRICS: tuple[tuple[str, str, str, int], ...] = (
    ("collision", "collision", "rate", -1),
    ("offroad", "offroad", "rate", -1),
    ("progress_m", "progress_pct", "mean", +1),
)
PAIRED_Z = 2.0  # standard errors a paired difference must exceed to count
_EPS = 1e-9  # float slack in the goal comparisons (0.02 above the expert passes)
# metrics.json "config" keys that decide a cell's episodes (workers / envs_per_worker do not).
# The fingerprint keys (`policy_fingerprint`: the model files' digest and the resolved
# controller) were added later: a cell written before them is reused by its spec path, with
# a warning, since nothing on disk says what it ran.
_FINGERPRINT_KEYS = ("policy_digest", "controller")
_SAME_KEYS = (
    "policy_spec",
    "policy_kwargs",
    "env",
    "env_overrides",
    "mix",
    "seed",
    *_FINGERPRINT_KEYS,
)


# ------------------------------------------------------------------------------ statistics


def rate_stats(values: Sequence[float]) -> tuple[float, float]:
    """(p, SE) of the share of episodes with a value > 0: SE = sqrt(p (1 - p) / n)."""
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return math.nan, math.nan
    p = float(np.mean(v > 0))
    return p, math.sqrt(p * (1.0 - p) / v.size)


def mean_stats(values: Sequence[float]) -> tuple[float, float]:
    """(mean, SE) over the finite values: SE = sample std (ddof 1) / sqrt(n); NaN below 2."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan
    se = float(np.std(v, ddof=1) / math.sqrt(v.size)) if v.size > 1 else math.nan
    return float(v.mean()), se


def cell_stats(rows: Sequence[Mapping[str, Any]]) -> dict[str, float | int]:
    """Episode rows (episodes.jsonl) -> {"episodes": n, <key>: value, <key>_se: SE, ...} for
    the keys of CELL_METRICS. A row without a metric (or null, NaN in JSON) skips it."""
    out: dict[str, float | int] = {"episodes": len(rows)}
    for row_key, key, kind in CELL_METRICS:
        vals = [math.nan if r.get(row_key) is None else float(r[row_key]) for r in rows]
        if kind == "rate":
            value, se = rate_stats([v for v in vals if math.isfinite(v)])
        else:
            value, se = mean_stats(vals)
        out[key], out[f"{key}_se"] = value, se
    return out


def add_progress_pct(cell: dict[str, Any], expert_progress_m: float) -> dict[str, Any]:
    """cell + progress_pct (100 * progress / the expert's) and its SE (the expert's mean taken
    as exact); NaN when the expert made no progress."""
    ref = float(expert_progress_m)
    ok = math.isfinite(ref) and ref > 0
    # 100 * (x / ref), not 100 * x / ref: x / x is exactly 1, so the expert's own is 100.0.
    cell["progress_pct"] = 100.0 * (cell["progress_m"] / ref) if ok else math.nan
    cell["progress_pct_se"] = 100.0 * (cell["progress_m_se"] / ref) if ok else math.nan
    return cell


def check_goals(cell: Mapping[str, Any], expert: Mapping[str, Any]) -> dict[str, bool]:
    """The goals of one cell against the expert's cell in the same condition:
    {"collision", "offroad", "progress", "pass"} (a NaN value fails its goal)."""

    def le(a: Any, b: Any, margin: float) -> bool:
        ok = a is not None and b is not None and math.isfinite(a) and math.isfinite(b)
        return ok and a <= b + margin + _EPS

    pct = cell.get("progress_pct")
    if pct is None:  # a hand-made cell: from the metres
        pct = add_progress_pct({"progress_m_se": 0.0, **cell}, expert["progress_m"])["progress_pct"]
    goals = {
        "collision": le(
            cell["collision_rate"], expert["collision_rate"], GOALS["collision_margin"]
        ),
        "offroad": le(cell["offroad_rate"], expert["offroad_rate"], GOALS["offroad_margin"]),
        "progress": pct is not None and math.isfinite(pct) and pct >= GOALS["progress_pct"] - _EPS,
    }
    goals["pass"] = all(goals.values())
    return goals


def paired_stats(
    rows: Sequence[Mapping[str, Any]],
    base_rows: Sequence[Mapping[str, Any]],
    expert_progress_m: float,
    where: str = "cell",
) -> dict[str, Any]:
    """`rows` against `base_rows` seed by seed -> {<paired key>: [mean diff, SE], ...,
    "episodes": n, "verdict": "better" | "worse" | "mixed" | "no difference"}
    (PAIRED_METRICS; diff = rows - base). Both must hold the same seeds (SuiteError naming
    `where` otherwise). A metric whose differences are all equal has SE 0: any nonzero
    difference then counts."""
    base = {int(r["seed"]): r for r in base_rows}
    seeds = [int(r["seed"]) for r in rows]
    if sorted(seeds) != sorted(base) or len(set(seeds)) != len(seeds):
        raise SuiteError(
            f"{where}: paired cells must drive the same seeds, got {len(seeds)} and "
            f"{len(base)} episodes with {len(set(seeds) ^ set(base))} seeds in only one"
        )
    ref = float(expert_progress_m)
    out: dict[str, Any] = {"episodes": len(seeds)}
    better = worse = False
    for row_key, key, kind, sign in PAIRED_METRICS:
        diffs = []
        for r in rows:
            a, b = r.get(row_key), base[int(r["seed"])].get(row_key)
            if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)):
                continue
            a, b = float(a), float(b)
            if kind == "rate":
                a, b = float(a > 0), float(b > 0)
            elif key == "progress_pct":
                if not (math.isfinite(ref) and ref > 0):
                    continue
                a, b = 100.0 * a / ref, 100.0 * b / ref
            diffs.append(a - b)
        d, se = mean_stats(diffs)
        out[key] = [d, se]
        if math.isfinite(d) and math.isfinite(se) and abs(d) > _EPS:
            if sign * d > PAIRED_Z * se:
                better = True
            elif -sign * d > PAIRED_Z * se:
                worse = True
    verdicts = {(True, False): "better", (False, True): "worse", (True, True): "mixed"}
    out["verdict"] = verdicts.get((better, worse), "no difference")
    return out


def _resolve_compare(compare: str | None, specs: Sequence[str], keys: Sequence[str]) -> str | None:
    """--compare POLICY -> its result-dir key: a spec as given or its dir name."""
    if compare is None:
        return None
    for spec, key in zip(specs, keys):
        if compare in (spec, key) or _dirname(compare) == key:
            return key
    raise SuiteError(
        f"--compare {compare!r} is not one of the suite's policies: {', '.join(keys)} "
        "(give it with --model or --baselines)"
    )


# ------------------------------------------------------------------------------ running


def suite_policies(policies: Sequence[str]) -> list[str]:
    """The policy specs to run: as given (duplicates dropped) plus the expert when absent."""
    out: list[str] = []
    for p in policies:
        p = str(p).strip()
        if p and p not in out:
            out.append(p)
    if not any(BUILTIN_POLICIES.get(p.lower()) == REFERENCE for p in out):
        out.append(REFERENCE)
    return out


def policy_kwargs_for(spec: str, policy_kwargs: Mapping[str, Any] | None) -> dict[str, Any]:
    """The kwargs a spec gets, as `motionlm eval` gives them: all of them for a checkpoint or
    export, the replan period for the expert-plan diagnostics, none for the other built-ins."""
    kw = dict(policy_kwargs or {})
    kind = policy_kind(spec)
    if kind in MODEL_KINDS:
        return kw
    if kind in PLAN_DIAGNOSTICS and "replan_every_s" in kw:
        return {"replan_every_s": kw["replan_every_s"]}
    return {}


def check_eval_suite(suite: Suite) -> None:
    """SuiteError unless every condition has a fixed config (see the module docstring)."""
    for c in suite.conditions:
        if c.sample:
            raise SuiteError(
                f"suite {suite.name!r} ({suite.source or 'in memory'}): condition {c.name!r} "
                f"samples config keys ({', '.join(sorted(c.sample))}); an evaluation suite must "
                "not sample (every policy drives the same fixed config): move the keys to "
                "env_config, or make one condition per value"
            )


def _norm(obj: Any) -> Any:
    """A value as it reads back from metrics.json (tuples -> lists, NaN -> null)."""
    return json.loads(json.dumps(_jsonable(obj)))


def _cell_config(
    cond: Condition, spec: str, kwargs: dict, seed: int, episodes: int, fingerprint: dict
) -> dict:
    return {
        "policy_spec": spec,
        "policy_kwargs": kwargs,
        **fingerprint,
        "env": cond.env,
        "env_overrides": cond.overrides(),
        "mix": cond.mix,
        "seed": int(seed),
        "seeds": [int(seed) + i for i in range(int(episodes))],
    }


def _existing(cell_dir: Path, want: dict, overwrite: bool) -> list[dict] | None:
    """The episode rows of a finished cell with config `want`; None: run it. A finished cell
    with another config raises SuiteError naming its metrics.json (unless `overwrite`)."""
    mpath = cell_dir / "metrics.json"
    if not mpath.is_file():
        return None
    try:
        m = json.loads(mpath.read_text())
        cfg = m["config"]
        legacy = [k for k in _FINGERPRINT_KEYS if k not in cfg]
        have = {k: cfg.get(k) for k in _SAME_KEYS if k not in legacy}
        have["seeds"] = m.get("seeds")
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as e:
        if overwrite:
            return None
        raise SuiteError(
            f"{mpath}: not a closed-loop metrics.json ({e}); re-run it with overwrite=True "
            "(--overwrite)"
        ) from e
    want = _norm(want)
    unrecorded = [k for k in legacy if want.get(k) is not None]
    if unrecorded:
        log.warning(
            "%s: written before %s were recorded; compared by its policy spec %r only",
            mpath,
            " and ".join(unrecorded),
            want["policy_spec"],
        )
    want = {k: v for k, v in want.items() if k not in legacy}
    if have != want:
        if overwrite:
            log.info("%s: another configuration, re-running (overwrite)", mpath)
            return None
        diff = [k for k in want if have.get(k) != want[k]]
        raise SuiteError(
            f"{mpath}: holds another evaluation ({', '.join(diff)} differ: "
            f"{', '.join(f'{k}={have.get(k)!r} vs {want[k]!r}' for k in diff[:2])}); use another "
            "--out, delete the cell, or re-run it with overwrite=True (--overwrite)"
        )
    epath = cell_dir / "episodes.jsonl"
    try:
        rows = [json.loads(x) for x in epath.read_text().splitlines() if x.strip()]
    except (OSError, json.JSONDecodeError):
        rows = []
    if [r.get("seed") for r in rows] != want["seeds"]:
        log.info("%s: incomplete cell (episodes.jsonl missing or short), re-running", cell_dir)
        return None
    return rows


def evaluate_suite(
    policies: Sequence[str],
    suite: Suite,
    out_dir: str | Path,
    episodes: int | None = None,
    seed: int | None = None,
    workers: int = 1,
    envs_per_worker: int = 1,
    policy_kwargs: Mapping[str, Any] | None = None,
    progress: bool = True,
    backend: str = "local",
    address: str | None = None,
    overwrite: bool = False,
    cell_reports: bool = False,
    compare: str | None = None,
) -> dict[str, Any]:
    """Every policy (plus the expert) on every condition of `suite` -> the suite.json dict.

    Cells go to OUT/<condition>/<policy dir>/ (the spec's last path part, as
    `evaluate_with_baselines` names baseline dirs); seeds `seed` (default suite.seed) and up,
    `episodes` (default suite.episodes) per cell. `policy_kwargs` go to checkpoint / export
    specs (the replan period also to expert-plan / expert-tokens), as `motionlm eval` does.
    `cell_reports`: also write each cell's report.md and plots (about 5 s of plotting a cell).
    `compare`: a policy (spec or dir name) every other policy but the expert is paired with,
    episode by episode (`paired_stats`; suite.json "paired", a table in suite.md).
    Writes OUT/suite.json, suite.md and suite.png.
    """
    check_eval_suite(suite)
    n = int(suite.episodes if episodes is None else episodes)
    first = int(suite.seed if seed is None else seed)
    if n < 1:
        raise SuiteError(f"--episodes must be >= 1, got {n}")
    if first < 0:
        raise SuiteError(f"--seed must be >= 0, got {first}")
    specs = suite_policies(policies)
    kwargs = {s: policy_kwargs_for(s, policy_kwargs) for s in specs}  # bad specs fail here
    prints = {s: policy_fingerprint(s, **kwargs[s]) for s in specs}  # bad kwargs fail here
    keys = [_dirname(s) for s in specs]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        clash = [s for s, k in zip(specs, keys) if k == dup[0]]
        raise SuiteError(f"policies {clash} would share the result dir {dup[0]!r}: rename one")
    ref_key = next(k for s, k in zip(specs, keys) if BUILTIN_POLICIES.get(s.lower()) == REFERENCE)
    base_key = _resolve_compare(compare, specs, keys)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # Every finished cell is checked before anything runs: a clash is an error up front, not
    # after an hour of other cells.
    plan = [
        (cond, spec, key, out / cond.name / key)
        for cond in suite.conditions
        for spec, key in zip(specs, keys)
    ]
    found = [
        _existing(d, _cell_config(c, s, kwargs[s], first, n, prints[s]), overwrite)
        for c, s, _, d in plan
    ]
    todo = sum(rows is None for rows in found)
    log.info(
        "suite %s: %d cells, %d to run, %d reused", suite.name, len(plan), todo, len(plan) - todo
    )
    cells: dict[str, dict[str, dict[str, Any]]] = {c.name: {} for c in suite.conditions}
    names: dict[str, str] = {}
    cell_rows: dict[str, dict[str, list[dict]]] = {c.name: {} for c in suite.conditions}
    ran = 0
    for (cond, spec, key, cell_dir), rows in zip(plan, found):
        reused = rows is not None
        if rows is None:
            ran += 1
            log.info("suite %s: %s / %s (run %d of %d)", suite.name, cond.name, key, ran, todo)
            evaluate(
                spec,
                n,
                seed=first,
                env=cond.env,
                env_overrides=cond.overrides(),
                workers=workers,
                out_dir=cell_dir,
                policy_kwargs=kwargs[spec],
                report=cell_reports,
                progress=progress,
                mix=cond.mix,
                backend=backend,
                address=address,
                envs_per_worker=envs_per_worker,
            )
            text = (cell_dir / "episodes.jsonl").read_text()
            rows = [json.loads(x) for x in text.splitlines() if x.strip()]
        names.setdefault(key, str(rows[0].get("policy", key)) if rows else key)
        cell = cell_stats(rows)
        cell["dir"] = cell_dir.relative_to(out).as_posix()
        cell["reused"] = reused
        cells[cond.name][key] = cell
        cell_rows[cond.name][key] = rows
    for cond in suite.conditions:
        ref = cells[cond.name][ref_key]
        for cell in cells[cond.name].values():
            add_progress_pct(cell, ref["progress_m"])
    goals = {
        c: {k: check_goals(cell, cells[c][ref_key]) for k, cell in row.items()}
        for c, row in cells.items()
    }
    passed = {k: sum(goals[c][k]["pass"] for c in goals) for k in keys}
    result: dict[str, Any] = {
        "suite": suite.to_dict(),
        "source": suite.source,
        "episodes": n,
        "seed": first,
        "seeds": [first + i for i in range(n)],
        "reference": ref_key,
        "policies": {
            k: {"spec": s, "name": names.get(k, k), "policy_kwargs": kwargs[s]}
            for s, k in zip(specs, keys)
        },
        "cells": cells,
        "goals": {
            "rules": dict(GOALS),
            "cells": goals,
            "passed": passed,
            "conditions": len(suite.conditions),
        },
        "wall_s": time.perf_counter() - t0,
    }
    if base_key is not None:
        result["paired"] = {
            "against": base_key,
            "z": PAIRED_Z,
            "cells": {
                c: {
                    k: paired_stats(
                        cell_rows[c][k],
                        cell_rows[c][base_key],
                        cells[c][ref_key]["progress_m"],
                        f"{c}: {k} against {base_key}",
                    )
                    for k in keys
                    if k not in (ref_key, base_key)
                }
                for c in cells
            },
        }
    save_json(_jsonable(result), out / "suite.json")
    atomic_write_text(out / "suite.md", suite_markdown(result) + "\n")
    plot_suite(result, out / "suite.png")
    log.info("suite %s: wrote %s/suite.json, suite.md, suite.png", suite.name, out)
    return result


# ------------------------------------------------------------------------------ reporting


def _pm(value: Any, se: Any, digits: int) -> str:
    if value is None or not math.isfinite(value):
        return "n/a"
    if se is None or not math.isfinite(se):
        return f"{value:.{digits}f}"
    return f"{value:.{digits}f} ± {se:.{digits}f}"


def suite_table(result: Mapping[str, Any]) -> str:
    """The markdown table of a suite.json dict: one row per condition x policy."""
    ref = result["reference"]
    lines = [
        "| condition | policy | collision ↓ | off-road ↓ | progress (m) ↑ | progress (% expert) ↑ "
        "| hard brakes ↓ | jerk (m/s³) ↓ | goals |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for cond, row in result["cells"].items():
        for key, c in row.items():
            g = result["goals"]["cells"][cond][key]
            if key == ref:
                goal = "reference"
            elif g["pass"]:
                goal = "pass"
            else:
                goal = "fail: " + ", ".join(
                    k for k in ("collision", "offroad", "progress") if not g[k]
                )
            cells = [
                _pm(c["collision_rate"], c["collision_rate_se"], 3),
                _pm(c["offroad_rate"], c["offroad_rate_se"], 3),
                _pm(c["progress_m"], c["progress_m_se"], 1),
                _pm(c["progress_pct"], c["progress_pct_se"], 1),
                _pm(c["hard_brake_rate"], c["hard_brake_rate_se"], 3),
                _pm(c["mean_abs_jerk"], c["mean_abs_jerk_se"], 2),
            ]
            lines.append(f"| {cond} | `{key}` | " + " | ".join(cells) + f" | {goal} |")
    return "\n".join(lines)


def suite_markdown(result: Mapping[str, Any]) -> str:
    """suite.md: a heading, the table, and what the ± and the goals mean."""
    s = result["suite"]["suite"]
    seeds = result["seeds"]
    rules = result["goals"]["rules"]
    passed = result["goals"]["passed"]
    nc = result["goals"]["conditions"]
    others = [k for k in result["policies"] if k != result["reference"]]
    md = [
        f"# Condition suite `{s['name']}`",
        "",
        f"{nc} conditions, {result['episodes']} episodes each, seeds {seeds[0]}..{seeds[-1]}"
        + (f" ({s['description']})" if s.get("description") else "")
        + ".",
        "",
        suite_table(result),
        "",
        "± is one standard error over episodes (rates: sqrt(p(1-p)/n); means: sample std / "
        "sqrt(n)). Goals, against the expert in the same condition: collision rate at most "
        f"{rules['collision_margin']:g} above the expert's, off-road rate at most the expert's"
        + (f" + {rules['offroad_margin']:g}" if rules["offroad_margin"] else "")
        + f", progress at least {rules['progress_pct']:g} % of the expert's.",
    ]
    if others:
        md.append(
            "Conditions passed: " + ", ".join(f"`{k}` {passed[k]}/{nc}" for k in others) + "."
        )
    if result.get("paired"):
        md += ["", paired_table(result)]
    return "\n".join(md)


def paired_table(result: Mapping[str, Any]) -> str:
    """The paired comparison of a suite.json dict (its "paired" entry) as markdown."""
    pr = result["paired"]
    base, z = pr["against"], pr["z"]
    lines = [
        f"Paired against `{base}`, seed by seed: mean difference ± one SE of the per-seed "
        f"differences; a verdict needs a difference beyond {z:g} SE.",
        "",
        "| condition | policy | Δ collision | Δ off-road | Δ progress (points of the expert's) "
        "| verdict |",
        "|---|---|---|---|---|---|",
    ]
    for cond, row in pr["cells"].items():
        for key, p in row.items():
            c, o, g = p["collision"], p["offroad"], p["progress_pct"]
            lines.append(
                f"| {cond} | `{key}` | {_pm(c[0], c[1], 3)} | {_pm(o[0], o[1], 3)} "
                f"| {_pm(g[0], g[1], 1)} | {p['verdict']} |"
            )
    return "\n".join(lines)


def plot_suite(result: Mapping[str, Any], path: str | Path) -> Path:
    """suite.png: panels collision, off-road, progress (% of the expert) and jerk; in each, a
    group of bars per condition, one colour per policy, one-SE error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = list(result["cells"])
    keys = list(result["policies"])
    panels = (
        ("collision_rate", "collision rate ↓"),
        ("offroad_rate", "off-road rate ↓"),
        ("progress_pct", "progress (% of expert) ↑"),
        ("mean_abs_jerk", "mean abs jerk (m/s³) ↓"),
    )
    palette = plt.get_cmap("tab10")
    width = 0.8 / max(len(keys), 1)
    fig, axes = plt.subplots(len(panels), 1, figsize=(max(8.0, 1.1 * len(conds) + 3), 11.0))

    def num(v: Any) -> float:
        return float(v) if isinstance(v, int | float) and math.isfinite(v) else math.nan

    for ax, (metric, title) in zip(axes, panels):
        for i, key in enumerate(keys):
            xs = np.arange(len(conds)) + (i - (len(keys) - 1) / 2) * width
            vals = np.array([num(result["cells"][c][key].get(metric)) for c in conds])
            errs = np.array([num(result["cells"][c][key].get(f"{metric}_se")) for c in conds])
            ax.bar(
                xs,
                np.nan_to_num(vals),
                width,
                yerr=np.nan_to_num(errs),
                capsize=2,
                color=palette(i % 10),
                label=key,
            )
        if metric == "progress_pct":
            ax.axhline(result["goals"]["rules"]["progress_pct"], color="k", lw=0.8, ls="--")
        ax.set_xticks(np.arange(len(conds)), conds, fontsize=8)
        ax.set_title(title, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
        if metric.endswith("_rate"):
            ax.set_ylim(0.0, 1.15)  # room for a p = 0.5 bar's error bar
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=min(len(keys), 6), fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.97))  # the legend above the panels, not over a bar
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
