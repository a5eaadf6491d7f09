"""Print the README's closed-loop table from the evaluation directories of scripts/experiments.sh.

python scripts/results_table.py runs/v3/eval100
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

# (row name, eval sub-directory, DAgger round dir or training run dir for the wall time)
ROWS = [
    ("expert", "expert", None),
    ("constant velocity", "constant-velocity", None),
    ("pretrained only", "pretrained", "runs/v3/pre"),
    ("fine-tuned (BC)", "finetuned", "runs/v3/ft"),
    ("DAgger round 0 (beta 0.5)", "dagger-r0", "runs/v3/dagger/rounds/000"),
    ("DAgger round 1 (beta 0.33)", "dagger-r1", "runs/v3/dagger/rounds/001"),
    ("DAgger round 2 (beta 0.17)", "dagger-r2", "runs/v3/dagger/rounds/002"),
    ("HG-DAgger round 0", "hg-r0", "runs/v3/hg/rounds/000"),
    ("HG-DAgger round 1", "hg-r1", "runs/v3/hg/rounds/001"),
    ("HG-DAgger round 2", "hg-r2", "runs/v3/hg/rounds/002"),
    ("CAT-K (from pretrained)", "catk", "runs/v3/catk"),
    # Session 3 (see the README): BC with windows from the first second + encoder lr 1.0,
    # the same plus data/dense300, HG-DAgger from v4 BC continuing vs retraining each round.
    ("BC v4 (first-second windows, encoder lr 1.0)", "finetuned-v4", "runs/ft_v4"),
    ("BC v4 + dense300 data", "finetuned-d1", "runs/ft_d1"),
    ("HG-DAgger v4 round 0", "hg-v4-r0", "runs/hg_v4/rounds/000"),
    ("HG-DAgger v4 round 1 (from previous)", "hg-v4-r1", "runs/hg_v4/rounds/001"),
    ("HG-DAgger v4 round 2 (from previous)", "hg-v4-r2", "runs/hg_v4/rounds/002"),
    ("HG-DAgger v4 round 1 (retrain from init)", "hg-v5-r1", "runs/hg_v5/rounds/001"),
    ("HG-DAgger v4 round 2 (retrain from init)", "hg-v5-r2", "runs/hg_v5/rounds/002"),
    # Session 4: other plan choices for the same checkpoints, BC with early-token loss weights,
    # HG-DAgger with greedy rollouts.
    ("BC v4, greedy tokens", "finetuned-v4-greedy", "runs/ft_v4"),
    ("BC v4, checked modes (planner)", "finetuned-v4-checked", "runs/ft_v4"),
    ("HG-DAgger v4 round 0, greedy tokens", "hg-v4-r0-greedy", "runs/hg_v4/rounds/000"),
    ("HG-DAgger v4 round 0, checked modes (planner)", "hg-v4-r0-checked", "runs/hg_v4/rounds/000"),
    ("BC, loss half-life 1 s", "finetuned-sw1", "runs/ft_sw1"),
    ("BC, loss half-life 1 s, greedy tokens", "finetuned-sw1-greedy", "runs/ft_sw1"),
    ("HG-DAgger greedy rollouts round 0, greedy", "hg-g1-r0-greedy", "runs/hg_g1/rounds/000"),
    ("HG-DAgger greedy rollouts round 1, greedy", "hg-g1-r1-greedy", "runs/hg_g1/rounds/001"),
    ("BC v5 (map kinds fixed)", "finetuned-v5", "runs/ft_v5"),
    ("BC v5, greedy tokens", "finetuned-v5-greedy", "runs/ft_v5"),
    ("BC v5, training seed 1", "finetuned-v5s1", "runs/ft_v5s1"),
    ("BC v5, training seed 2", "finetuned-v5s2", "runs/ft_v5s2"),
    ("BC v5 + dense scenes, seed 0", "finetuned-v5d0", "runs/ft_v5d0"),
    ("BC v5 + dense scenes, seed 1", "finetuned-v5d1", "runs/ft_v5d1"),
    ("HG-DAgger v5 round 0", "hg-v6-r0", "runs/hg_v6/rounds/000"),
    ("HG-DAgger v5 round 0, greedy tokens", "hg-v6-r0-greedy", "runs/hg_v6/rounds/000"),
    ("HG-DAgger v4 round 0, training seed 1", "hg-v4s1-r0", "runs/hg_v4s1/rounds/000"),
    ("HG-DAgger v4 round 0, training seed 2", "hg-v4s2-r0", "runs/hg_v4s2/rounds/000"),
    ("HG-DAgger v4 round 0, seed 2, greedy", "hg-v4s2-r0-greedy", "runs/hg_v4s2/rounds/000"),
    (
        "HG-DAgger v4 round 0, training seed 1, greedy",
        "hg-v4s1-r0-greedy",
        "runs/hg_v4s1/rounds/000",
    ),
    # Session 6: the pipeline's ceiling, the int8 export in the loop, DAgger at 40 episodes.
    ("expert plans, followed (diagnostic)", "expert-plan", None),
    ("expert plans through the tokenizer (diagnostic)", "expert-tokens", None),
    ("BC v5, ONNX export, 5-token plans", "finetuned-v5-onnx-5tok", "runs/ft_v5"),
    ("BC v5, int8 export, 5-token plans", "finetuned-v5-int8-5tok", "runs/ft_v5"),
    ("DAgger v6 round 0 (40 episodes, beta 0.5)", "dagger-v6-r0", "runs/dg_v6/rounds/000"),
    ("DAgger v6 round 1", "dagger-v6-r1", "runs/dg_v6/rounds/001"),
    ("DAgger v6 round 2", "dagger-v6-r2", "runs/dg_v6/rounds/002"),
    ("DAgger v6 round 3 (--rounds 4, label fix)", "dagger-v6-r3", "runs/dg_v6/rounds/003"),
    ("HG-DAgger v7 round 0 (40 episodes, TTC 4 s)", "hg-v7-r0", "runs/hg_v7/rounds/000"),
    ("HG-DAgger v7 round 1", "hg-v7-r1", "runs/hg_v7/rounds/001"),
    ("HG-DAgger v7 round 2", "hg-v7-r2", "runs/hg_v7/rounds/002"),
    ("DAgger v6 round 0 labels, label windows fixed", "dagger-v6-r0-fixed", "runs/dg_v6fix"),
    ("DAgger v6 rounds 0-2 labels, fixed, from BC", "dagger-v6-aggregate-fixed", "runs/dg_v6agg"),
    # Session 7: DAgger with the label-window fix from round 0; the v5 recipe trained longer.
    ("DAgger v8 round 0 (v6 recipe, label fix)", "dagger-v8-r0", "runs/dg_v8/rounds/000"),
    ("DAgger v8 round 1", "dagger-v8-r1", "runs/dg_v8/rounds/001"),
    ("DAgger v8 round 2", "dagger-v8-r2", "runs/dg_v8/rounds/002"),
    ("BC v5L (4000 + 2400 steps)", "finetuned-v5L", "runs/ft_v5L"),
    ("BC v5 (retrained), plans start at the current velocity", "finetuned-v5-vstart", "runs/ft_v5"),
    ("BC v5 (retrained), 5-token plans", "finetuned-v5-5tok", "runs/ft_v5"),
    ("BC v5 (retrained), 3-token plans", "finetuned-v5-3tok", "runs/ft_v5"),
    ("DAgger v9 round 0 (from BC v5L)", "dagger-v9-r0", "runs/dg_v9/rounds/000"),
    ("DAgger v9 round 1", "dagger-v9-r1", "runs/dg_v9/rounds/001"),
    ("DAgger v9 round 2", "dagger-v9-r2", "runs/dg_v9/rounds/002"),
    ("BC v7 (tokens from the current velocity)", "finetuned-v7", "runs/ft_v7"),
    ("BC v7, training seed 1", "finetuned-v7s1", "runs/ft_v7s1"),
    ("BC v7, 5-token plans", "finetuned-v7-5tok", "runs/ft_v7"),
    ("BC v7, int8 export, 5-token plans", "finetuned-v7-int8-5tok", "runs/ft_v7"),
    ("DAgger v10 round 0 (from BC v7)", "dagger-v10-r0", "runs/dg_v10/rounds/000"),
    ("DAgger v10 round 1", "dagger-v10-r1", "runs/dg_v10/rounds/001"),
    ("DAgger v10 round 2", "dagger-v10-r2", "runs/dg_v10/rounds/002"),
    # Session 8
    ("BC v7, int8 decoder-only export, 5-token plans", "finetuned-v7-int8dec-5tok", "runs/ft_v7"),
    ("BC v7, top-p 0.7", "finetuned-v7-topp07", "runs/ft_v7"),
    ("BC v7, top-p 0.5 (the eval default since session 8)", "finetuned-v7-topp05", "runs/ft_v7"),
    ("BC v7, top-p 0.3", "finetuned-v7-topp03", "runs/ft_v7"),
    ("BC v7, top-p 0.15", "finetuned-v7-topp015", "runs/ft_v7"),
    ("BC v7, greedy", "finetuned-v7-greedy", "runs/ft_v7"),
    ("BC v7 training seed 1, top-p 0.5", "finetuned-v7s1-topp05", "runs/ft_v7s1"),
    ("BC v7 training seed 1, top-p 0.3", "finetuned-v7s1-topp03", "runs/ft_v7s1"),
    ("BC v5, top-p 0.5", "finetuned-v5-topp05", "runs/ft_v5"),
    ("BC v5, top-p 0.3", "finetuned-v5-topp03", "runs/ft_v5"),
    ("pretrained v7 only", "pretrained-v7", "runs/pre_v7"),
    ("pretrained v7 only, top-p 0.5", "pretrained-v7-topp05", "runs/pre_v7"),
    ("DAgger v10 round 1, top-p 0.5", "dagger-v10-r1-topp05", "runs/dg_v10/rounds/001"),
    ("DAgger v10 round 1, top-p 0.3", "dagger-v10-r1-topp03", "runs/dg_v10/rounds/001"),
    ("DAgger v10 round 0, top-p 0.5", "dagger-v10-r0-topp05", "runs/dg_v10/rounds/000"),
    (
        "DAgger v11 round 0 (rollouts at top-p 0.5), top-p 0.5",
        "dagger-v11-r0",
        "runs/dg_v11/rounds/000",
    ),
    ("DAgger v11 round 1, top-p 0.5", "dagger-v11-r1", "runs/dg_v11/rounds/001"),
    (
        "DAgger v10 round 1, checked modes (planner)",
        "dagger-v10-r1-checked",
        "runs/dg_v10/rounds/001",
    ),
    (
        "DAgger v10 round 1, checked modes (planner), top-p 0.5",
        "dagger-v10-r1-checked-topp05",
        "runs/dg_v10/rounds/001",
    ),
    ("DAgger v10 rounds 1 + 2, weights averaged", "dagger-v10-soup-r12", None),
    (
        "DAgger v10, training seed 1, round 1 (beta 0.25)",
        "dagger-v10s1-r1",
        "runs/dg_v10s1/rounds/001",
    ),
    (
        "DAgger v10, training seed 1, round 1, top-p 0.5",
        "dagger-v10s1-r1-topp05",
        "runs/dg_v10s1/rounds/001",
    ),
    # Session 9 (top-p 0.5, the default)
    ("BC on data/highway500 + stock-traffic scenes", "finetuned-v12-topp05", None),
    ("BC on stock-traffic scenes only", "finetuned-v12s-topp05", None),
    ("BC v7 + constant-velocity labels", "cv-labels-v12", "runs/dg_cv12/rounds/000"),
    (
        "BC v7 + constant-velocity labels, share 0.5",
        "cv-labels-v12-share05",
        "runs/dg_cv12/rounds/000+",
    ),
    (
        "BC v7 + constant-velocity labels, checked (planner)",
        "cv-labels-v12-checked",
        "runs/dg_cv12/rounds/000+",
    ),
    (
        "BC v7 + constant-velocity + DAgger v10 r0-1 labels",
        "agg-cv12-v10",
        "runs/dg_cv12/rounds/000+runs/dg_v10/rounds/000+runs/dg_v10/rounds/001",
    ),
    (
        "BC v7 + constant-velocity + its own rollouts' labels",
        "agg-cv12-l1",
        "runs/dg_cv12/rounds/000+runs/dg_cv12_l1/rounds/000",
    ),
    (
        "BC v7 + constant-velocity + own + DAgger v10 labels",
        "agg-cv12-l1-v10",
        "runs/dg_cv12/rounds/000+runs/dg_cv12_l1/rounds/000+runs/dg_v10/rounds/000+runs/dg_v10/rounds/001",
    ),
    ("BC v7 + perturbed-expert labels", "pe-labels-v12", "runs/dg_pe12/rounds/000"),
    (
        "BC v7 + perturbed-expert labels, top-p 0.3",
        "pe-labels-v12-topp03",
        "runs/dg_pe12/rounds/000",
    ),
    (
        "BC v7 + labels of a constant-velocity / expert mixture (beta 0.5)",
        "cvmix-labels-v12",
        "runs/dg_cvmix12/rounds/000",
    ),
    (
        "BC v7 + constant-velocity labels, ego history dropout 0.5",
        "cv-labels-v12-hd05",
        "runs/dg_cv12/rounds/000+",
    ),
    (
        "BC v7 + constant-velocity labels, 2000 steps",
        "cv-labels-v12-long",
        "runs/dg_cv12/rounds/000+",
    ),
    # session 10: explicit lead features (v13), + lane features (v14), from scratch
    ("pretrained v13 (lead features)", "pretrained-v13-topp05", None),
    ("BC v13 (lead features)", "finetuned-v13-topp05", None),
    ("BC v13, fine-tuning seed 1", "finetuned-v13s1-topp05", None),
    ("pretrained v14 (lead + lane features)", "pretrained-v14-topp05", None),
    ("BC v14 (lead + lane features)", "finetuned-v14-topp05", None),
    ("BC v14 + trajectory perturbation (ego_perturb=0.3)", "finetuned-v15-topp05", None),
    ("BC v14 + trajectory perturbation (ego_perturb=0.6)", "finetuned-v16-topp05", None),
    ("DAgger v14 round 0 (beta 0)", "dagger-v14-r0-topp05", "runs/dg_v14/rounds/000"),
]


def _rounds_upto(round_dir: Path) -> list[dict]:
    out = []
    for r in sorted(round_dir.parent.iterdir()):
        done = r / "DONE"
        if done.exists() and r.name <= round_dir.name:
            out.append(json.loads(done.read_text()))
    return out


def labels_used(run: str | None) -> str:
    """Expert labels used by a DAgger checkpoint: all rounds up to and including this one."""
    if run is not None and "+" in run:  # a retrain on the labels of exactly these rounds
        # ("A+B", or "A+" for one round retrained; wall time "-")
        dirs = [Path(r) for r in run.split("+") if r]
        return str(sum(int(json.loads((d / "DONE").read_text())["labels"]) for d in dirs))
    if run is None or "/rounds/" not in run:
        return "0"
    return str(sum(int(d.get("labels", 0)) for d in _rounds_upto(Path(run))))


def train_minutes(run_dir: Path) -> float:
    """Training wall time of a run from its metrics.jsonl (log_every steps per record)."""
    recs = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x]
    train = [r for r in recs if r.get("kind") == "train" and r.get("steps_per_s")]
    steps = [r["step"] for r in train]
    gaps = [b - a for a, b in zip([0, *steps], steps)]
    return sum(g / r["steps_per_s"] for g, r in zip(gaps, train)) / 60.0


def wall_minutes(run: str | None) -> str:
    """Training / DAgger wall time behind a row's checkpoint (the rounds include rollouts,
    expert labels, fine-tuning and the per-round evaluation; the BC fine-tuning before them
    is not included)."""
    if run is None or "+" in run:
        return "-"
    p = Path(run)
    if "/rounds/" in run:
        return f"{sum(float(d.get('wall_s', 0.0)) for d in _rounds_upto(p)) / 60.0:.1f}"
    if (p / "metrics.jsonl").is_file():
        return f"{train_minutes(p):.1f}"
    return "-"


def failure_rate(eval_sub: Path, m: dict) -> str:
    """Share of episodes that crashed or left the road (metrics.json since session 7; older
    directories: from episodes.jsonl)."""
    if "failure_rate" in m:
        return f"{m['failure_rate']:.2f}"
    f = eval_sub / "episodes.jsonl"
    if not f.exists():
        return "-"
    rows = [json.loads(x) for x in f.read_text().splitlines() if x]
    return f"{sum(bool(r['collision'] or r['offroad']) for r in rows) / len(rows):.2f}"


def main(eval_dir: str) -> None:
    root = Path(eval_dir)
    print(
        "| policy | episodes | collision rate | off-road rate | failure rate | progress (m) "
        "| hard-brake rate | mean abs jerk | mean speed | expert labels used | wall time (min) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, sub, rounds in ROWS:
        f = root / sub / "metrics.json"
        if not f.exists():
            continue
        m = json.loads(f.read_text())
        print(
            f"| {name} | {m['episodes']} | {m['collision_rate']:.2f} | {m['offroad_rate']:.2f} | "
            f"{failure_rate(f.parent, m)} | {m['progress_m']:.0f} | {m['hard_brake_rate']:.2f} | "
            f"{m['mean_abs_jerk']:.2f} | {m['mean_speed']:.1f} | {labels_used(rounds)} | "
            f"{wall_minutes(rounds)} |"
        )


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "runs/v3/eval100")
