"""`motionlm demo`: the whole pipeline end to end, through the same CLI a user types.

    motionlm demo --out runs/demo            # the default: about 15 min on a 2-core CPU
    motionlm demo --out runs/demo --quick    # a smoke run of every stage (CI; ~12 min here)
    motionlm demo --out runs/demo --from eval   # rerun from a stage, keeping earlier outputs

Stages (each is one `motionlm <command>` call, logged with its arguments):
collect -> data info -> pretrain -> finetune -> dagger -> eval (expert, constant velocity,
pretrained, fine-tuned, DAgger; a rerun recording) -> export (ONNX) -> eval of the exported
model -> real: the Argoverse 2 test scenario (tests/data/av2 of a source checkout) converted,
driven closed loop in the log replay by the DAgger model beside the `logged` and `idm`
baselines (a rerun recording), and as sim agents (every agent driven by the fine-tuned model,
realism against the log and constant velocity). A highway-trained model on one real scene:
this shows the commands, not quality -> conditions: the fine-tuned model beside constant
velocity and the expert on the built-in `smoke` condition suite (a 2-lane highway, the merge
road and the roundabout, 10 s each: `motionlm eval --suite smoke`), and the DAgger run probed
(`motionlm dagger-probe`: what its labels teach, where its rollouts went against the data,
how well each model fits the labels). Pre-training and fine-tuning run with the default recipe
(`motionlm pretrain` / `finetune` without recipe flags), at the preset's sizes.

It ends with a table per policy (collision, off-road and failure rate, progress, speed,
hard-brake rate, expert labels used) written to OUT/summary.md and printed, and one report
in which every policy stands beside the others, OUT/report.md with OUT/comparison.png
(`motionlm.eval.report.compare_report` over the evaluations in OUT/eval/), the paths of
the .rrd file and the export, the real-log results, and the condition suite's table
(collision, off-road, progress as % of the expert's, jerk per condition and policy; the full
table in OUT/conditions/suite/suite.md) with the probe's OUT/conditions/probe/probe.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from motionlm.cli import main as cli_main
from motionlm.config import atomic_write_text

log = logging.getLogger(__name__)

STAGES = ("collect", "pretrain", "finetune", "dagger", "eval", "export", "real", "conditions")
# The real-log scenario the `real` stage drives (in the repository, with its licence NOTICE).
AV2_FIXTURE = Path(__file__).resolve().parents[2] / "tests" / "data" / "av2"
# The condition suite the `conditions` stage drives (motionlm/sim/suites/smoke.toml).
DEMO_SUITE = "smoke"


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of each stage. `full` is the default; `quick` is a smoke test."""

    seed: int = 0
    scenes: int = 60
    scene_duration: float = 30.0
    workers: int = 2
    pretrain_steps: int = 800
    finetune_steps: int = 300
    batch_size: int = 32
    dagger_rounds: int = 1
    dagger_episodes: int = 4
    dagger_train_steps: int = 200
    eval_episodes: int = 6
    eval_duration: float = 40.0
    eval_seed: int = 100000
    rollouts: int = 16
    suite_episodes: int = 4  # episodes per condition of the `conditions` stage's suite


FULL = DemoConfig()
QUICK = DemoConfig(
    scenes=6,
    scene_duration=12.0,
    pretrain_steps=40,
    finetune_steps=20,
    batch_size=16,
    dagger_episodes=1,
    dagger_train_steps=10,
    eval_episodes=2,
    eval_duration=8.0,
    rollouts=4,
    suite_episodes=1,
)


def _cli(args: list[str]) -> None:
    """Run one `motionlm` command as a user would type it; a failed stage stops the demo."""
    print(f"\n$ motionlm {' '.join(args)}", flush=True)
    rc = cli_main(args)
    if rc != 0:
        raise RuntimeError(f"demo stage `motionlm {' '.join(args)}` failed with exit code {rc}")


def _metrics(path: Path) -> dict:
    return json.loads((path / "metrics.json").read_text())


def run_demo(out: Path, cfg: DemoConfig, start: str = "collect") -> dict:
    out.mkdir(parents=True, exist_ok=True)
    first = STAGES.index(start)
    do = {s: i >= first for i, s in enumerate(STAGES)}
    data, pre, ft, dag = out / "data", out / "pretrain", out / "finetune", out / "dagger"
    ev, export = out / "eval", out / "export"
    times: dict[str, float] = {}
    short = cfg.scene_duration < 20  # quick runs validate less often
    train_common = [
        f"batch_size={cfg.batch_size}",
        f"seed={cfg.seed}",
        "num_workers=1",
    ]
    if short:
        train_common += [
            "eval_every=0",
            "val_windows=32",
            "val_rollout_windows=4",
            "val_rollouts=4",
        ]
    env_cfg = ["--env-config", f"duration={cfg.eval_duration}"]

    def stage(name: str, fn) -> None:
        if not do[name]:
            return
        t = time.perf_counter()
        fn()
        times[name] = round(time.perf_counter() - t, 1)

    stage(
        "collect",
        lambda: (
            _cli(
                [
                    "collect",
                    "--env",
                    "highway",
                    "--scenes",
                    str(cfg.scenes),
                    "--out",
                    str(data),
                    "--workers",
                    str(cfg.workers),
                    "--seed",
                    str(cfg.seed),
                    "--duration",
                    str(cfg.scene_duration),
                    "--overwrite",
                ]
            ),
            _cli(["data", "info", str(data)]),
        ),
    )
    stage(
        "pretrain",
        lambda: _cli(
            [
                "pretrain",
                "--data",
                str(data),
                "--out",
                str(pre),
                f"max_steps={cfg.pretrain_steps}",
                *train_common,
            ]
        ),
    )
    stage(
        "finetune",
        lambda: _cli(
            [
                "finetune",
                "--init",
                str(pre),
                "--data",
                str(data),
                "--out",
                str(ft),
                f"max_steps={cfg.finetune_steps}",
                *train_common,
            ]
        ),
    )
    dagger_overrides = [
        f"train_steps={cfg.dagger_train_steps}",
        f"eval_episodes={min(cfg.eval_episodes, 4)}",
        f"num_rollouts={min(cfg.rollouts, 8)}",
        f"env_overrides={json.dumps({'duration': cfg.eval_duration})}",
        f"train_overrides={json.dumps(train_common)}",
    ]
    stage(
        "dagger",
        lambda: _cli(
            [
                "dagger",
                "--init",
                str(ft),
                "--data",
                str(data),
                "--rounds",
                str(cfg.dagger_rounds),
                "--episodes",
                str(cfg.dagger_episodes),
                "--out",
                str(dag),
                *dagger_overrides,
            ]
        ),
    )
    dagger_rows = json.loads((dag / "rounds.json").read_text())
    dagger_rows = dagger_rows["rounds"] if isinstance(dagger_rows, dict) else dagger_rows
    dagger_ckpt = dagger_rows[-1]["checkpoint"]
    labels_used = sum(int(r.get("labels", 0)) for r in dagger_rows)
    rrd = ev / "finetuned.rrd"
    policies = {
        "expert": "expert",
        "constant-velocity": "constant-velocity",
        "pretrained": str(pre),
        "finetuned (BC)": str(ft),
        "finetuned (BC), profile speed control": str(ft),
        "dagger": dagger_ckpt,
    }
    flags = {"finetuned (BC), profile speed control": ["--longitudinal", "profile"]}

    def run_evals() -> None:
        for name, spec in policies.items():
            extra = ["--rrd", str(rrd)] if name == "finetuned (BC)" else []
            extra += flags.get(name, [])
            _cli(
                [
                    "eval",
                    "--model",
                    spec,
                    "--episodes",
                    str(cfg.eval_episodes),
                    "--seed",
                    str(cfg.eval_seed),
                    "--out",
                    str(ev / EVAL_DIRS.get(name, _slug(name))),
                    "--workers",
                    str(cfg.workers),
                    "--rollouts",
                    str(cfg.rollouts),
                    *env_cfg,
                    *extra,
                ]
            )

    stage("eval", run_evals)

    def run_export() -> None:
        _cli(["export", "--model", dagger_ckpt, "--format", "onnx", "--out", str(export)])
        _cli(
            [
                "eval",
                "--model",
                str(export),
                "--episodes",
                str(cfg.eval_episodes),
                "--seed",
                str(cfg.eval_seed),
                "--out",
                str(ev / "exported"),
                "--workers",
                str(cfg.workers),
                "--rollouts",
                str(cfg.rollouts),
                *env_cfg,
            ]
        )

    stage("export", run_export)
    policies["dagger (exported, onnxruntime)"] = str(export)

    real = out / "real"
    real_rrd = real / "replay.rrd"

    def run_real() -> None:
        if not AV2_FIXTURE.is_dir():
            raise RuntimeError(
                f"demo stage real: the Argoverse 2 scenario {AV2_FIXTURE} is missing (it ships "
                "with a source checkout of motionlm); run the demo from one, or --from an "
                "earlier stage is not enough"
            )
        av2 = real / "av2"
        _cli(["data", "convert", "--format", "av2", str(AV2_FIXTURE), "--out", str(av2)])
        _cli(
            [
                "eval",
                "--env",
                "replay",
                "--data",
                str(av2),
                "--model",
                dagger_ckpt,
                "--episodes",
                "1",
                "--rollouts",
                str(cfg.rollouts),
                "--baselines",
                "logged,idm",
                "--rrd",
                str(real_rrd),
                "--out",
                str(real / "replay"),
            ]
        )
        _cli(
            [
                "eval",
                "--env",
                "replay",
                "--agents",
                "model",
                "--data",
                str(av2),
                "--model",
                str(ft),
                "--episodes",
                "1",
                "--rollouts",
                str(min(cfg.rollouts, 8)),
                "--baselines",
                "logged,constant-velocity",
                "--out",
                str(real / "sim"),
            ]
        )

    stage("real", run_real)

    conditions = out / "conditions"
    suite_dir, probe_dir = conditions / "suite", conditions / "probe"

    def run_conditions() -> None:
        # A suite reuses cells whose config matches, and a cell's config names the model by
        # its path: after `--from finetune` the same path holds another model, so the stage
        # starts from an empty directory rather than reading back stale cells.
        if suite_dir.exists():
            shutil.rmtree(suite_dir)
        _cli(
            [
                "eval",
                "--suite",
                DEMO_SUITE,
                "--model",
                str(ft),
                "--baselines",
                "constant-velocity",
                "--episodes",
                str(cfg.suite_episodes),
                "--out",
                str(suite_dir),
                "--workers",
                str(cfg.workers),
                "--rollouts",
                str(cfg.rollouts),
            ]
        )
        _cli(["dagger-probe", str(dag), "--data", str(data), "--out", str(probe_dir)])

    stage("conditions", run_conditions)

    rows, eval_dirs = [], {}
    for name in policies:
        d = ev / ("exported" if "exported" in name else EVAL_DIRS.get(name, _slug(name)))
        if not (d / "metrics.json").exists():
            continue
        m = _metrics(d)
        labels = labels_used if name.startswith("dagger") else 0
        rows.append((name, m, labels))
        eval_dirs[name] = d
    preset = "quick" if cfg == QUICK else "default"
    setting = (
        f"Closed loop, highway-v0, {cfg.eval_episodes} held-out seeds from {cfg.eval_seed}, "
        f"{cfg.eval_duration:.0f} s episodes. Reproduce: `motionlm demo --out {out}"
        + (" --quick" if cfg == QUICK else "")
        + "`."
    )
    report = None
    if eval_dirs:
        from motionlm.eval.report import compare_report

        notes = [
            f"DAgger used {labels_used} expert labels; the other policies none. Reproduce: "
            f"`motionlm demo --out {out}" + (" --quick" if cfg == QUICK else "") + "`."
        ]
        report = compare_report(
            eval_dirs, out, title=f"motionlm demo ({preset} preset)", notes=notes
        )
    lines = [
        f"# motionlm demo ({preset} preset)",
        "",
        setting,
        "",
        "| policy | collision rate | off-road rate | failure rate | progress (m) "
        "| mean speed (m/s) | hard-brake rate | expert labels used |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, m, labels in rows:
        lines.append(
            f"| {name} | {m['collision_rate']:.2f} | {m['offroad_rate']:.2f} | "
            f"{m['failure_rate']:.2f} | {m['progress_m']:.1f} | {m['mean_speed']:.1f} | "
            f"{m['hard_brake_rate']:.2f} | {labels} |"
        )
    lines += [
        "",
        "Failure: a collision or leaving the road.",
        "",
        f"- report, every policy side by side: {report} ({out / 'comparison.png'})"
        if report
        else "- report: none (no evaluation has run)",
        f"- rerun recording: {rrd} (open with `rerun {rrd}`)",
        f"- export: {export} (run with `motionlm.runtime.load_exported`)",
        f"- DAgger rounds: {dag / 'rounds.md'}",
        *_real_lines(real, real_rrd),
        *_probe_lines(probe_dir),
        f"- stage wall times (s): {json.dumps(times)}",
        *_suite_lines(suite_dir, {str(ft): "finetuned (BC)"}),
    ]
    text = "\n".join(lines) + "\n"
    atomic_write_text(out / "summary.md", text)
    print("\n" + text)
    return {
        "rows": rows,
        "times": times,
        "summary": str(out / "summary.md"),
        "report": str(report) if report else None,
    }


def _real_lines(real: Path, rrd: Path) -> list[str]:
    """The real-log stage's results for the summary (empty when it did not run)."""
    rep, sim = real / "replay" / "metrics.json", real / "sim" / "realism.json"
    if not (rep.exists() and sim.exists()):
        return []
    r = json.loads(rep.read_text())
    base = r.get("baselines", {})
    cells = [f"{n} {m['collision_rate']:.2f} / {m['offroad_rate']:.2f} / {m['progress_m']:.1f} m"
             for n, m in [("model", r), *base.items()]]  # fmt: skip
    meta = {"model": json.loads(sim.read_text())["mean"]["metametric"]}
    for b in ("logged", "constant-velocity"):
        p = real / "sim" / b / "realism.json"
        if p.exists():
            meta[b] = json.loads(p.read_text())["mean"]["metametric"]
    return [
        "- real log (AV2 scenario, log replay; collision / off-road / route progress): "
        + "; ".join(cells)
        + f" ({real / 'replay' / 'report.md'}, rerun {rrd})",
        "- real log, sim agents (realism meta-metric): "
        + ", ".join(f"{n} {v:.3f}" for n, v in meta.items())
        + f" ({real / 'sim' / 'realism.md'})",
    ]


def _suite_lines(suite_dir: Path, names: dict[str, str]) -> list[str]:
    """The condition suite's compact table for the summary (empty when the stage did not run):
    collision and off-road rate, progress as % of the expert's in the same condition, jerk.
    `names`: policy spec -> the name the summary's other tables give it (else the cell key)."""
    path = suite_dir / "suite.json"
    if not path.exists():
        return []
    res = json.loads(path.read_text())
    head = res["suite"]["suite"]

    def num(v: float | None, digits: int) -> str:
        return "n/a" if v is None else f"{v:.{digits}f}"

    lines = [
        "",
        f"## Condition suite `{head['name']}`",
        "",
        f"{len(res['cells'])} conditions, {res['episodes']} episode(s) each from seed "
        f"{res['seed']}; progress as % of the expert's in the same condition "
        f"(full table with standard errors and goals: {suite_dir / 'suite.md'}, plot "
        f"{suite_dir / 'suite.png'}).",
        "",
        "| condition | policy | collision rate | off-road rate | progress (% expert) "
        "| jerk (m/s³) |",
        "|---|---|---|---|---|---|",
    ]
    for cond, row in res["cells"].items():
        for key, c in row.items():
            name = names.get(res["policies"].get(key, {}).get("spec", ""), key)
            lines.append(
                f"| {cond} | {name} | {num(c['collision_rate'], 2)} | {num(c['offroad_rate'], 2)} "
                f"| {num(c['progress_pct'], 1)} | {num(c['mean_abs_jerk'], 2)} |"
            )
    return lines


def _probe_lines(probe_dir: Path) -> list[str]:
    """The DAgger probe's headline for the summary: per round the label count and kinds, and
    each model's ego NLL on the labels (empty when the stage did not run)."""
    path = probe_dir / "probe.json"
    if not path.exists():
        return []
    rep = json.loads(path.read_text())
    parts = []
    for r in rep["rounds"]:
        lab = r["groups"]["all"]["labels"]
        kinds = ", ".join(
            f"{k.replace('_', ' ')} {100 * lab[f'{k}_share']:.0f} %"
            for k in ("braking", "speeding", "lane_change", "cruise")
            if lab.get(f"{k}_share") is not None
        )
        nll = [
            f"{name} {m['groups']['all']['labelled']['nll']:.2f}"
            for name, m in r["models"].items()
            if m.get("groups") and m["groups"]["all"]["labelled"]["nll"] is not None
        ]
        parts.append(
            f"round {r['round']}: {lab['labels']} labels"
            + (f" ({kinds})" if kinds else "")
            + (f", ego NLL on them {' / '.join(nll)}" if nll else "")
        )
    return ["- DAgger probe: " + "; ".join(parts) + f" ({probe_dir / 'probe.md'})"]


EVAL_DIRS = {"finetuned (BC), profile speed control": "finetuned-profile"}  # else _slug


def _slug(name: str) -> str:
    return name.split(" ")[0].replace("(", "").replace(")", "")


def add_cli(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/demo", help="output directory")
    parser.add_argument("--quick", action="store_true", help="smoke-test sizes (about a minute)")
    parser.add_argument(
        "--from",
        dest="start",
        choices=STAGES,
        default="collect",
        help="start at this stage, reusing earlier outputs in --out",
    )


def run_cli(args: argparse.Namespace) -> int:
    run_demo(Path(args.out), QUICK if args.quick else FULL, start=args.start)
    return 0
