"""motionlm collect: byte-identical output for any worker count, other envs, CLI errors."""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from motionlm.cli.collect import add_cli, run_cli
from motionlm.dataset import Dataset
from motionlm.scene import DRIVER_LABELS
from motionlm.sim import EnvConfigError
from motionlm.train.collect import CollectConfig, collect, collect_scene

TINY = {"vehicles_count": 8}


def _digests(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_output_identical_for_1_and_2_workers(tmp_path: Path) -> None:
    base = dict(env="highway", scenes=4, seed=11, duration=3.0, env_config=TINY, shard_size=3)
    a = collect(CollectConfig(out=str(tmp_path / "w1"), workers=1, **base))
    b = collect(CollectConfig(out=str(tmp_path / "w2"), workers=2, **base))
    da, db = _digests(a), _digests(b)
    assert set(da) == {
        "meta/info.json",
        "meta/index.safetensors",
        "shards/000000.safetensors",
        "shards/000001.safetensors",
    }
    assert da == db
    ds = Dataset(a)
    assert len(ds) == 4
    assert list(ds.index.seed) == [11, 12, 13, 14]
    assert list(ds.index.num_steps) == [31] * 4  # reset + 30 steps of 0.1 s
    assert list(ds.index.num_agents) == [9] * 4
    saved = ds.info["extra"]["collect"]
    assert saved["env"] == "highway-v0" and saved["duration"] == 3.0 and "workers" not in saved
    assert saved["mix"]["expert"] == pytest.approx(0.3)
    sc = ds[2]
    assert sc.scene_id == "highway-00000013" and sc.dt == pytest.approx(0.1)
    assert DRIVER_LABELS[sc.tracks.driver[sc.ego]] == "expert"
    # the same scene simulated directly matches what was stored
    direct = collect_scene(CollectConfig(out="-", **base), 2)
    np.testing.assert_array_equal(direct.tracks.xy, sc.tracks.xy)


@pytest.mark.parametrize("env", ["merge", "roundabout"])
def test_merge_and_roundabout_collect(tmp_path: Path, env: str) -> None:
    root = collect(CollectConfig(out=str(tmp_path / env), env=env, scenes=2, duration=2.0))
    ds = Dataset(root)
    assert ds.info["envs"] == {f"{env}-v0": 2}
    sc = ds[1]
    assert sc.tracks.num_steps == 21 and sc.tracks.num_agents >= 4
    ego_path = np.linalg.norm(np.diff(sc.tracks.xy[sc.ego], axis=0), axis=1).sum()
    assert ego_path > 10.0
    assert sc.road.num_polylines > 10


def test_ego_crash_ends_episode(monkeypatch: pytest.MonkeyPatch) -> None:
    import motionlm.train.collect as collect_mod

    class FullThrottle(collect_mod.Expert):
        def act(self, vehicle):  # a bad driver: floors it into the car ahead
            return np.array([6.0, 0.0])

    monkeypatch.setattr(collect_mod, "Expert", FullThrottle)
    cfg = CollectConfig(
        out="-", scenes=1, duration=20.0, env_config={"vehicles_count": 5, "lanes_count": 1}
    )
    sc = collect_scene(cfg, 0)
    crashed = sc.tracks.crashed[sc.ego]
    assert sc.tracks.num_steps < 201  # ended before the 20 s
    assert crashed[-1] and crashed.sum() == 1  # the last logged step is the crash
    assert sc.tracks.crashed[:, -1].sum() == 2  # both parties are marked


def test_config_and_cli_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown env"):
        CollectConfig(env="parking")
    with pytest.raises(ValueError, match="unknown label 'robot'"):
        CollectConfig(mix={"robot": 1.0})
    parser = argparse.ArgumentParser()
    add_cli(parser)
    args = parser.parse_args(
        ["--out", str(tmp_path / "x"), "--scenes", "1", "--env-config", "vehicle_count=3"]
    )
    with pytest.raises(EnvConfigError, match="'vehicle_count'"):
        run_cli(args)
    assert not (tmp_path / "x").exists()


def test_cli_collect_writes_dataset(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    parser = argparse.ArgumentParser()
    add_cli(parser)
    out = tmp_path / "cli"
    args = parser.parse_args(
        [
            "--out",
            str(out),
            "--scenes",
            "2",
            "--duration",
            "1",
            "--env-config",
            "vehicles_count=4",
            "lanes_count=2",
            "--mix",
            "expert=1",
            "--shard-size",
            "1",
        ]
    )
    assert run_cli(args) == 0
    assert "wrote 2 scenes" in capsys.readouterr().out
    info = json.loads((out / "meta" / "info.json").read_text())
    assert len(info["shards"]) == 2
    assert info["drivers"]["expert"] == 2 * 5  # ego + 4 expert NPCs per scene
    assert info["extra"]["collect"]["env_config"] == {"vehicles_count": 4, "lanes_count": 2}


def test_mix_none_collects_stock_traffic(tmp_path: Path) -> None:
    """--mix none: highway-env's own IDM cars (the evaluator's traffic), recorded as idm."""
    parser = argparse.ArgumentParser()
    add_cli(parser)
    out = tmp_path / "stock"
    argv = ["--out", str(out), "--scenes", "1", "--duration", "1", "--seed", "3"]
    args = parser.parse_args([*argv, "--mix", "NONE", "--env-config", "vehicles_count=5"])
    assert run_cli(args) == 0
    ds = Dataset(out)
    assert ds.info["extra"]["collect"]["mix"] is None
    assert ds.info["drivers"]["idm"] == 5 and ds.info["drivers"]["expert"] == 1  # the ego
    sc = ds[0]
    stock = collect_scene(
        CollectConfig(out="-", scenes=1, seed=3, duration=1.0, env_config={"vehicles_count": 5}),
        0,
    )  # the labelled default mix: the same seed gives other NPC classes
    assert not np.array_equal(stock.tracks.driver, sc.tracks.driver)
