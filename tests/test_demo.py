"""The whole pipeline through the CLI at smoke-test sizes (`motionlm demo --quick`)."""

from __future__ import annotations

import json

import pytest

from motionlm.cli.demo import QUICK, run_demo


@pytest.mark.slow
def test_quick_demo_runs_every_stage(tmp_path):
    out = tmp_path / "demo"
    result = run_demo(out, QUICK)
    names = [r[0] for r in result["rows"]]
    assert names == [
        "expert",
        "constant-velocity",
        "pretrained",
        "finetuned (BC)",
        "finetuned (BC), profile speed control",
        "dagger",
        "dagger (exported, onnxruntime)",
    ]
    for _, metrics, _ in result["rows"]:
        assert metrics["episodes"] == QUICK.eval_episodes
        assert 0.0 <= metrics["collision_rate"] <= 1.0
        assert metrics["progress_m"] > 0
    # DAgger used expert labels; BC used none.
    labels = {r[0]: r[2] for r in result["rows"]}
    assert labels["dagger"] > 0 and labels["finetuned (BC)"] == 0
    # The same model under profile speed control: the acceleration is continuous across
    # replans, so its jerk is a fraction of the tracker's.
    jerk = {r[0]: r[1]["mean_abs_jerk"] for r in result["rows"]}
    assert jerk["finetuned (BC), profile speed control"] < 0.5 * jerk["finetuned (BC)"], jerk
    assert (out / "eval" / "finetuned.rrd").stat().st_size > 0
    assert json.loads((out / "export" / "export.json").read_text())
    assert set(result["times"]) == {
        "collect", "pretrain", "finetune", "dagger", "eval", "export", "real", "conditions"
    }  # fmt: skip
    # The real-log stage: the AV2 scenario in the log replay and as sim agents.
    rows = [json.loads(x) for x in (out / "real" / "replay" / "episodes.jsonl").open()]
    assert len(rows) == 1 and rows[0]["steps"] == 60 and rows[0]["scene"].startswith("0a1e6f0a")
    assert (out / "real" / "replay.rrd").stat().st_size > 0
    sim = json.loads((out / "real" / "sim" / "realism.json").read_text())
    assert sim["scenes"][0]["num_simulated"] == 25 and 0 < sim["mean"]["metametric"] < 1
    # The conditions stage: the smoke suite (3 conditions x the fine-tuned model, constant
    # velocity and the expert, progress as % of the expert's) and the DAgger probe.
    suite = json.loads((out / "conditions" / "suite" / "suite.json").read_text())
    assert suite["suite"]["suite"]["name"] == "smoke" and suite["seed"] == 920000
    assert suite["episodes"] == QUICK.suite_episodes == 1
    assert list(suite["cells"]) == ["highway-2-lanes", "merge", "roundabout"]
    assert set(suite["policies"]) == {"finetune", "constant-velocity", "expert"}
    for row in suite["cells"].values():
        assert set(row) == {"finetune", "constant-velocity", "expert"}
        assert row["expert"]["progress_pct"] == pytest.approx(100.0)
        assert row["expert"]["progress_m"] > 0
        assert all(c["episodes"] == 1 for c in row.values())
    probe = json.loads((out / "conditions" / "probe" / "probe.json").read_text())
    assert len(probe["rounds"]) == QUICK.dagger_rounds
    assert probe["rounds"][0]["groups"]["all"]["labels"]["labels"] == labels["dagger"]
    assert set(probe["rounds"][0]["models"]) == {"init", "round"}
    summary = (out / "summary.md").read_text()
    assert "## Condition suite `smoke`" in summary
    rows = summary.splitlines()
    for cond in suite["cells"]:
        assert any(r.startswith(f"| {cond} | expert |") and "| 100.0 |" in r for r in rows)
        assert any(r.startswith(f"| {cond} | finetuned (BC) |") for r in rows)
    assert str(out / "conditions" / "probe" / "probe.md") in summary
    assert "real log, sim agents" in summary
    assert "| dagger |" in summary
    assert "| policy | collision rate | off-road rate | failure rate |" in summary
    # One report with every policy beside the others: a table column and a bar colour each.
    assert result["report"] == str(out / "report.md")
    report = (out / "report.md").read_text()
    header = next(line for line in report.splitlines() if line.startswith("| metric |"))
    assert header == "| metric | " + " | ".join(f"`{n}`" for n in names) + " |"
    assert "![comparison](comparison.png)" in report
    assert (out / "comparison.png").stat().st_size > 0
