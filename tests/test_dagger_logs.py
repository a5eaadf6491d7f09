"""DAgger and HG-DAgger on real logs through the CLI: rollouts in the log replay, labels from
the replay expert (the logged continuation re-aligned to the visited state), fine-tuning on
the converted log + the labels, round evaluations in the replay, intervention scenarios that
replay on the same scene."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from motionlm.cli import main as cli_main
from tests.realdata_paths import AV2_DIR, WOMD_FILE
from tests.test_catk_logs import TINY

TRAIN = [
    "batch_size=4",
    "num_workers=0",
    "progress=false",
    "val_windows=8",
    "val_rollout_windows=1",
    "val_rollouts=2",
]


@pytest.mark.slow
def test_dagger_and_hg_dagger_on_replayed_logs(tmp_path):
    from motionlm.dataset import Dataset
    from motionlm.train.dagger.labels import load_labels

    src = tmp_path / "src"
    src.mkdir()
    for i in range(2):
        os.symlink(WOMD_FILE, src / f"part-{i}.tfrecord")
    shutil.copytree(AV2_DIR, tmp_path / "av2_src" / "s0")
    womd, av2, pre = tmp_path / "womd", tmp_path / "av2", tmp_path / "pre"
    assert cli_main(["data", "convert", "--format", "womd", str(src), "--out", str(womd)]) == 0
    argv = ["data", "convert", "--format", "av2", str(tmp_path / "av2_src"), "--out", str(av2)]
    assert cli_main(argv) == 0
    assert cli_main(["pretrain", "--data", str(womd), "--out", str(pre), *TINY, "max_steps=2"]) == 0

    # DAgger: round 0 is expert-driven (beta 1): every replan of both episodes is labelled.
    run = tmp_path / "dagger"
    base = ["dagger", "--init", str(pre), "--data", str(womd), "--env", "replay"]
    base += ["--replay-data", str(womd), "--replay-data", str(av2), "--rounds", "1"]
    tail = [
        "eval_episodes=2",
        "train_steps=2",
        "num_rollouts=2",
        f"train_overrides={json.dumps(TRAIN)}",
    ]
    assert cli_main([*base, "--episodes", "3", "--out", str(run), *tail]) == 0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["env"] == "replay" and cfg["env_overrides"]["data"] == [str(womd), str(av2)]
    rdir = run / "rounds" / "000"
    scenes = list(Dataset(rdir))
    # seed 200000 + i -> scene (200000 + i) mod 3 of [womd, womd#1, av2]: deterministic
    assert [s.env for s in scenes] == ["replay"] * 3
    assert sorted(s.tracks.num_steps for s in scenes) == [91, 91, 110]
    arrays, meta = load_labels(rdir / "labels.safetensors")
    # one label per 0.5 s replan of the 80 (WOMD) / 60 (AV2) driven steps
    per_scene = np.bincount(arrays["scene"], minlength=3)
    expected = [16 if s.tracks.num_steps == 91 else 12 for s in scenes]
    assert per_scene.tolist() == expected
    assert meta["horizon_steps"] == 40 and np.isfinite(arrays["xy"][arrays["valid"]]).all()
    # A label starts where the ego was at its step (the continuation is re-aligned to it).
    for j in range(len(arrays["t0"])):
        sc = scenes[int(arrays["scene"][j])]
        t = sc.current_step + int(arrays["t0"][j])
        first = arrays["xy"][j, 0]
        assert np.linalg.norm(first - sc.tracks.xy[sc.ego, t]) < 3.0
    rows = json.loads((run / "rounds.json").read_text())
    assert [r["round"] for r in rows] == ["init", 0]
    assert rows[1]["labels"] == sum(expected)
    ev = [json.loads(x) for x in (rdir / "eval" / "episodes.jsonl").open()]
    assert [r["scene"][:8] for r in ev] == ["637f20ca", "637f20ca"]  # scenes 0 and 1
    assert (rdir / "train" / "checkpoints" / "last").exists()

    # HG-DAgger: the learner drives; the TTC / discrepancy gates hand over to the replay
    # expert, and each intervention becomes a scenario that replays on its scene.
    hg = tmp_path / "hg"
    gate = ["--gate", "ttc,discrepancy", "gate.discrepancy_threshold=0.5"]
    assert cli_main([*base, "--episodes", "2", "--out", str(hg), *gate, *tail]) == 0
    hrow = json.loads((hg / "rounds.json").read_text())[1]
    ivs = [json.loads(x) for x in (hg / "rounds" / "000" / "interventions.jsonl").open()]
    assert hrow["interventions"] == len(ivs) > 0  # an untrained learner is far from the log
    assert all(iv["reason"] in ("ttc", "discrepancy") for iv in ivs)
    assert hrow["labels"] > 0
    scen = sorted((hg / "scenarios").glob("*.json"))
    assert scen
    sc0 = json.loads(scen[0].read_text())
    assert sc0["env"] == "replay"
    out = tmp_path / "sc"
    argv = ["eval", "--model", "logged", "--scenarios", str(hg / "scenarios"), "--out", str(out)]
    assert cli_main(argv) in (0, 1)  # judged (pass or fail), not an error
    res = json.loads((out / "scenarios.json").read_text())
    assert res["num_scenarios"] == len(scen)
    assert all(r["prefix_matches"] for r in res["results"])
