"""Real logs through the whole pipeline, by the CLI, at smoke-test sizes.

WOMD (the shared fixture, 8 copies by symlink) and AV2 (the repository's fixture, 4 copies)
are converted into two datasets and summarised; a tiny model is pre-trained and fine-tuned on
the WOMD one (the good-driving selector in its default "auto" mode picks centre agents by the
rules of `motionlm.selection`: the logs carry no driver quality), evaluated open loop on both
(WOMD-style metrics) and its sampled modes recorded in rerun. It shows that every stage runs
on real data and writes what it says, not the model's quality (a few steps of training).
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil

import pytest

from motionlm.cli import main as cli_main
from tests.fixtures import TINY_TRAIN
from tests.realdata_paths import AV2_DIR, WOMD_FILE

TINY = list(TINY_TRAIN)
HORIZONS = ("3", "5", "8")
METRICS = ("minADE", "minFDE", "miss_rate", "overlap_rate", "mAP", "soft_mAP")


def run_json(capsys, *argv: str) -> dict:
    capsys.readouterr()
    assert cli_main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def check_metric_rows(path, log_horizons: tuple[str, ...]) -> dict:
    """motion_metrics.json: the joint and per-agent groups have finite 3 / 5 / 8 s rows where
    the log reaches the horizon (`log_horizons`) and empty rows (count 0, no value) where it
    does not; a per-type group lists only the horizons its type is scored at; rates in [0, 1]."""
    m = json.loads(path.read_text())["metrics"]
    assert set(m) == {"joint", "marginal"}
    for decoding in m.values():
        assert decoding["per_agent_by_type"]
        groups = [
            (decoding["joint"], set(HORIZONS)),
            (decoding["per_agent"], set(HORIZONS)),
            *((g, set(g)) for g in decoding["per_agent_by_type"].values()),
        ]
        for g, keys in groups:
            assert set(g) == keys and keys <= set(HORIZONS)
            for h in sorted(keys):
                row = g[h]
                if h not in log_horizons:
                    assert row["count"] == 0 and all(row[k] is None for k in METRICS), (h, row)
                    continue
                assert row["count"] > 0, h
                assert all(math.isfinite(row[k]) for k in METRICS), (h, row)
                assert row["minFDE"] >= 0 and row["minADE"] >= 0
                for k in ("miss_rate", "overlap_rate", "logged_overlap_rate", "mAP", "soft_mAP"):
                    assert 0.0 <= row[k] <= 1.0, (h, k, row[k])
    return m


@pytest.mark.slow
def test_real_logs_convert_train_evaluate_and_visualise(tmp_path, capsys, caplog):
    caplog.set_level(logging.INFO)
    # Sources: WOMD's licence keeps its file out of the repository (symlinks), AV2 copies.
    womd_src, av2_src = tmp_path / "womd_src", tmp_path / "av2_src"
    womd_src.mkdir()
    for i in range(8):
        os.symlink(WOMD_FILE, womd_src / f"part-{i}.tfrecord")
    for i in range(4):
        shutil.copytree(AV2_DIR, av2_src / f"scenario-{i}")
    womd, av2 = tmp_path / "womd", tmp_path / "av2"
    assert cli_main(["data", "convert", "--format", "womd", str(womd_src), "--out", str(womd)]) == 0
    assert cli_main(["data", "convert", "--format", "av2", str(av2_src), "--out", str(av2)]) == 0

    # data info: the logs as converted, and what fine-tuning will select by rules.
    wi = run_json(capsys, "data", "info", str(womd))
    ai = run_json(capsys, "data", "info", str(av2))
    assert wi["scenes"] == 8 and wi["envs"] == {"womd": 8} and wi["agents"] == 8 * 83
    assert ai["scenes"] == 4 and ai["envs"] == {"av2": 4} and ai["agents"] == 4 * 58
    assert wi["drivers"] == {"logged": 664} and wi["roles"]["sdc"] == 8
    g = wi["good_driving"]
    assert g["mode"] == "auto" and g["scenes_rules"] == 8 and g["scenes_label"] == 0
    # 26 vehicles per WOMD scene pass every rule: 920 fine-tuning windows (115 per copy).
    assert (g["agents"], g["windows"]) == (208, 920)
    assert ai["good_driving"]["windows"] == 0  # AV2: one good agent per scene, too short

    # Pre-train, then fine-tune on the rule-selected centre agents.
    pre, ft = tmp_path / "pre", tmp_path / "ft"
    tiny = [*TINY, "batch_size=4"]  # key=value overrides come last, after the options
    assert cli_main(["pretrain", "--data", str(womd), "--out", str(pre), *tiny, "max_steps=3"]) == 0
    caplog.clear()
    argv = ["finetune", "--init", str(pre), "--data", str(womd), "--out", str(ft)]
    assert cli_main([*argv, *tiny, "max_steps=2"]) == 0
    assert f"{womd}: 920 windows (centre=good)" in caplog.messages
    cfg = json.loads((ft / "config.json").read_text())
    assert cfg["mode"] == "finetune" and cfg["good_driving"]["mode"] == "auto"
    assert (ft / "checkpoints" / "last").read_text().strip() == "000002"

    # Open-loop metrics at each scene's current step: WOMD logs 8 s after it, AV2 6 s.
    for data, horizons in ((womd, HORIZONS), (av2, ("3", "5"))):
        out = tmp_path / f"ol_{data.name}"
        argv = ["eval", "--model", str(ft), "--open-loop", "--data", str(data), "--out", str(out)]
        assert cli_main([*argv, "--max-windows", "8", "--rollouts", "6"]) == 0
        assert (out / "motion_metrics.md").is_file() and (out / "open_loop.json").is_file()
        m = check_metric_rows(out / "motion_metrics.json", horizons)
        assert m["joint"]["joint"]["3"]["count"] == (8 if data == womd else 4)
        md = (out / "motion_metrics.md").read_text()
        assert "| 3 s |" in md and "| 8 s |" in md and "### per_agent: car" in md

    # The sampled modes in rerun: one entity per joint mode, as the checkpoint samples them.
    from motionlm.checkpoint import load_pretrained
    from motionlm.dataset import Dataset
    from motionlm.eval.viz import scene_predictions
    from tests.test_viz import read_rows

    rrd = tmp_path / "womd0.rrd"
    assert (
        cli_main(
            ["viz", "--data", str(womd), "--scene", "0", "--model", str(ft), "--rrd", str(rrd)]
        )
        == 0
    )
    rows, static = read_rows(rrd)
    scene = Dataset(womd)[0]
    pred = scene_predictions(scene, load_pretrained(ft), seed=0)
    K = len(pred["prob"])
    assert int(pred["step"]) == scene.current_step == 10 and 1 <= K <= 6
    modes = sorted(p for p in rows if p.startswith("/world/sampled/"))
    assert modes == [f"/world/sampled/mode_{k}" for k in range(K)]
    assert all(rows[p] == 1 for p in modes)
    assert rows["/world/agents"] == scene.tracks.num_steps == 91
    assert static["/world/logged/futures"] and static["/world/map/road_edge"]
