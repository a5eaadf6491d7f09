"""motionlm.dataset: round trip, laziness helpers, info.json validation, corrupted shards, CLI."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from motionlm.cli.data import add_cli, run_cli
from motionlm.dataset import (
    Dataset,
    DatasetError,
    load_info,
    verify,
    write_dataset,
)
from motionlm.scene import DRIVER_LABELS, AgentTracks, RoadMap, Scene
from tests.fixtures import hand_scene


def make_scene(
    i: int, A: int, T: int, M: int = 3, P: int = 4, crash_agent: int | None = None
) -> Scene:
    rng = np.random.default_rng(i)
    valid = np.ones((A, T), bool)
    valid[-1, : T // 2] = False  # the last agent appears half way
    crashed = np.zeros((A, T), bool)
    if crash_agent is not None:
        crashed[crash_agent, T // 2 :] = True
    driver = np.array([DRIVER_LABELS.index("expert")] + [i % 6] * (A - 1), np.int8)
    xy = rng.normal(size=(A, T, 2)) * valid[..., None]
    heading = rng.uniform(-3, 3, size=(A, T))
    speed = rng.uniform(0, 30, size=(A, T))
    pv = np.ones((M, P), bool)
    pv[0, P - 1 :] = False
    return hand_scene(
        xy,
        rng.normal(size=(M, P, 2)),
        heading=heading,
        speed=speed,
        valid=valid,
        crashed=crashed,
        driver=driver,
        track_id=np.arange(A, dtype=np.int32) + 100,
        road_valid=pv,
        road_kind=np.arange(M) % 3,
        scene_id=f"scene-{i:03d}",
        env="highway-v0",
        seed=1000 + i,
    )


@pytest.fixture()
def scenes() -> list[Scene]:
    # different sizes so shards are padded: A 2..5, T 7..11, M 2..4
    return [
        make_scene(i, A=2 + i % 4, T=7 + i % 5, M=2 + i % 3, crash_agent=1 if i == 2 else None)
        for i in range(7)
    ]


def _eq(a: Scene, b: Scene) -> None:
    assert (a.scene_id, a.env, a.seed, a.dt, a.ego) == (b.scene_id, b.env, b.seed, b.dt, b.ego)
    for f in AgentTracks.__dataclass_fields__:
        x, y = getattr(a.tracks, f), getattr(b.tracks, f)
        assert x.shape == y.shape and x.dtype == y.dtype, f
        np.testing.assert_array_equal(x, y, err_msg=f)
    for f in RoadMap.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(a.road, f), getattr(b.road, f), err_msg=f)


def test_round_trip_trims_padding(tmp_path: Path, scenes: list[Scene]) -> None:
    root = write_dataset(tmp_path / "ds", scenes, info_extra={"note": "x"}, shard_size=3)
    ds = Dataset(root)
    assert len(ds) == 7
    assert [sh["scenes"] for sh in ds.info["shards"]] == [3, 3, 1]
    for i, sc in enumerate(scenes):
        _eq(ds[i], sc)
    _eq(ds[-1], scenes[-1])
    with pytest.raises(IndexError):
        ds[7]
    np.testing.assert_array_equal(ds.index.num_agents, [2, 3, 4, 5, 2, 3, 4])
    np.testing.assert_array_equal(ds.index.num_steps, [7, 8, 9, 10, 11, 7, 8])
    np.testing.assert_array_equal(ds.index.seed, np.arange(7) + 1000)
    assert list(ds.index.scene_id) == [s.scene_id for s in scenes]
    info = ds.info
    assert info["counts"]["scenes"] == 7
    assert info["counts"]["agents"] == 23
    assert info["counts"]["agent_steps"] == sum(int(s.tracks.valid.sum()) for s in scenes)
    assert info["crashes"]["agents"] == 1 and info["crashes"]["ego"] == 0
    assert info["drivers"]["expert"] == 7 + 1 + 3  # 7 egos + NPCs of scenes 0 and 6 (i % 6 == 0)
    assert info["extra"] == {"note": "x"}
    assert info["seeds"] == list(range(1000, 1007))


def test_good_agents_helpers(tmp_path: Path, scenes: list[Scene]) -> None:
    ds = Dataset(write_dataset(tmp_path / "ds", scenes, shard_size=4))
    # scene i: ego "expert", NPCs DRIVER_LABELS[i % 6]; scene 2 (aggressive): agent 1 crashes
    assert ds.scene_good_agents(0).tolist() == [True, True]
    assert ds.scene_good_agents(2).tolist() == [True, False, False, False]
    assert ds.scene_good_agents(2, ("expert", "aggressive")).tolist() == [True, False, True, True]
    assert ds.scene_good_agents(3, ("expert", "defensive")).tolist() == [True] * 5
    np.testing.assert_array_equal(ds.index.num_good, [2, 1, 1, 1, 1, 1, 4])
    assert ds.good_mask().all()
    assert ds.index.ego_crashed.sum() == 0 and ds.index.num_crashed.tolist()[2] == 1


def test_output_is_deterministic(tmp_path: Path, scenes: list[Scene]) -> None:
    a = write_dataset(tmp_path / "a", scenes, shard_size=2)
    b = write_dataset(tmp_path / "b", scenes, shard_size=2)
    for f in sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file()):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


def test_fingerprint_tells_same_bytes_from_different(tmp_path: Path, scenes: list[Scene]) -> None:
    a = Dataset(write_dataset(tmp_path / "a", scenes, shard_size=2))
    b = Dataset(write_dataset(tmp_path / "b", scenes, shard_size=2))
    fewer = Dataset(write_dataset(tmp_path / "c", scenes[:-1], shard_size=2))
    resharded = Dataset(write_dataset(tmp_path / "d", scenes, shard_size=3))
    assert len(a.fingerprint) == 64 and a.fingerprint == b.fingerprint
    assert fewer.fingerprint != a.fingerprint and resharded.fingerprint != a.fingerprint
    # one scene changed by 1 cm changes the fingerprint
    moved = list(scenes)
    xy = scenes[3].tracks.xy.copy()
    xy[0, 5, 0] += 0.01
    moved[3] = dataclasses.replace(scenes[3], tracks=dataclasses.replace(scenes[3].tracks, xy=xy))
    assert Dataset(write_dataset(tmp_path / "e", moved, shard_size=2)).fingerprint != a.fingerprint


def test_truncated_shard_names_file_and_others_stay_readable(
    tmp_path: Path, scenes: list[Scene]
) -> None:
    root = write_dataset(tmp_path / "ds", scenes, shard_size=3)
    shard = root / "shards" / "000001.safetensors"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    ds = Dataset(root)
    _eq(ds[0], scenes[0])  # shard 0
    with pytest.raises(DatasetError, match=r"000001\.safetensors.*corrupted or truncated"):
        ds[3]
    _eq(ds[6], scenes[6])  # shard 2
    # without the sha check the truncated file is still reported by name
    ds2 = Dataset(root, verify=False)
    with pytest.raises(DatasetError, match=r"000001\.safetensors"):
        ds2[4]


def test_missing_shard_names_file(tmp_path: Path, scenes: list[Scene]) -> None:
    root = write_dataset(tmp_path / "ds", scenes, shard_size=3)
    (root / "shards" / "000002.safetensors").unlink()
    ds = Dataset(root)
    with pytest.raises(DatasetError, match=r"000002\.safetensors is missing"):
        ds[6]


def _edit_info(root: Path, fn) -> None:
    p = root / "meta" / "info.json"
    info = json.loads(p.read_text())
    fn(info)
    p.write_text(json.dumps(info))


def test_info_json_errors_name_file_and_key(tmp_path: Path, scenes: list[Scene]) -> None:
    root = write_dataset(tmp_path / "ds", scenes[:2])
    _edit_info(root, lambda d: d.pop("dt"))
    with pytest.raises(DatasetError, match=r"info\.json: missing key 'dt'"):
        Dataset(root)
    _edit_info(root, lambda d: d.update(dt=0.1, colour="red"))
    with pytest.raises(DatasetError, match=r"info\.json: unknown key 'colour'"):
        load_info(root)
    _edit_info(root, lambda d: (d.pop("colour"), d.update(format_version=99)))
    with pytest.raises(DatasetError, match="'format_version' is 99"):
        load_info(root)
    _edit_info(root, lambda d: (d.update(format_version=1), d["shards"][0].pop("sha256")))
    with pytest.raises(DatasetError, match=r"missing key shards\[0\]\.'sha256'"):
        load_info(root)
    (root / "meta" / "info.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_info(root)
    with pytest.raises(DatasetError, match="not a motionlm dataset"):
        Dataset(tmp_path / "nothing")


def test_refuses_overwrite_and_rounds_subdirs(tmp_path: Path, scenes: list[Scene]) -> None:
    root = write_dataset(tmp_path / "ds", scenes[:2])
    with pytest.raises(DatasetError, match="refusing to overwrite"):
        write_dataset(root, scenes[:2])
    r0 = write_dataset(root / "rounds" / "000", scenes[2:4])
    assert len(Dataset(r0)) == 2 and len(Dataset(root)) == 2
    _eq(Dataset(r0)[1], scenes[3])
    with pytest.raises(DatasetError, match="duplicate scene_id"):
        write_dataset(tmp_path / "dup", [scenes[0], scenes[0]])


def test_cli_info(tmp_path: Path, scenes: list[Scene], capsys: pytest.CaptureFixture) -> None:
    root = write_dataset(tmp_path / "ds", scenes)
    parser = argparse.ArgumentParser()
    add_cli(parser)
    assert run_cli(parser.parse_args(["info", str(root), "--json"])) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["scenes"] == 7 and s["agents"] == 23
    steps = sum(sc.tracks.num_steps - 1 for sc in scenes)
    assert s["ego_hours"] == pytest.approx(steps * 0.1 / 3600)
    assert s["crashes"]["agents"] == 1 and s["size_bytes"] > 0
    assert s["fingerprint"] == Dataset(root).fingerprint
    assert run_cli(parser.parse_args(["info", str(root)])) == 0
    out = capsys.readouterr().out
    assert "scenes       7" in out and "crashes      1 agents (0 ego)" in out


def test_overwrite_removes_stale_shards(tmp_path: Path, scenes: list[Scene]) -> None:
    root = write_dataset(tmp_path / "ds", scenes, shard_size=2)  # 4 shards
    write_dataset(root, scenes[:3], shard_size=2, overwrite=True)  # 2 shards
    assert sorted(p.name for p in (root / "shards").iterdir()) == [
        "000000.safetensors",
        "000001.safetensors",
    ]
    ds = Dataset(root)
    assert len(ds) == 3
    _eq(ds[2], scenes[2])


def _verify(root: Path, *flags: str) -> int:
    parser = argparse.ArgumentParser()
    add_cli(parser)
    return run_cli(parser.parse_args(["verify", str(root), *flags]))


def test_verify_names_the_truncated_shard_and_counts_the_rest(
    tmp_path: Path, scenes: list[Scene], capsys: pytest.CaptureFixture
) -> None:
    root = write_dataset(tmp_path / "ds", scenes, shard_size=3)  # index + 3 shards
    assert _verify(root) == 0
    assert capsys.readouterr().out.strip() == f"4 of 4 files intact in {root}"
    shard = root / "shards" / "000001.safetensors"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    assert _verify(root) == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines == [
        f"{shard} has {len(data) // 2} bytes, meta/info.json records {len(data)} "
        "(truncated or replaced)",
        f"3 of 4 files intact in {root}",
    ]
    assert _verify(root, "--json") == 1
    report = json.loads(capsys.readouterr().out)
    assert (report["intact"], report["total"]) == (3, 4)
    assert [f["file"] for f in report["files"] if not f["ok"]] == ["shards/000001.safetensors"]


def test_verify_finds_same_size_changes_and_missing_files(
    tmp_path: Path, scenes: list[Scene], capsys: pytest.CaptureFixture
) -> None:
    root = write_dataset(tmp_path / "ds", scenes, shard_size=4)  # index + 2 shards
    shard = root / "shards" / "000000.safetensors"
    data = bytearray(shard.read_bytes())
    data[-1] ^= 0xFF  # one byte flipped: same size, only the checksum tells
    shard.write_bytes(bytes(data))
    (root / "meta" / "index.safetensors").unlink()
    assert _verify(root) == 1
    out = capsys.readouterr().out.strip().splitlines()
    assert out[0] == f"{root / 'meta' / 'index.safetensors'} is missing"
    assert out[1].startswith(f"{shard} has a sha256 mismatch (")
    assert out[2] == f"1 of 3 files intact in {root}"
    # `data info` checks sizes only; a missing file is named there too
    with pytest.raises(DatasetError, match=r"index\.safetensors is missing"):
        Dataset(root)


def test_verify_reads_in_blocks(tmp_path: Path, scenes: list[Scene], monkeypatch) -> None:
    """The checksum streams each file: no read asks for more than 1 MiB (or for all of it)."""
    import builtins

    import motionlm.dataset as dsmod

    root = write_dataset(tmp_path / "ds", scenes, shard_size=4)
    sizes: list[int] = []

    class Recording:
        def __init__(self, f) -> None:
            self.f = f

        def read(self, n: int = -1) -> bytes:
            sizes.append(n)
            return self.f.read(n)

        def __enter__(self) -> Recording:
            return self

        def __exit__(self, *exc) -> None:
            self.f.close()

    monkeypatch.setattr(
        dsmod, "open", lambda p, mode="r": Recording(builtins.open(p, mode)), raising=False
    )
    assert all(c.ok for c in verify(root))
    assert sizes and all(0 < n <= 1 << 20 for n in sizes)


def test_verify_needs_a_good_info_json(tmp_path: Path, scenes: list[Scene]) -> None:
    root = write_dataset(tmp_path / "ds", scenes[:2])
    (root / "meta" / "info.json").write_bytes(b"\xff\xfe")
    with pytest.raises(DatasetError, match=r"info\.json is not valid JSON: not UTF-8"):
        _verify(root)
    with pytest.raises(DatasetError, match="not a motionlm dataset"):
        _verify(tmp_path / "nothing")
