"""Condition suites (motionlm.sim.conditions) and covering collections (collect --suite)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from motionlm.cli.collect import add_cli, run_cli
from motionlm.dataset import Dataset
from motionlm.sim.conditions import (
    Condition,
    SuiteError,
    builtin_suites,
    load_suite,
    suite_from_dict,
)
from motionlm.train.collect import CollectConfig, collect, collect_scene

TINY_SUITE = """
[suite]
name = "tiny"
seed = 5000
episodes = 3

[[condition]]
name = "two-lanes"
env = "highway"
weight = 3.0
[condition.env_config]
lanes_count = 2
vehicles_count = 3
duration = 2
[condition.sample]
vehicles_density = [0.5, 2.5]

[[condition]]
name = "merge"
env = "merge"
[condition.env_config]
duration = 2
"""


def _write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_builtin_suites_load_and_cover_the_named_shifts() -> None:
    assert {"default", "cover"} <= set(builtin_suites())
    d = load_suite("default")
    names = d.names()
    assert len(names) >= 8 and names[0] == "train"
    envs = {c.env for c in d.conditions}
    assert envs == {"highway-v0", "merge-v0", "roundabout-v0"}
    train = d.condition("train")
    assert train.overrides() == {"lanes_count": 4, "vehicles_count": 30, "duration": 40}
    assert train.mix_dict() is None  # stock IDM traffic, as `motionlm eval` drives by default
    assert d.condition("reckless-mix").mix_dict()["reckless"] == pytest.approx(0.1)
    # held out from every range the project trains or tunes on
    assert d.seed >= 900_000 and not d.conditions[0].sample
    cover = load_suite("cover")
    assert any(c.sample for c in cover.conditions)


def test_round_trip_and_sampling_is_a_function_of_the_seed(tmp_path: Path) -> None:
    s = load_suite(_write(tmp_path, TINY_SUITE))
    again = suite_from_dict(s.to_dict())
    assert again.to_dict() == s.to_dict() and again.names() == ["two-lanes", "merge"]
    c = s.condition("two-lanes")
    a, b = c.overrides(7), c.overrides(7)
    assert a == b and 0.5 <= a["vehicles_density"] <= 2.5
    dens = [c.overrides(i)["vehicles_density"] for i in range(200)]
    assert 0.5 <= min(dens) < 0.7 and 2.3 < max(dens) <= 2.5  # covers the range
    with pytest.raises(SuiteError, match="give a seed"):
        c.overrides()
    # draws follow the weights (3:1) and are a function of the seed alone
    draws = [s.draw(i).name for i in range(400)]
    assert draws == [s.draw(i).name for i in range(400)]
    share = draws.count("two-lanes") / len(draws)
    assert 0.68 < share < 0.82
    ints = Condition("i", sample={"lanes_count": (2, 5)})
    lanes = {ints.overrides(i)["lanes_count"] for i in range(100)}
    assert lanes == {2, 3, 4, 5}


def test_condition_env_has_its_config(tmp_path: Path) -> None:
    s = load_suite(_write(tmp_path, TINY_SUITE))
    env = s.condition("two-lanes").make_env(seed=11)
    env.reset(seed=11)
    assert env.unwrapped.config["lanes_count"] == 2
    assert len(env.unwrapped.road.vehicles) == 4  # ego + 3
    m = s.condition("merge").make_env()
    assert type(m).__name__ == "MotionlmMergeEnv"


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("lanes_count = 2", "lane_count = 2"), "lane_count: not a highway-v0 config key.*lanes_count"),
        (('name = "tiny"', 'nam = "tiny"'), "unknown key suite.nam"),
        (('env = "merge"', 'env = "intersection"'), "intersection-v0 is not supported"),
        (("weight = 3.0", "weight = 0"), "weight must be > 0"),
        (("[0.5, 2.5]", "[2.5, 0.5]"), "sample.vehicles_density must be"),
        (('name = "merge"', 'name = "two-lanes"'), "'two-lanes' appears more than once"),
        (("duration = 2\n[condition.sample]", "simulation_frequency = 5\n[condition.sample]"),
         "simulation_frequency is fixed"),
        (('env = "merge"', 'env = "merge"\nmix = "expert=0.5,robot=0.5"'), "mix:.*robot"),
    ],
)  # fmt: skip
def test_bad_suites_name_the_file_and_key(tmp_path: Path, edit: tuple, message: str) -> None:
    p = _write(tmp_path, TINY_SUITE.replace(*edit, 1))
    with pytest.raises(SuiteError, match=message) as e:
        load_suite(p)
    assert str(p) in str(e.value)


def test_unknown_suite_lists_the_builtin_ones(tmp_path: Path) -> None:
    with pytest.raises(SuiteError, match=r"built-in suites are .*default"):
        load_suite("no-such-suite")
    with pytest.raises(SuiteError, match="not valid TOML"):
        load_suite(_write(tmp_path, "[suite\nname="))
    with pytest.raises(SuiteError, match="does not exist"):
        load_suite(tmp_path / "missing.toml")


def test_covering_collection_records_each_scene_condition(tmp_path: Path) -> None:
    suite = load_suite(_write(tmp_path, TINY_SUITE)).to_dict()
    base = dict(scenes=6, seed=40, suite=suite, shard_size=4)
    a = collect(CollectConfig(out=str(tmp_path / "a"), workers=1, **base))
    b = collect(CollectConfig(out=str(tmp_path / "b"), workers=2, **base))
    for f in ("meta/info.json", "shards/000000.safetensors", "shards/000001.safetensors"):
        assert (a / f).read_bytes() == (b / f).read_bytes()  # any worker count, same bytes
    ds = Dataset(a)
    extra = ds.info["extra"]
    saved = extra["collect"]
    assert "env" not in saved and "mix" not in saved and saved["suite"]["suite"]["name"] == "tiny"
    rows = extra["scene_conditions"]
    assert [r["seed"] for r in rows] == list(range(40, 46))
    s = suite_from_dict(suite)
    for i, row in enumerate(rows):
        cond = s.draw(40 + i)
        assert row["condition"] == cond.name and row["env"] == cond.env
        assert row["env_config"] == cond.overrides(40 + i)
        scene = ds[i]
        assert scene.env == cond.env
        if cond.name == "merge":
            assert scene.scene_id.startswith("merge-")
        else:
            assert scene.scene_id.startswith("highway-")
            assert scene.tracks.num_agents == 4  # ego + vehicles_count NPCs
    assert {r["condition"] for r in rows} == {"two-lanes", "merge"}
    direct = collect_scene(CollectConfig(out="-", **base), 3)
    np.testing.assert_array_equal(direct.tracks.xy, ds[3].tracks.xy)


def test_collect_cli_suite_and_its_conflicts(tmp_path: Path) -> None:
    p = _write(tmp_path, TINY_SUITE)
    parser = argparse.ArgumentParser()
    add_cli(parser)
    args = parser.parse_args(["--suite", str(p), "--scenes", "2", "--out", str(tmp_path / "d")])
    assert run_cli(args) == 0
    info = json.loads((tmp_path / "d" / "meta" / "info.json").read_text())
    assert len(info["extra"]["scene_conditions"]) == 2
    bad = parser.parse_args(
        ["--suite", str(p), "--scenes", "2", "--out", str(tmp_path / "e"), "--mix", "none"]
    )
    with pytest.raises(ValueError, match="--suite sets the env config and driver mix"):
        run_cli(bad)
    with pytest.raises(ValueError, match=r"CollectConfig\.suite: unknown key"):
        CollectConfig(out="-", suite={"suite": {"name": "x", "seed": 0}, "conditon": []})
