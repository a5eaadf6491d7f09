"""Print the README's closed-loop table from the evaluation directories of scripts/experiments.sh.

python scripts/results_table.py runs/eval30
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROWS = [
    ("expert", "expert", None),
    ("constant velocity", "constant-velocity", None),
    ("pretrained only", "pretrained", None),
    ("fine-tuned (BC)", "finetuned", None),
    ("DAgger round 0 (beta 1.0)", "dagger-r0", "runs/dagger500/rounds/000"),
    ("DAgger round 1 (beta 0.5)", "dagger-r1", "runs/dagger500/rounds/001"),
    ("HG-DAgger round 0", "hg-r0", "runs/hg500/rounds/000"),
    ("HG-DAgger round 1", "hg-r1", "runs/hg500/rounds/001"),
    ("CAT-K (from pretrained)", "catk", None),
]


def labels_used(round_dir: str | None) -> str:
    """Expert labels used by a DAgger checkpoint: all rounds up to and including this one."""
    if round_dir is None:
        return "0"
    rd = Path(round_dir)
    total = 0
    for r in sorted(rd.parent.iterdir()):
        done = r / "DONE"
        if done.exists() and r.name <= rd.name:
            total += int(json.loads(done.read_text()).get("labels", 0))
    return str(total)


def main(eval_dir: str) -> None:
    root = Path(eval_dir)
    print(
        "| policy | episodes | collision rate | off-road rate | progress (m) | hard-brake rate | mean abs jerk | expert labels used |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, sub, rounds in ROWS:
        f = root / sub / "metrics.json"
        if not f.exists():
            continue
        m = json.loads(f.read_text())
        print(
            f"| {name} | {m['episodes']} | {m['collision_rate']:.2f} | {m['offroad_rate']:.2f} | "
            f"{m['progress_m']:.0f} | {m['hard_brake_rate']:.2f} | {m['mean_abs_jerk']:.2f} | "
            f"{labels_used(rounds)} |"
        )


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "runs/eval30")
