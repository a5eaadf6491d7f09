"""compare_report: separate evaluations side by side in one table and one grouped-bar PNG."""

from __future__ import annotations

import json
import os

import matplotlib.image
import pytest

from motionlm.eval.closed_loop import evaluate
from motionlm.eval.report import TABLE_ROWS, compare_report

TINY = {"vehicles_count": 5, "duration": 1}


@pytest.fixture(scope="module")
def eval_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("evals")
    dirs = {}
    for name in ("expert", "constant-velocity"):
        dirs[name] = root / name
        evaluate(name, episodes=1, seed=100000, env_overrides=TINY, out_dir=dirs[name])
    return dirs


def test_compare_report_puts_every_policy_side_by_side(eval_dirs, tmp_path):
    path = compare_report(eval_dirs, tmp_path / "cmp", title="demo", notes=["a note"])
    assert path == tmp_path / "cmp" / "report.md"
    text = path.read_text()
    assert text.startswith("# demo\n") and "a note" in text and "Not like for like" not in text
    header = next(line for line in text.splitlines() if line.startswith("| metric |"))
    assert header == "| metric | `expert` | `constant-velocity` |"
    for label in ("collision rate", "off-road rate", "failure rate", "progress"):
        row = next(line for line in text.splitlines() if line.startswith(f"| {label}"))
        assert row.count("|") == 4  # metric + two policies
    link = os.path.relpath(eval_dirs["expert"] / "report.md", tmp_path / "cmp")
    assert f"- `expert`: [{eval_dirs['expert']}]({link})" in text
    assert "![comparison](comparison.png)" in text
    img = matplotlib.image.imread(tmp_path / "cmp" / "comparison.png")
    assert img.shape[0] > 300 and img.shape[1] > 600


def test_compare_report_says_when_evaluations_differ(eval_dirs, tmp_path):
    other = tmp_path / "other"
    m = json.loads((eval_dirs["expert"] / "metrics.json").read_text())
    m["seeds"] = [7]
    m["config"]["env_overrides"] = {"duration": 3}
    other.mkdir()
    (other / "metrics.json").write_text(json.dumps(m))
    text = compare_report({**eval_dirs, "elsewhere": other}, tmp_path / "cmp").read_text()
    assert "different seeds" in text and "env overrides differ" in text


def test_compare_report_names_a_missing_evaluation(eval_dirs, tmp_path):
    with pytest.raises(ValueError, match=r"evaluation of 'nope'.*metrics\.json"):
        compare_report({**eval_dirs, "nope": tmp_path / "nope"}, tmp_path / "cmp")
    with pytest.raises(ValueError, match="no evaluation"):
        compare_report({}, tmp_path / "cmp")
    assert {r[0] for r in TABLE_ROWS} >= {"collision_rate", "offroad_rate", "failure_rate"}
