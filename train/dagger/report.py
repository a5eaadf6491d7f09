"""The DAgger round report: RUN/rounds.json, rounds.md and rounds.png, one row per round.

With a condition suite a row also holds "conditions" (condition -> its evaluation metrics,
CONDITION_KEYS) and rounds.md adds one table per condition, a line per round; the row's
headline metrics are then the mean over the conditions.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from motionlm.config import atomic_write_text, save_json

log = logging.getLogger(__name__)

_REPORT_KEYS = ("collision_rate", "progress_m", "hard_brake_rate", "offroad_rate", "mean_speed")
# Per-condition evaluation metrics of a suite run (motionlm.eval.closed_loop names).
CONDITION_KEYS = (*_REPORT_KEYS, "mean_abs_jerk")


def round_row(
    r: Any, ckpt: str | None, metrics: dict[str, Any], stats: dict[str, Any], wall: float
) -> dict[str, Any]:
    """One row of rounds.json: round ("init" or r), checkpoint, evaluation metrics, stats."""
    row: dict[str, Any] = {"round": r, "checkpoint": ckpt}
    row.update({k: metrics.get(k) for k in _REPORT_KEYS})
    if isinstance(metrics.get("conditions"), dict):
        row["conditions"] = {
            name: {k: m.get(k) for k in CONDITION_KEYS} for name, m in metrics["conditions"].items()
        }
    row.update(stats)
    row.setdefault("labels", 0)
    row.setdefault("interventions", 0)
    row["wall_s"] = round(wall, 2)
    return row


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def write_report(run: Path, rows: list[dict[str, Any]]) -> None:
    """RUN/rounds.json, rounds.md (the table) and rounds.png (collision, progress, labels)."""
    save_json(rows, run / "rounds.json")
    cols = [
        ("round", "round"),
        ("beta", "beta"),
        ("labels", "expert labels"),
        ("interventions", "interventions"),
        ("interventions_per_km", "interv./km"),
        ("collision_rate", "collision rate"),
        ("progress_m", "progress (m)"),
        ("hard_brake_rate", "hard brakes"),
        ("learner_crashes", "learner crashes (rollouts)"),
        ("ended_offroad", "ended off-road (rollouts)"),
        ("scenarios_added", "scenarios +"),
        ("label_time_s", "label s"),
        ("wall_s", "wall s"),
    ]
    lines = [
        f"# DAgger rounds: {run}",
        "",
        "| " + " | ".join(h for _, h in cols) + " |",
        "|" + "---|" * len(cols),
    ]
    lines += ["| " + " | ".join(_fmt(r.get(k)) for k, _ in cols) + " |" for r in rows]
    lines += condition_tables(rows)
    atomic_write_text(run / "rounds.md", "\n".join(lines) + "\n")
    try:
        _plot(run / "rounds.png", rows)
    except Exception as e:  # a plot must never fail a finished round
        log.warning("rounds.png not written: %s", e)


def condition_tables(rows: list[dict[str, Any]]) -> list[str]:
    """rounds.md lines of a suite run: one table per condition, one line per round (its
    evaluation in that condition, and the rollouts and labels it had); [] without a suite."""
    names: list[str] = []
    for r in rows:
        for name in r.get("conditions") or {}:
            if name not in names:
                names.append(name)
    if not names:
        return []
    cols = [
        ("collision_rate", "collision rate"),
        ("offroad_rate", "off-road rate"),
        ("progress_m", "progress (m)"),
        ("hard_brake_rate", "hard brakes"),
        ("mean_abs_jerk", "jerk (m/s^3)"),
    ]
    head = ["round", *(h for _, h in cols), "rollouts", "expert labels"]
    lines = ["", f"The table above averages the {len(names)} conditions; per condition:"]
    for name in names:
        lines += ["", f"## Condition {name}", "", "| " + " | ".join(head) + " |"]
        lines.append("|" + "---|" * len(head))
        for r in rows:
            m = (r.get("conditions") or {}).get(name)
            if m is None:
                continue
            cells = [_fmt(r.get("round")), *(_fmt(m.get(k)) for k, _ in cols)]
            cells.append(_fmt((r.get("condition_episodes") or {}).get(name)))
            cells.append(_fmt((r.get("condition_labels") or {}).get(name)))
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def _plot(path: Path, rows: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [str(r["round"]) for r in rows]
    x = np.arange(len(rows))
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    for ax, key, title in zip(
        axes,
        ("collision_rate", "progress_m", "labels"),
        ("collision rate (eval)", "progress (m, eval)", "expert labels used"),
    ):
        vals = [np.nan if r.get(key) is None else float(r[key]) for r in rows]
        ax.bar(x, vals, color="#4c72b0")
        ax.set_xticks(x, names)
        ax.set_xlabel("round")
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
