"""motionlm data convert: the same bytes for any worker count, --limit, resuming after an
interruption, bad records (stop or skip), refused resumes, duplicate ids, `data info`.

Two kinds of input: a fake format whose reader (`fake_read`, module level so worker
processes import it) builds small scenes from the record number, and 100 copies each of the
real WOMD and AV2 fixtures (`tests/realdata_paths.py`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from motionlm.cli import main
from motionlm.dataset import Dataset, composition, write_dataset
from motionlm.realdata import RealDataError, RecordRef
from motionlm.scene import (
    AGENT_TYPES,
    DRIVER_LABELS,
    MAP_KINDS,
    ROLE_PREDICT,
    ROLE_SDC,
    AgentTracks,
    RoadMap,
    Scene,
    TrafficSignals,
)
from motionlm.train.convert import (
    PROGRESS_DIR,
    PROGRESS_FILE,
    ConvertConfig,
    ConvertError,
    RecordError,
    convert,
)

COPIES = 100  # copies of each real fixture
DISTINCT = 7  # the fake format's scene ids repeat every 7 records
CRASH_ENV = "MOTIONLM_TEST_CRASH_AT"  # fake_read raises a bug-like error at this record


def fake_read(ref: RecordRef) -> Scene:
    """A small validated scene from `ref.index`: 2-4 agents of mixed types and roles, 11 steps,
    3-5 map polylines of mixed kinds, traffic signals on every other record. A record whose
    path holds "bad" is corrupt (RealDataError); CRASH_ENV makes one record fail as a bug."""
    if "bad" in Path(ref.path).name:
        raise RealDataError(f"{ref.path} record {ref.index}: CRC-32C mismatch in the payload")
    if os.environ.get(CRASH_ENV) == str(ref.index):
        raise OSError(f"simulated crash at record {ref.index}")
    k = ref.index % DISTINCT
    rng = np.random.default_rng(k)
    A, T, M, P = 2 + k % 3, 11, 3 + k % 3, 4
    xy = rng.normal(0, 20, (A, T, 2)).astype(np.float32)
    valid = np.ones((A, T), bool)
    valid[1, : k % 4] = False
    role = np.zeros(A, np.uint8)
    role[0] = ROLE_SDC | ROLE_PREDICT
    role[-1] = ROLE_PREDICT
    signals = None
    if k % 2 == 0:
        signals = TrafficSignals(
            lane_id=np.arange(2, dtype=np.int64),
            stop_xy=rng.normal(0, 5, (2, 2)).astype(np.float32),
            state=rng.integers(0, 9, (2, T)).astype(np.int8),
        )
    return Scene(
        scene_id=f"fake-{k:03d}",
        env="fake",
        seed=0,
        dt=0.1,
        ego=0,
        tracks=AgentTracks(
            xy=xy * valid[..., None],
            heading=np.zeros((A, T), np.float32),
            speed=np.full((A, T), 3.0, np.float32) * valid,
            valid=valid,
            crashed=np.zeros((A, T), bool),
            on_road=np.ones((A, T), bool),
            length=np.full(A, 4.5, np.float32),
            width=np.full(A, 2.0, np.float32),
            agent_type=(np.arange(A) % len(AGENT_TYPES)).astype(np.int8),
            driver=np.full(A, DRIVER_LABELS.index("logged"), np.int8),
            track_id=np.arange(100, 100 + A, dtype=np.int32),
            role=role,
        ),
        road=RoadMap(
            points=rng.normal(0, 30, (M, P, 2)).astype(np.float32),
            valid=np.ones((M, P), bool),
            kind=(np.arange(M) % len(MAP_KINDS)).astype(np.int8),
            speed_limit=np.zeros(M, np.float32),
            feature_id=np.arange(M, dtype=np.int64),
            subtype=np.ones(M, np.int8),
        ),
        current_step=5,
        signals=signals,
    ).validate()


def _fake_refs(src: Path, n: int, bad: tuple[int, ...] = ()) -> list[RecordRef]:
    return [
        RecordRef("fake", str(src / ("bad.rec" if i in bad else "good.rec")), i) for i in range(n)
    ]


def _cfg(src: Path, out: Path, **kw) -> ConvertConfig:
    return ConvertConfig(format="fake", sources=(str(src),), out=str(out), **kw)


def _digests(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture
def src(tmp_path: Path) -> Path:
    d = tmp_path / "src"
    d.mkdir()
    (d / "good.rec").write_bytes(b"x")
    return d


class Stop(Exception):
    """Raised from on_shard: the run is interrupted after a shard."""


def _stop_after(k: int):
    def hook(shard) -> None:
        if shard.index + 1 >= k:
            raise Stop

    return hook


# ----------------------------------------------------------------- fake format


def test_same_bytes_for_1_and_2_workers_and_unique_ids(src: Path, tmp_path: Path) -> None:
    refs = _fake_refs(src, 200)
    a = convert(_cfg(src, tmp_path / "w1", shard_size=16, seed=5), records=refs, read=fake_read)
    b = convert(
        _cfg(src, tmp_path / "w2", shard_size=16, seed=5, workers=2), records=refs, read=fake_read
    )
    da, db = _digests(a.out), _digests(b.out)
    assert da == db
    assert len(da) == 13 + 2  # ceil(200 / 16) shards, the index and info.json: no progress left
    assert not (a.out / PROGRESS_FILE).exists() and not (a.out / PROGRESS_DIR).exists()
    assert (a.scenes, a.records, a.skipped, a.duplicate_ids) == (200, 200, 0, 200 - DISTINCT)
    ds = Dataset(a.out)
    assert len(ds) == 200 and [sh["scenes"] for sh in ds.info["shards"]] == [16] * 12 + [8]
    assert list(ds.index.seed) == list(range(5, 205))  # seed + record position
    ids = list(ds.index.scene_id)
    assert ids[:8] == [f"fake-{k:03d}" for k in range(7)] + ["fake-000#1"]
    assert ids[199] == f"fake-{199 % 7:03d}#{199 // 7}" and len(set(ids)) == 200
    for i in (0, 9, 199):  # what was stored is what the reader gave, renamed and reseeded
        want, got = fake_read(refs[i]), ds[i]
        np.testing.assert_array_equal(got.tracks.xy, want.tracks.xy)
        np.testing.assert_array_equal(got.tracks.role, want.tracks.role)
        np.testing.assert_array_equal(got.road.kind, want.road.kind)
        assert got.current_step == 5 and (got.signals is None) == (want.signals is None)
    c = ds.info["extra"]["convert"]
    assert c["format"] == "fake" and c["sources"] == [os.path.abspath(src)]
    assert (c["shard_size"], c["limit"], c["seed"], c["records_listed"]) == (16, None, 5, 200)
    assert c["skipped"] == {"count": 0, "records": []} and c["duplicate_ids"] == 193
    assert c["motionlm"].startswith("motionlm ")


def test_limit(src: Path, tmp_path: Path) -> None:
    refs = _fake_refs(src, 50)
    r = convert(_cfg(src, tmp_path / "o", limit=10, shard_size=4), records=refs, read=fake_read)
    ds = Dataset(r.out)
    assert (r.scenes, r.records, len(ds.info["shards"])) == (10, 10, 3)
    assert ds.info["extra"]["convert"]["limit"] == 10
    np.testing.assert_array_equal(ds[9].tracks.xy, fake_read(refs[9]).tracks.xy)


@pytest.mark.parametrize("workers", [1, 2])
def test_resume_after_interruption_gives_the_same_bytes(
    src: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, workers: int
) -> None:
    refs = _fake_refs(src, 60)
    ref = convert(_cfg(src, tmp_path / "ref", shard_size=8), records=refs, read=fake_read)
    out = tmp_path / "out"
    cfg = _cfg(src, out, shard_size=8, workers=workers)
    # stopped after 3 shards (24 records), as by Ctrl-C between two shards
    with pytest.raises(Stop):
        convert(cfg, records=refs, read=fake_read, on_shard=_stop_after(3))
    assert not (out / "meta" / "info.json").exists()
    assert sorted(p.name for p in (out / "shards").iterdir()) == [
        f"{k:06d}.safetensors" for k in range(3)
    ]
    # then killed mid-shard at record 37 (shard 4 holds 32..39): shard 3 is complete
    monkeypatch.setenv(CRASH_ENV, "37")
    with pytest.raises(RuntimeError, match="record 37"):
        convert(cfg, records=refs, read=fake_read)
    monkeypatch.delenv(CRASH_ENV)
    assert len(list((out / PROGRESS_DIR).glob("*.json"))) == 4
    # a temporary file of a killed write and a shard changed on disk since it completed
    (out / "shards" / ".000004.safetensors.999.tmp").write_bytes(b"half a shard")
    shard2 = out / "shards" / "000002.safetensors"
    data = bytearray(shard2.read_bytes())
    data[-1] ^= 0xFF
    shard2.write_bytes(bytes(data))
    r = convert(cfg, records=refs, read=fake_read)
    assert r.resumed_shards == 2  # shards 0 and 1; 2 changed, so it and what follows is redone
    assert _digests(out) == _digests(ref.out)
    again = convert(cfg, records=refs, read=fake_read)  # finished: nothing to do
    assert again.already_done and again.scenes == 60 and _digests(out) == _digests(ref.out)


def test_bad_record_stops_then_resume_with_skip_bad(src: Path, tmp_path: Path) -> None:
    refs = _fake_refs(src, 30, bad=(9,))
    out = tmp_path / "out"
    with pytest.raises(RecordError, match=r"bad\.rec record 9: CRC-32C mismatch"):
        convert(_cfg(src, out, shard_size=4), records=refs, read=fake_read)
    assert not (out / "meta" / "info.json").exists()
    assert len(list((out / "shards").glob("*.safetensors"))) == 2  # records 0..7
    r = convert(_cfg(src, out, shard_size=4, skip_bad=True), records=refs, read=fake_read)
    assert (r.resumed_shards, r.scenes, r.skipped) == (2, 29, 1)
    fresh = convert(
        _cfg(src, tmp_path / "fresh", shard_size=4, skip_bad=True, workers=2),
        records=refs,
        read=fake_read,
    )
    assert _digests(out) == _digests(fresh.out)
    ds = Dataset(out)
    skipped = ds.info["extra"]["convert"]["skipped"]
    assert skipped["count"] == 1
    assert skipped["records"][0]["record"] == refs[9].name() == str(src / "bad.rec")
    assert "CRC-32C mismatch" in skipped["records"][0]["reason"]
    assert 9 not in list(ds.index.seed) and list(ds.index.seed)[9] == 10  # positions kept


def test_other_arguments_on_resume_are_refused(src: Path, tmp_path: Path) -> None:
    refs = _fake_refs(src, 20)
    out = tmp_path / "out"
    with pytest.raises(Stop):
        convert(_cfg(src, out, shard_size=4), records=refs, read=fake_read, on_shard=_stop_after(1))
    with pytest.raises(ConvertError, match=r"key 'shard_size' \(--shard-size\) is 4 there but 5"):
        convert(_cfg(src, out, shard_size=5), records=refs, read=fake_read)
    with pytest.raises(ConvertError, match=r"key 'records'"):
        convert(_cfg(src, out, shard_size=4), records=refs[:19], read=fake_read)
    convert(_cfg(src, out, shard_size=4, workers=2), records=refs, read=fake_read)  # workers may
    with pytest.raises(ConvertError, match=r"info\.json: key 'seed' \(--seed\) is 0 there but 1"):
        convert(_cfg(src, out, shard_size=4, seed=1), records=refs, read=fake_read)


def test_out_must_be_new_or_a_conversion(src: Path, tmp_path: Path) -> None:
    refs = _fake_refs(src, 4)
    ds = write_dataset(tmp_path / "ds", [fake_read(refs[0])])
    with pytest.raises(ConvertError, match=r"info\.json: --out .* not written by"):
        convert(_cfg(src, ds), records=refs, read=fake_read)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(ConvertError, match="neither empty nor a conversion in progress"):
        convert(_cfg(src, tmp_path / "busy"), records=refs, read=fake_read)
    with pytest.raises(ConvertError, match="--workers must be >= 1, got 0"):
        _cfg(src, tmp_path / "o", workers=0)
    with pytest.raises(ConvertError, match="--limit must be >= 1, got -1"):
        _cfg(src, tmp_path / "o", limit=-1)
    with pytest.raises(ConvertError, match=r"SRC .*nowhere not found"):
        convert(
            ConvertConfig("fake", (str(tmp_path / "nowhere"),), str(tmp_path / "o")),
            records=refs,
            read=fake_read,
        )
    with pytest.raises(ConvertError, match="no fake records"):
        convert(_cfg(src, tmp_path / "o"), records=[], read=fake_read)


def test_in_flight_records_are_bounded(src: Path, tmp_path: Path) -> None:
    """With a writer that stops consuming, workers decode a few chunks ahead, not all."""
    from motionlm.train import convert as cv

    refs = [RecordRef("fake", str(tmp_path / "marks" / f"{i}"), i) for i in range(400)]
    (tmp_path / "marks").mkdir()
    gen = cv._decoded(refs, 2, mark_read)
    next(gen)
    time.sleep(2.0)
    read = len(list((tmp_path / "marks").iterdir()))
    gen.close()
    window = cv.IN_FLIGHT_PER_WORKER * 2 * cv.CHUNK
    assert 1 <= read <= window + 2 * cv.CHUNK + 1, read


def test_stopped_decoding_lets_the_workers_exit_before_the_pool_is_torn_down(
    src: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A consumer that stops early: the workers finish their queued chunks and exit on their
    own (exit code 0) before the pool's terminate(), which then has nothing left to kill."""
    import multiprocessing.pool as mpp

    from motionlm.train import convert as cv

    seen: list[list[int | None]] = []
    original = mpp.Pool.terminate

    def terminate(self: mpp.Pool) -> None:
        seen.append([p.exitcode for p in self._pool])  # type: ignore[attr-defined]
        original(self)

    monkeypatch.setattr(mpp.Pool, "terminate", terminate)
    refs = [RecordRef("fake", str(tmp_path / "marks" / f"{i}"), i) for i in range(200)]
    (tmp_path / "marks").mkdir()
    gen = cv._decoded(refs, 2, mark_read)
    next(gen)
    gen.close()
    assert seen and seen[0] == [0, 0], seen
    read = len(list((tmp_path / "marks").iterdir()))
    assert read <= cv.IN_FLIGHT_PER_WORKER * 2 * cv.CHUNK + 2 * cv.CHUNK + 1, read


def mark_read(ref: RecordRef) -> Scene:
    Path(ref.path).write_text("read")
    return fake_read(RecordRef("fake", "good.rec", ref.index))


def test_data_info_counts_types_roles_and_kinds(
    src: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    refs = _fake_refs(src, 21)
    r = convert(_cfg(src, tmp_path / "o", shard_size=4), records=refs, read=fake_read)
    scenes = [fake_read(x) for x in refs]
    want_types = np.bincount(
        np.concatenate([s.tracks.agent_type for s in scenes]), minlength=len(AGENT_TYPES)
    )
    want_kinds = np.bincount(
        np.concatenate([s.road.kind for s in scenes]), minlength=len(MAP_KINDS)
    )
    comp = composition(Dataset(r.out))
    assert list(comp["agent_types"].values()) == want_types.tolist()
    assert sum(want_types) == 60  # 3 cycles of 7 records with 2, 3, 4, 2, 3, 4, 2 agents
    assert list(comp["map_kinds"].values()) == want_kinds.tolist()
    assert comp["roles"] == {"sdc": 21, "predict": 42, "interest": 0, "focal": 0}
    assert main(["data", "info", str(r.out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["roles"]["predict"] == 42 and s["drivers"] == {"logged": 60}
    assert main(["data", "info", str(r.out)]) == 0
    out = capsys.readouterr().out
    assert "roles        sdc: 21, predict: 42" in out and "agent types  car: 21, truck: 21" in out


# ----------------------------------------------------------------- the real fixtures


def _womd_copies(root: Path, n: int) -> list[str]:
    """n WOMD records: one file holding 3 copies of the fixture's record (records 0..2 of
    one TFRecord) and n - 3 symlinks to the fixture."""
    from tests.realdata_paths import WOMD_FILE

    root.mkdir(parents=True)
    multi = root / "multi.tfrecord"
    multi.write_bytes(Path(WOMD_FILE).read_bytes() * 3)
    paths = [str(multi)]
    for k in range(n - 3):
        (root / f"part-{k:05d}.tfrecord").symlink_to(WOMD_FILE)
        paths.append(str(root / f"part-{k:05d}.tfrecord"))
    return paths


def _av2_copies(root: Path, n: int) -> list[str]:
    """n AV2 scenario folders: symlinks to the fixture folder, each under its own parent."""
    from tests.realdata_paths import AV2_DIR

    paths = []
    for k in range(n):
        d = root / f"{k:03d}"
        d.mkdir(parents=True)
        (d / Path(AV2_DIR).name).symlink_to(Path(AV2_DIR).resolve(), target_is_directory=True)
        paths.append(str(d / Path(AV2_DIR).name))
    return paths


@pytest.mark.parametrize("fmt", ["womd", "av2"])
def test_real_fixtures_convert_identically_with_1_and_2_workers(tmp_path: Path, fmt: str) -> None:
    copies = (_womd_copies if fmt == "womd" else _av2_copies)(tmp_path / "src", COPIES)
    outs = []
    for w in (1, 2):
        cfg = ConvertConfig(fmt, tuple(copies), str(tmp_path / f"w{w}"), workers=w, shard_size=16)
        outs.append(convert(cfg))
    assert _digests(outs[0].out) == _digests(outs[1].out)
    assert (outs[0].scenes, outs[0].duplicate_ids, outs[0].skipped) == (COPIES, COPIES - 1, 0)
    ds = Dataset(outs[0].out)
    assert len(ds.info["shards"]) == 7  # ceil(100 / 16)
    first = ds[0]
    sid = first.scene_id
    assert list(ds.index.scene_id[:3]) == [sid, f"{sid}#1", f"{sid}#2"]
    assert first.env == fmt and first.current_step == (10 if fmt == "womd" else 49)
    if fmt == "womd":
        assert sid == "637f20cafde22ff8" and first.tracks.num_agents == 83
        assert first.tracks.num_steps == 91
    else:
        assert first.tracks.num_steps == 110
    np.testing.assert_array_equal(ds[COPIES - 1].tracks.xy, first.tracks.xy)
    comp = composition(ds)
    assert sum(comp["agent_types"].values()) == COPIES * first.tracks.num_agents
    assert comp["roles"]["sdc"] == COPIES


def test_real_bad_womd_record_is_named_and_skipped(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from tests.realdata_paths import WOMD_FILE

    good = Path(WOMD_FILE)
    bad = tmp_path / "bad.tfrecord"
    data = bytearray(good.read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside the payload: its CRC no longer matches
    bad.write_bytes(bytes(data))
    argv = ["data", "convert", "--format", "womd", str(good), str(bad), str(good)]
    out = tmp_path / "out"
    assert main([*argv, "--out", str(out), "--shard-size", "1"]) == 1
    err = [x for x in capsys.readouterr().err.splitlines() if ": error: " in x]
    assert len(err) == 1 and "bad.tfrecord" in err[0], err
    assert [p.name for p in (out / "shards").glob("*.safetensors")] == ["000000.safetensors"]
    assert main([*argv, "--out", str(out), "--shard-size", "1", "--skip-bad"]) == 0
    assert "2 scenes of 3 womd records" in capsys.readouterr().out
    ds = Dataset(out)
    sk = ds.info["extra"]["convert"]["skipped"]
    assert sk["count"] == 1 and sk["records"][0]["record"] == f"{bad} record 0"
    assert list(ds.index.scene_id) == ["637f20cafde22ff8", "637f20cafde22ff8#1"]
    assert list(ds.index.seed) == [0, 2]
    shutil.rmtree(out)
