"""Print the closed-loop results table from `motionlm eval` output directories.

    python -m experiments.table runs/eval100                 # every sub-directory, sorted
    python -m experiments.table runs/eval100 expert ft dagger  # these rows, in this order

Each row is one directory holding `metrics.json` (as `motionlm eval --out DIR` writes it);
progress is also shown as a share of the `expert` row's when there is one.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

COLUMNS = (
    ("episodes", "episodes", "{:d}"),
    ("collision_rate", "collision", "{:.2f}"),
    ("offroad_rate", "off-road", "{:.2f}"),
    ("failure_rate", "failure", "{:.2f}"),
    ("progress_m", "progress (m)", "{:.0f}"),
    ("hard_brake_rate", "hard-brake rate", "{:.2f}"),
    ("mean_abs_jerk", "mean abs jerk", "{:.2f}"),
    ("mean_speed", "mean speed", "{:.1f}"),
)


def rows(root: Path, names: list[str]) -> list[tuple[str, dict]]:
    """(name, metrics) of each named sub-directory (all with metrics.json when none named)."""
    if not names:
        names = sorted(p.parent.name for p in root.glob("*/metrics.json"))
    out = []
    for name in names:
        f = root / name / "metrics.json"
        if not f.is_file():
            raise SystemExit(f"{f}: missing (run `motionlm eval ... --out {f.parent}` first)")
        out.append((name, json.loads(f.read_text())))
    return out


def table(found: list[tuple[str, dict]]) -> str:
    """A markdown table, one row per evaluation."""
    expert = dict(found).get("expert", {}).get("progress_m")
    head = "| policy | " + " | ".join(title for _, title, _ in COLUMNS) + " |"
    lines = [head, "|---" * (len(COLUMNS) + 1) + "|"]
    for name, m in found:
        cells = []
        for key, _, fmt in COLUMNS:
            v = m.get(key)
            cell = "-" if v is None else fmt.format(v)
            if key == "progress_m" and v is not None and expert:
                cell += f" ({100.0 * v / expert:.0f} %)"
            cells.append(cell)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__)
        return 2
    print(table(rows(Path(argv[0]), argv[1:])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
