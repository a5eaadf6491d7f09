"""Evaluation reports: a markdown metrics table against baselines, bar plots, a top-down view.

    write_report("runs/eval", {"model": summary, "expert": summary_e}, logs={"model": [log]})
    # -> runs/eval/report.md, runs/eval/metrics.png, runs/eval/topdown.png
    compare_report({"expert": "runs/eval-expert", "model": "runs/eval"}, "runs/compare")
    # -> runs/compare/report.md, runs/compare/comparison.png: separate evaluations side by side

`summary` dicts are `metrics.json` contents (`aggregate_metrics` keys plus config). The first
policy is the one under evaluation; the others are baselines. Plots use matplotlib's Agg
backend (no display needed). The top-down view flips y for display (the world frame has y
down, like highway-env's screen), so the picture matches highway-env's own rendering.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from motionlm.config import atomic_write_text
from motionlm.eval.metrics import METRICS, EpisodeLog
from motionlm.eval.viz import box_corners, y_down
from motionlm.scene import DRIVER_LABELS, MAP_KINDS

log = logging.getLogger(__name__)

# (key in metrics.json, label, unit, better) — the table's rows, in order.
TABLE_ROWS: tuple[tuple[str, str, str, str], ...] = (
    ("collision_rate", "collision rate", "", "lower"),
    ("offroad_rate", "off-road rate", "", "lower"),
    ("failure_rate", "failure rate (collision or off-road)", "", "lower"),
    ("progress_m", "progress", "m", "higher"),
    ("mean_speed", "mean speed", "m/s", "higher"),
    ("hard_brake_rate", "hard-brake rate (< -4 m/s^2)", "", "lower"),
    ("mean_abs_jerk", "mean abs jerk", "m/s^3", "lower"),
    ("kinematic_infeasibility_rate", "kinematic infeasibility rate", "", "lower"),
    ("ttc_violation_rate", "TTC < 1.5 s rate", "", "lower"),
    ("policy_ms_per_replan", "policy time per replan", "ms", "lower"),
)
DRIVER_FACE = {
    "expert": "#4f7fd9",
    "idm": "#a0a0a0",
    "aggressive": "#f09a2a",
    "defensive": "#2fb3a6",
    "noisy": "#9a5ccc",
    "reckless": "#dd4444",
    "learner": "#2fbf55",
}
EGO_FACE = "#22dd66"
CHOSEN_COLOR = "#00e5ff"


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 100 else f"{v:.1f}"
    return str(v)


def metrics_table(summaries: dict[str, dict[str, Any]]) -> str:
    """Markdown table: one row per metric, one column per policy (the first is evaluated)."""
    names = list(summaries)
    lines = [
        "| metric | " + " | ".join(f"`{n}`" for n in names) + " |",
        "|---|" + "---|" * len(names),
        "| episodes | " + " | ".join(_fmt(summaries[n].get("episodes")) for n in names) + " |",
    ]
    known = {r[0] for r in TABLE_ROWS}
    extra = [
        (s.key, s.key.replace("_", " "), "", "")
        for s in METRICS.values()
        if s.key not in known and any(s.key in summaries[n] for n in names)
    ]
    for key, label, unit, better in (*TABLE_ROWS, *extra):
        if not any(key in summaries[n] for n in names):
            continue
        head = f"{label} ({unit})" if unit else label
        if better:
            head += f" {'↓' if better == 'lower' else '↑'}"
        lines.append(f"| {head} | " + " | ".join(_fmt(summaries[n].get(key)) for n in names) + " |")
    return "\n".join(lines)


def plot_metrics(summaries: dict[str, dict[str, Any]], path: str | Path) -> Path:
    """One bar chart per metric (panels), one bar per policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in TABLE_ROWS if any(r[0] in s for s in summaries.values())]
    names = list(summaries)
    cols = 3
    nrows = max(1, math.ceil(len(rows) / cols))
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 2.8 * nrows), squeeze=False)
    palette = plt.get_cmap("tab10")
    for ax, (key, label, unit, better) in zip(axes.flat, rows):
        vals = [float(summaries[n].get(key, math.nan) or 0.0) for n in names]
        vals = [0.0 if math.isnan(v) else v for v in vals]
        ax.bar(range(len(names)), vals, color=[palette(i % 10) for i in range(len(names))])
        ax.set_xticks(range(len(names)), names, rotation=20, ha="right", fontsize=8)
        ax.set_title(
            f"{label}{f' ({unit})' if unit else ''} {'↓' if better == 'lower' else '↑'}", fontsize=9
        )
        ax.grid(axis="y", alpha=0.3)
        top = max(vals) if vals and max(vals) > 0 else 1.0
        ax.set_ylim(0.0, 1.15 * top)  # metrics are non-negative; all-zero panels read 0..1
        for i, v in enumerate(vals):
            ax.text(i, v, _fmt(v), ha="center", va="bottom", fontsize=7)
    for ax in list(axes.flat)[len(rows) :]:
        ax.axis("off")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _pick_plan(log_: EpisodeLog) -> dict | None:
    """The replan whose sampled futures spread the most (the most telling picture)."""
    best, best_spread = None, -1.0
    for p in log_.plans:
        fut = p.get("futures")
        if fut is None or len(fut) == 0:
            continue
        end = np.asarray(fut)[:, -1]
        spread = float(np.ptp(end[:, 1]) + 0.2 * np.ptp(end[:, 0]))
        if spread > best_spread:
            best, best_spread = p, spread
    return best


def plot_topdown(
    logs: list[EpisodeLog],
    path: str | Path,
    max_episodes: int = 3,
    behind: float = 40.0,
    ahead: float = 130.0,
) -> Path:
    """Top-down panels (one per episode): lanes, boxes, ego history, futures by probability."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PolyCollection

    logs = list(logs)[:max_episodes]
    if not logs:
        raise ValueError("plot_topdown: no episodes to draw")
    from matplotlib.colors import LinearSegmentedColormap

    # Light blue (unlikely) -> amber -> red (likely): readable on the dark asphalt.
    cmap = LinearSegmentedColormap.from_list("prob", ["#7fb2ff", "#ffd000", "#ff3b1f"])
    fig, axes = plt.subplots(len(logs), 1, figsize=(14, 2.0 * len(logs) + 0.8), squeeze=False)
    seen_labels: dict[str, str] = {}
    mappable = None
    for ax, lg in zip(axes[:, 0], logs):
        sc, tr, e = lg.scene, lg.scene.tracks, lg.scene.ego
        plan = _pick_plan(lg)
        t = int(plan["step"]) if plan is not None else int(np.flatnonzero(tr.valid[e])[-1]) // 2
        t = min(t, tr.num_steps - 1)
        ex, ey = tr.xy[e, t]
        h0 = float(tr.heading[e, t])
        ax.set_facecolor("#2b2b2b")
        road = sc.road
        for m in range(road.num_polylines):
            pts = road.points[m][road.valid[m]]
            if len(pts) < 2:
                continue
            kind = MAP_KINDS[road.kind[m]]
            style = {
                "centre": dict(color="#5a5a5a", lw=0.6, ls=(0, (2, 4))),
                "boundary_solid": dict(color="white", lw=1.6, ls="-"),
                "boundary_striped": dict(color="#dddddd", lw=1.0, ls=(0, (6, 6))),
                "road_edge": dict(color="white", lw=1.6, ls="-"),
            }.get(kind, dict(color="#8a8a8a", lw=0.8, ls=":"))  # real maps' other kinds
            ax.plot(pts[:, 0], -pts[:, 1], zorder=1, **style)
        # Ego history (fading) up to t.
        lo = max(0, t - 60)
        hist = tr.xy[e, lo : t + 1][tr.valid[e, lo : t + 1]]
        if len(hist) >= 2:
            segs = np.stack([hist[:-1], hist[1:]], 1) * [1, -1]
            alpha = np.linspace(0.15, 1.0, len(segs))
            cols = np.zeros((len(segs), 4))
            cols[:] = matplotlib.colors.to_rgba(EGO_FACE)
            cols[:, 3] = alpha
            ax.add_collection(LineCollection(segs, colors=cols, linewidths=2.5, zorder=3))
        # Sampled futures coloured by their mode's probability, likely ones on top.
        if plan is not None:
            from motionlm.eval.viz import _rollout_prob

            fut = np.asarray(plan["futures"], np.float64)
            p = _rollout_prob(plan, len(fut))
            order = np.argsort(p, kind="stable")
            start = np.broadcast_to(tr.xy[e, t], (len(fut), 1, 2))
            lines = np.concatenate([start, fut], 1)[order] * [1, -1]
            norm = matplotlib.colors.Normalize(0.0, max(float(p.max()), 1e-6))
            lc = LineCollection(lines, cmap=cmap, norm=norm, linewidths=1.4, alpha=0.85, zorder=4)
            lc.set_array(p[order])
            ax.add_collection(lc)
            mappable = lc
            chosen = plan.get("chosen")
            if chosen is not None and len(chosen):
                c = np.concatenate([tr.xy[e, t][None], np.asarray(chosen)]) * [1, -1]
                ax.plot(
                    c[:, 0],
                    c[:, 1],
                    color=CHOSEN_COLOR,
                    lw=2.4,
                    ls="--",
                    zorder=5,
                    label="chosen plan",
                )
        # Vehicles at t.
        here = np.flatnonzero(tr.valid[:, t])
        corners = box_corners(tr.xy[here, t], tr.heading[here, t], tr.length[here], tr.width[here])
        labels = ["ego" if a == e else DRIVER_LABELS[tr.driver[a]] for a in here]
        faces = [EGO_FACE if lb == "ego" else DRIVER_FACE.get(lb, "#a0a0a0") for lb in labels]
        seen_labels.update(zip(labels, faces))
        edges = ["#ff2222" if tr.crashed[a, t] else "black" for a in here]
        ax.add_collection(
            PolyCollection(
                corners[:, :4] * [1, -1],
                facecolors=faces,
                edgecolors=edges,
                linewidths=0.8,
                zorder=6,
            )
        )
        reach = ahead
        if plan is not None:
            reach = min(max(ahead, float(np.asarray(plan["futures"])[..., 0].max() - ex) + 10), 170)
        ax.set_xlim(ex - behind * math.cos(h0) - 10, ex + reach)
        ys = road.points[..., 1][road.valid]
        near = ys[np.abs(road.points[..., 0][road.valid] - ex) < ahead] if ys.size else ys
        if near.size:
            ax.set_ylim(-(near.max() + 3), -(near.min() - 3))
        else:
            ax.set_ylim(-(ey + 12), -(ey - 12))
        if not y_down(sc):  # a real log (y up), any heading: a square view around the ego
            ax.set_xlim(ex - 60.0, ex + 60.0)
            ax.set_ylim(-(ey - 40.0), -(ey + 40.0))  # inverted: world y up on screen
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
        # Display y is -world y (the world frame has y down); label ticks in world metres.
        ax.yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{-v + 0.0:g}"))
        ax.set_ylabel("y (m)", fontsize=7)
        ax.set_title(
            f"{lg.policy or 'policy'} · {sc.env} seed {lg.seed} · t = {t * sc.dt:.1f} s", fontsize=9
        )
    axes[-1, 0].set_xlabel("x (m)")
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=c, edgecolor="black", label=lb) for lb, c in seen_labels.items()]
    if any(lg.plans for lg in logs):
        handles.append(
            matplotlib.lines.Line2D(
                [], [], color=CHOSEN_COLOR, lw=2.4, ls="--", label="chosen plan"
            )
        )
    fig.legend(
        handles=handles,
        loc="lower center",
        ncol=len(handles),
        fontsize=8,
        frameon=False,
        bbox_to_anchor=(0.5, -0.02),
    )
    if mappable is not None:
        cb = fig.colorbar(mappable, ax=axes[:, 0].tolist(), fraction=0.02, pad=0.01)
        cb.set_label("mode probability", fontsize=8)
    path = Path(path)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def write_report(
    out_dir: str | Path,
    summaries: dict[str, dict[str, Any]],
    logs: dict[str, list[EpisodeLog]] | None = None,
    title: str = "Closed-loop evaluation",
) -> Path:
    """DIR/report.md (+ metrics.png, topdown.png). Returns the report path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not summaries:
        raise ValueError("write_report: no policy summaries")
    main = next(iter(summaries))
    cfg = summaries[main].get("config", {})
    seeds = summaries[main].get("seeds", [])
    md = [f"# {title}", ""]
    md.append(
        f"Policy `{main}` on `{cfg.get('env', '?')}`, {summaries[main].get('episodes', 0)} episodes, "
        f"seeds {seeds[0] if seeds else '?'}..{seeds[-1] if seeds else '?'}"
        + (f", env overrides `{cfg.get('env_overrides')}`" if cfg.get("env_overrides") else "")
        + "."
    )
    if len(summaries) > 1:
        md.append(f"Baselines: {', '.join(f'`{n}`' for n in list(summaries)[1:])}.")
    md += ["", metrics_table(summaries), ""]
    md.append(
        "Rates are fractions of episodes; definitions in `motionlm/eval/metrics.py` "
        "(ego only; kinematics before the first crash)."
    )
    plot_metrics(summaries, out / "metrics.png")
    md += ["", "![metrics](metrics.png)", ""]
    drawn = []
    for name, lgs in (logs or {}).items():
        if lgs:
            drawn.append(name)
            fname = "topdown.png" if len(drawn) == 1 else f"topdown_{_safe(name)}.png"
            plot_topdown(lgs, out / fname)
            md += [
                f"Top-down (`{name}`): futures coloured by mode probability, "
                "the chosen plan dashed, ego history in green.",
                "",
                f"![topdown]({fname})",
                "",
            ]
    path = out / "report.md"
    atomic_write_text(path, "\n".join(md) + "\n")
    log.info("wrote %s", path)
    return path


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


# ------------------------------------------------------------------ several evaluations side by side


def load_summaries(eval_dirs: Mapping[str, str | Path]) -> dict[str, dict[str, Any]]:
    """{name: DIR/metrics.json} for `motionlm eval` output directories, in the given order."""
    from motionlm.config import read_json_object

    if not eval_dirs:
        raise ValueError("compare_report: no evaluation directories")
    return {
        name: read_json_object(Path(d) / "metrics.json", f"evaluation of {name!r}")
        for name, d in eval_dirs.items()
    }


def _comparable(summaries: dict[str, dict[str, Any]]) -> list[str]:
    """Notes on what differs between the evaluations (env, its overrides, traffic, seeds)."""
    notes = []
    for key, what in (("env", "env"), ("env_overrides", "env overrides"), ("mix", "traffic")):
        seen = {n: s.get("config", {}).get(key) for n, s in summaries.items()}
        if len({json.dumps(v, sort_keys=True) for v in seen.values()}) > 1:
            notes.append(f"{what} differ: " + ", ".join(f"`{n}` {v}" for n, v in seen.items()))
    seeds = {n: tuple(s.get("seeds", [])) for n, s in summaries.items()}
    if len(set(seeds.values())) > 1:
        notes.append("the policies were evaluated on different seeds")
    return notes


def plot_comparison(summaries: dict[str, dict[str, Any]], path: str | Path) -> Path:
    """One PNG: grouped bars, one group per metric and one bar (one colour) per policy. The
    rates share a 0..1 panel; metrics with units (progress, speed, jerk, time) get a panel
    each, so one metric's scale does not flatten the others."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(summaries)
    rows = [r for r in TABLE_ROWS if any(r[0] in s for s in summaries.values())]
    rates = [r for r in rows if r[0].endswith("_rate")]
    others = [r for r in rows if not r[0].endswith("_rate")]
    palette = plt.get_cmap("tab10")
    colors = [palette(i % 10) for i in range(len(names))]

    def value(name: str, key: str) -> float:
        v = summaries[name].get(key)
        return float(v) if isinstance(v, int | float) and math.isfinite(v) else math.nan

    def bars(ax: Any, group: list[tuple[str, str, str, str]]) -> None:
        width = 0.8 / max(len(names), 1)
        for i, name in enumerate(names):
            xs = [g + (i - (len(names) - 1) / 2) * width for g in range(len(group))]
            vals = [value(name, key) for key, *_ in group]
            ax.bar(xs, [0.0 if math.isnan(v) else v for v in vals], width, color=colors[i])
            for x, v in zip(xs, vals):
                ax.text(
                    x,
                    0.0 if math.isnan(v) else v,
                    _fmt(v),
                    ha="center",
                    va="bottom",
                    fontsize=6,
                    rotation=90 if len(names) > 3 else 0,
                )
        labels = [
            f"{label}{f' ({unit})' if unit else ''} {'↓' if better == 'lower' else '↑'}"
            for _, label, unit, better in group
        ]
        ax.set_xticks(range(len(group)), labels, fontsize=8)
        ax.grid(axis="y", alpha=0.3)
        top = max(
            [value(n, k) for n in names for k, *_ in group if not math.isnan(value(n, k))] or [0]
        )
        ax.set_ylim(0.0, 1.3 * top if top > 0 else 1.0)

    ncols = max(len(others), 1)
    fig = plt.figure(figsize=(14.0, 8.0))
    grid = fig.add_gridspec(2, ncols, height_ratios=[1.2, 1.0])
    if rates:
        ax = fig.add_subplot(grid[0, :])
        bars(ax, rates)
        ax.set_ylim(0.0, 1.25)
        ax.set_title("rates (share of episodes)", fontsize=9)
        plt.setp(ax.get_xticklabels(), rotation=10, ha="right")
    for j, row in enumerate(others):
        ax = fig.add_subplot(grid[1, j])
        bars(ax, [row])
    fig.legend(
        handles=[matplotlib.patches.Patch(color=c, label=n) for n, c in zip(names, colors)],
        loc="upper center",
        ncol=min(len(names), 6),
        fontsize=8,
        frameon=False,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def compare_report(
    eval_dirs: Mapping[str, str | Path],
    out_dir: str | Path,
    title: str = "Policies compared",
    notes: Sequence[str] = (),
) -> Path:
    """OUT/report.md and OUT/comparison.png: the evaluations in `eval_dirs` ({policy name:
    `motionlm eval` output directory}) side by side, one table column and one bar colour per
    policy, in the given order. `notes`: extra markdown lines under the title. Returns the
    report path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summaries = load_summaries(eval_dirs)
    first = next(iter(summaries.values()))
    cfg = first.get("config", {})
    seeds = first.get("seeds", [])
    md = [f"# {title}", ""]
    md.append(
        f"{len(summaries)} policies on `{cfg.get('env', '?')}`, {first.get('episodes', 0)} "
        f"episodes each, seeds {seeds[0] if seeds else '?'}..{seeds[-1] if seeds else '?'}"
        + (f", env overrides `{cfg.get('env_overrides')}`" if cfg.get("env_overrides") else "")
        + "."
    )
    md += [*(f"**Not like for like:** {n}." for n in _comparable(summaries)), *notes]
    md += ["", metrics_table(summaries), ""]
    md.append(
        "Rates are fractions of episodes; definitions in `motionlm/eval/metrics.py` "
        "(ego only; kinematics before the first crash)."
    )
    plot_comparison(summaries, out / "comparison.png")
    md += ["", "![comparison](comparison.png)", "", "Each evaluation's own report:", ""]
    for name, d in eval_dirs.items():
        md.append(f"- `{name}`: [{d}]({os.path.relpath(Path(d) / 'report.md', out)})")
    path = out / "report.md"
    atomic_write_text(path, "\n".join(md) + "\n")
    log.info("wrote %s", path)
    return path
