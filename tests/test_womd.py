"""The WOMD reader against an independent reading of the same file.

The reference side parses the fixture's payload with the `protobuf` package, from message
classes built here field by field (a FileDescriptorProto with the published field numbers),
and applies the documented conversion rules itself; the reader under test uses its own wire
decoder. The fixture stays in shared/ (tests/realdata_paths.py): missing, the tests fail.
"""

from __future__ import annotations

import shutil
import struct
from collections import Counter
from functools import lru_cache

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from motionlm.realdata import RealDataError, RecordRef, list_records, read_record
from motionlm.realdata import protowire as pw
from motionlm.realdata import tfrecord as tfr
from motionlm.realdata.polylines import resample_pieces
from motionlm.realdata.womd import (
    MPH,
    TRUCK_LENGTH,
    list_womd_records,
    read_womd_record,
)
from motionlm.scene import (
    AGENT_TYPES,
    MAP_KINDS,
    ROLE_INTEREST,
    ROLE_PREDICT,
    ROLE_SDC,
    wrap_angle,
)
from tests.realdata_paths import WOMD_FILE, shared_real

SCENARIO_ID = "637f20cafde22ff8"


@pytest.fixture(scope="module")
def womd_file():
    shared_real()  # fails, naming where it looked, when shared/ is not found
    if not WOMD_FILE.is_file():
        pytest.fail(f"the WOMD fixture is missing: {WOMD_FILE}")
    return WOMD_FILE


# ---------------------------------------------------------------------------------------
# The reference reading: protobuf classes by field number (scenario.proto / map.proto).

_D, _F, _I32, _I64, _B, _S, _M = (
    descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
    descriptor_pb2.FieldDescriptorProto.TYPE_FLOAT,
    descriptor_pb2.FieldDescriptorProto.TYPE_INT32,
    descriptor_pb2.FieldDescriptorProto.TYPE_INT64,
    descriptor_pb2.FieldDescriptorProto.TYPE_BOOL,
    descriptor_pb2.FieldDescriptorProto.TYPE_STRING,
    descriptor_pb2.FieldDescriptorProto.TYPE_MESSAGE,
)
_OPT = descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL
_REP = descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED
_PKG = "womdtest"
_SCHEMA = {
    "MapPoint": [("x", 1, _D, _OPT), ("y", 2, _D, _OPT), ("z", 3, _D, _OPT)],
    "ObjectState": [
        ("center_x", 2, _D, _OPT),
        ("center_y", 3, _D, _OPT),
        ("center_z", 4, _D, _OPT),
        ("length", 5, _F, _OPT),
        ("width", 6, _F, _OPT),
        ("height", 7, _F, _OPT),
        ("heading", 8, _F, _OPT),
        ("velocity_x", 9, _F, _OPT),
        ("velocity_y", 10, _F, _OPT),
        ("valid", 11, _B, _OPT),
    ],
    "Track": [("id", 1, _I32, _OPT), ("object_type", 2, _I32, _OPT),
              ("states", 3, "ObjectState", _REP)],
    "LaneCenter": [("speed_limit_mph", 1, _D, _OPT), ("type", 2, _I32, _OPT),
                   ("polyline", 8, "MapPoint", _REP)],
    "RoadLine": [("type", 1, _I32, _OPT), ("polyline", 2, "MapPoint", _REP)],
    "RoadEdge": [("type", 1, _I32, _OPT), ("polyline", 2, "MapPoint", _REP)],
    "StopSign": [("position", 2, "MapPoint", _OPT)],
    "Polygon": [("polygon", 1, "MapPoint", _REP)],
    "MapFeature": [
        ("id", 1, _I64, _OPT),
        ("lane", 3, "LaneCenter", _OPT),
        ("road_line", 4, "RoadLine", _OPT),
        ("road_edge", 5, "RoadEdge", _OPT),
        ("stop_sign", 7, "StopSign", _OPT),
        ("crosswalk", 8, "Polygon", _OPT),
        ("speed_bump", 9, "Polygon", _OPT),
        ("driveway", 10, "Polygon", _OPT),
    ],
    "LaneState": [("lane", 1, _I64, _OPT), ("state", 2, _I32, _OPT),
                  ("stop_point", 3, "MapPoint", _OPT)],
    "DynamicMapState": [("lane_states", 1, "LaneState", _REP)],
    "RequiredPrediction": [("track_index", 1, _I32, _OPT), ("difficulty", 2, _I32, _OPT)],
    "Scenario": [
        ("timestamps_seconds", 1, _D, _REP),
        ("tracks", 2, "Track", _REP),
        ("objects_of_interest", 4, _I32, _REP),
        ("scenario_id", 5, _S, _OPT),
        ("sdc_track_index", 6, _I32, _OPT),
        ("dynamic_map_states", 7, "DynamicMapState", _REP),
        ("map_features", 8, "MapFeature", _REP),
        ("current_time_index", 10, _I32, _OPT),
        ("tracks_to_predict", 11, "RequiredPrediction", _REP),
    ],
}  # fmt: skip


@lru_cache(maxsize=1)
def scenario_class():
    fdp = descriptor_pb2.FileDescriptorProto(name="womdtest.proto", package=_PKG, syntax="proto2")
    for msg, flds in _SCHEMA.items():
        m = fdp.message_type.add(name=msg)
        for name, num, typ, label in flds:
            f = m.field.add(name=name, number=num, label=label)
            if isinstance(typ, str):
                f.type, f.type_name = _M, f".{_PKG}.{typ}"
            else:
                f.type = typ
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{_PKG}.Scenario"))


def raw_records(path) -> list[bytes]:
    """Payloads by the framing alone (lengths only, no CRC): the reference side."""
    data = path.read_bytes()
    out, pos = [], 0
    while pos < len(data):
        (n,) = struct.unpack_from("<Q", data, pos)
        out.append(data[pos + 12 : pos + 12 + n])
        pos += 12 + n + 4
    return out


@pytest.fixture(scope="module")
def ref(womd_file):
    payloads = raw_records(womd_file)
    assert len(payloads) == 1
    msg = scenario_class()()
    msg.ParseFromString(payloads[0])
    return msg


@pytest.fixture(scope="module")
def scene(womd_file):
    refs = list_womd_records([str(womd_file)])
    assert len(refs) == 1
    return read_womd_record(refs[0])


def ref_type(track) -> str:
    """The documented agent-type rule, applied to the reference reading."""
    name = {1: "car", 2: "pedestrian", 3: "cyclist"}.get(track.object_type, "other")
    first = next(s for s in track.states if s.valid)
    return "truck" if name == "car" and first.length > TRUCK_LENGTH else name


def kept_tracks(ref) -> list:
    return [t for t in ref.tracks if any(s.valid for s in t.states)]


# ---------------------------------------------------------------------------------------
# The scenario.


def test_scenario_header(scene, ref):
    assert scene.scene_id == SCENARIO_ID == ref.scenario_id
    assert scene.env == "womd" and scene.seed == 0 and scene.dt == pytest.approx(0.1)
    assert scene.current_step == 10 == ref.current_time_index
    assert scene.tracks.num_steps == 91 == len(ref.timestamps_seconds)


def test_tracks_by_type_and_valid_steps(scene, ref):
    assert len(ref.tracks) == 83
    kept = kept_tracks(ref)
    assert scene.tracks.num_agents == len(kept) == 83  # every track here is valid somewhere
    want_tracks = Counter(ref_type(t) for t in kept)
    want_steps = Counter()
    for t in kept:
        want_steps[ref_type(t)] += sum(s.valid for s in t.states)
    tr = scene.tracks
    got_tracks = Counter(AGENT_TYPES[i] for i in tr.agent_type)
    got_steps = Counter()
    for i, k in enumerate(tr.agent_type):
        got_steps[AGENT_TYPES[k]] += int(tr.valid[i].sum())
    assert got_tracks == want_tracks
    assert dict(got_tracks) == {"car": 69, "truck": 1, "pedestrian": 10, "cyclist": 3}
    assert got_steps == want_steps
    assert sum(got_steps.values()) == 4596  # valid agent-steps of the scenario
    assert np.array_equal(tr.track_id, [t.id for t in kept])
    assert np.all(tr.length > 0) and np.all(tr.width > 0)
    assert not tr.crashed.any() and tr.on_road.all()


def test_one_track_positions_heading_speed(scene, ref):
    kept = kept_tracks(ref)
    # The SDC and a track with gaps in its validity.
    gappy = next(
        i for i, t in enumerate(kept)
        if 0 < sum(s.valid for s in t.states) < 91 and not t.states[0].valid
    )  # fmt: skip
    for i in (ref.sdc_track_index, gappy):
        t = kept[i]
        valid = np.array([s.valid for s in t.states])
        raw_xy = np.array([[s.center_x, s.center_y] for s in t.states])
        raw_h = np.array([s.heading for s in t.states], np.float32)
        vel = np.array([[s.velocity_x, s.velocity_y] for s in t.states], np.float32)
        assert np.array_equal(scene.tracks.valid[i], valid)
        got = scene.tracks.xy[i][valid].astype(np.float64)
        # Stored float32: exactly the float32 rounding of the logged doubles (coordinates reach
        # ~10 km, so that is ~1 mm), hence within 1e-6 relative of them.
        assert np.array_equal(scene.tracks.xy[i][valid], raw_xy[valid].astype(np.float32))
        np.testing.assert_allclose(got, raw_xy[valid], rtol=1e-6, atol=0)
        np.testing.assert_allclose(
            scene.tracks.heading[i][valid], wrap_angle(raw_h[valid]), rtol=0, atol=1e-6
        )
        speed = np.hypot(vel[:, 0], vel[:, 1])
        sign = np.where(vel[:, 0] * np.cos(raw_h) + vel[:, 1] * np.sin(raw_h) < 0, -1, 1)
        np.testing.assert_allclose(
            scene.tracks.speed[i][valid], (sign * speed)[valid], rtol=1e-5, atol=1e-5
        )
        assert np.all(scene.tracks.xy[i][~valid] == 0)
        first = t.states[int(np.argmax(valid))]
        assert scene.tracks.length[i] == pytest.approx(first.length)
        assert scene.tracks.width[i] == pytest.approx(first.width)
    # The SDC stands still (speed noise of both signs); others drive.
    sdc = scene.tracks.speed[ref.sdc_track_index][scene.tracks.valid[ref.sdc_track_index]]
    assert np.abs(sdc).max() < 0.01 and (sdc < 0).any() and (sdc > 0).any()
    assert scene.tracks.speed.max() > 10.0


def test_roles(scene, ref):
    assert scene.ego == ref.sdc_track_index == 82
    role = scene.tracks.role
    assert np.flatnonzero(role & ROLE_SDC).tolist() == [82]
    predict = sorted(r.track_index for r in ref.tracks_to_predict)
    assert predict == [42, 43, 72]
    assert np.flatnonzero(role & ROLE_PREDICT).tolist() == predict
    interest = {int(i) for i in ref.objects_of_interest}
    got = {int(scene.tracks.track_id[i]) for i in np.flatnonzero(role & ROLE_INTEREST)}
    assert got == interest == set()  # this scenario names no objects of interest


def ref_features(ref) -> dict[str, list]:
    """Source features per stored kind: [(id, points (K, 2), closed, subtype, speed m/s)]."""
    out: dict[str, list] = {k: [] for k in MAP_KINDS}
    for f in ref.map_features:
        if f.HasField("lane"):
            kind = "bike_lane" if f.lane.type == 3 else "centre"
            pts, closed, sub, spd = f.lane.polyline, False, f.lane.type, f.lane.speed_limit_mph
        elif f.HasField("road_line"):
            kind = "boundary_striped" if f.road_line.type in (0, 1, 4, 5) else "boundary_solid"
            pts, closed, sub, spd = f.road_line.polyline, False, f.road_line.type, 0.0
        elif f.HasField("road_edge"):
            kind, pts, closed, sub, spd = (
                "road_edge",
                f.road_edge.polyline,
                False,
                f.road_edge.type,
                0.0,
            )
        elif f.HasField("crosswalk"):
            kind, pts, closed, sub, spd = "crosswalk", f.crosswalk.polygon, True, 0, 0.0
        elif f.HasField("stop_sign"):
            kind, pts, closed, sub, spd = "stop_sign", [f.stop_sign.position], False, 0, 0.0
        else:
            continue  # speed bump, driveway: not stored
        xy = np.array([[p.x, p.y] for p in pts], np.float64).reshape(-1, 2)
        out[kind].append((f.id, xy, closed, sub, spd * MPH))
    return out


def test_map_features_by_kind(scene, ref):
    assert len(ref.map_features) == 301
    feats = ref_features(ref)
    counts = {k: len(v) for k, v in feats.items()}
    assert counts == {
        "centre": 198, "boundary_solid": 35, "boundary_striped": 24, "road_edge": 28,
        "crosswalk": 4, "stop_sign": 8, "bike_lane": 1,
    }  # fmt: skip
    road = scene.road
    skipped = sum(f.HasField("speed_bump") or f.HasField("driveway") for f in ref.map_features)
    assert skipped == 3 and sum(counts.values()) + skipped == 301
    for kind, items in feats.items():
        k = MAP_KINDS.index(kind)
        rows = np.flatnonzero(road.kind == k)
        assert len(np.unique(road.feature_id[rows])) == len(items), kind
        want_pieces = [p for _, xy, closed, _, _ in items for p in resample_pieces(xy, closed)]
        assert len(rows) == len(want_pieces), kind
        # Pieces in source order, each a resample_pieces piece (to float32 rounding).
        ids = [fid for fid, xy, closed, _, _ in items for _ in resample_pieces(xy, closed)]
        assert road.feature_id[rows].tolist() == ids
        for r, want in zip(rows, want_pieces, strict=True):
            n = int(road.valid[r].sum())
            assert n == len(want)
            np.testing.assert_allclose(road.points[r, :n], want, rtol=1e-6, atol=1e-6)
        subs = [sub for _, xy, closed, sub, _ in items for _ in resample_pieces(xy, closed)]
        assert road.subtype[rows].tolist() == subs
        spd = [s for _, xy, closed, _, s in items for _ in resample_pieces(xy, closed)]
        np.testing.assert_allclose(road.speed_limit[rows], spd, rtol=1e-6)
    assert road.num_polylines == 416
    stops = road.kind == MAP_KINDS.index("stop_sign")
    assert stops.sum() == 8 and np.all(road.valid[stops].sum(1) == 1)


def test_signals(scene, ref):
    sig = scene.signals
    lanes = sorted({ls.lane for d in ref.dynamic_map_states for ls in d.lane_states})
    assert sig.lane_id.tolist() == lanes and len(lanes) == 12
    want = np.zeros((len(lanes), 91), np.int8)
    for t, d in enumerate(ref.dynamic_map_states):
        for ls in d.lane_states:
            want[lanes.index(ls.lane), t] = ls.state
            j = lanes.index(ls.lane)
            assert sig.stop_xy[j].tolist() == pytest.approx(
                [ls.stop_point.x, ls.stop_point.y], rel=1e-6
            )
    assert np.array_equal(sig.state, want)
    assert sorted(np.unique(sig.state).tolist()) == [0, 1, 4]


def test_list_records_directories_and_read_record(womd_file, tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    shutil.copy(womd_file, tmp_path / "a" / "b" / "x.tfrecord-00001-of-00002")
    shutil.copy(womd_file, tmp_path / "a" / "x.tfrecord-00000-of-00002")
    (tmp_path / "a" / "notes.txt").write_text("not a record file")
    refs = list_records("womd", [str(tmp_path)])
    assert [r.path for r in refs] == sorted(r.path for r in refs) and len(refs) == 2
    assert refs[0] == RecordRef("womd", refs[0].path, 0, 0, 952947)
    assert read_record(refs[1]).scene_id == SCENARIO_ID


# ---------------------------------------------------------------------------------------
# Corrupt files name the file and the record.


def test_flipped_payload_byte(womd_file, tmp_path):
    data = bytearray(womd_file.read_bytes())
    data[12 + 5000] ^= 0x10
    bad = tmp_path / "bad.tfrecord"
    bad.write_bytes(bytes(data))
    refs = list_womd_records([str(bad)])  # headers are still fine
    with pytest.raises(RealDataError, match=r"bad\.tfrecord record 0 \(byte offset 0\).*CRC"):
        read_womd_record(refs[0])


def test_truncated_file(womd_file, tmp_path):
    bad = tmp_path / "short.tfrecord"
    bad.write_bytes(womd_file.read_bytes()[:500_000])
    with pytest.raises(RealDataError, match=r"short\.tfrecord record 0 .*truncated"):
        list_womd_records([str(bad)])
    bad.write_bytes(womd_file.read_bytes() + b"\x01\x02\x03")  # a partial second header
    with pytest.raises(RealDataError, match=r"short\.tfrecord record 1 \(byte offset 952963\)"):
        list_womd_records([str(bad)])
    # The file shrank after it was listed.
    refs = list_womd_records([str(womd_file)])
    bad.write_bytes(womd_file.read_bytes()[:-10])
    moved = RecordRef("womd", str(bad), 0, refs[0].offset, refs[0].length)
    with pytest.raises(RealDataError, match=r"short\.tfrecord record 0 .*truncated"):
        read_womd_record(moved)


def test_flipped_length_byte(womd_file, tmp_path):
    data = bytearray(womd_file.read_bytes())
    data[2] ^= 0x01
    bad = tmp_path / "len.tfrecord"
    bad.write_bytes(bytes(data))
    with pytest.raises(RealDataError, match=r"len\.tfrecord record 0 \(byte offset 0\).*CRC"):
        list_womd_records([str(bad)])


def test_missing_path_and_garbage_payload(tmp_path):
    with pytest.raises(RealDataError, match="no such WOMD file"):
        list_womd_records([str(tmp_path / "nope.tfrecord")])
    payload = b"\x12\x05\x08\x01"  # a track field whose length runs past the message
    rec = struct.pack("<Q", len(payload))
    rec += struct.pack("<I", tfr.masked_crc32c(rec)) + payload
    rec += struct.pack("<I", tfr.masked_crc32c(payload))
    bad = tmp_path / "garbage.tfrecord"
    bad.write_bytes(rec)
    refs = list_womd_records([str(bad)])
    with pytest.raises(RealDataError, match=r"garbage\.tfrecord record 0: .*field 2 at byte 0"):
        read_womd_record(refs[0])


# ---------------------------------------------------------------------------------------
# The wire decoder and the CRC on known vectors.


def test_varint_and_fields():
    assert pw.varint(b"\x01", 0) == (1, 1)
    assert pw.varint(b"\xac\x02", 0) == (300, 2)
    assert pw.varint(b"\x00\xff\xff\xff\xff\x0f", 1) == (2**32 - 1, 6)
    neg = b"\xff" * 9 + b"\x01"  # int64 -1
    assert pw.signed64(pw.varint(neg, 0)[0]) == -1
    assert [pw.zigzag(v) for v in (0, 1, 2, 3)] == [0, -1, 1, -2]
    with pytest.raises(pw.WireError, match="byte 0"):
        pw.varint(b"\x80\x80", 0)
    msg = (
        b"\x08\x96\x01"  # 1: varint 150
        + b"\x11" + struct.pack("<d", 2.5)  # 2: double
        + b"\x1a\x03abc"  # 3: bytes
        + b"\x25" + struct.pack("<f", -1.5)  # 4: float
        + b"\x2a\x03\x01\xac\x02"  # 5: packed varints [1, 300]
    )  # fmt: skip
    got = list(pw.fields(msg, 0, len(msg)))
    assert [(n, w) for n, w, _ in got] == [(1, 0), (2, 1), (3, 2), (4, 5), (5, 2)]
    assert got[0][2] == 150
    assert pw.as_double(got[1][2]) == 2.5
    a, b = got[2][2]
    assert msg[a:b] == b"abc"
    assert pw.as_float(got[3][2]) == -1.5
    assert pw.repeated_varints(2, got[4][2], msg) == [1, 300]
    assert pw.repeated_varints(0, 7, msg) == [7]
    with pytest.raises(pw.WireError, match="unsupported wire type 3"):
        list(pw.fields(b"\x0b", 0, 1))


def test_run_of_fixed_stops_at_other_layout():
    dtype, template = pw.fixed_layout_dtype(2, [(1, "d"), (2, "d"), (3, "d")])

    def pt(x: float, y: float) -> bytes:
        xy = b"\x09" + struct.pack("<d", x) + b"\x11" + struct.pack("<d", y)
        return b"\x12\x1b" + xy + b"\x19" + struct.pack("<d", 0.0)

    odd = b"\x12\x12\x09" + struct.pack("<d", 9.0) + b"\x11" + struct.pack("<d", 9.0)  # no z
    buf = pt(1, 2) + pt(3, 4) + odd + pt(5, 6)
    run = pw.run_of_fixed(buf, 0, len(buf), dtype, template)
    assert len(run) == 2 and run["f1"].tolist() == [1.0, 3.0] and run["f2"].tolist() == [2, 4]


def test_crc32c_known_vectors(womd_file):
    assert tfr.crc32c(b"123456789") == 0xE3069283
    assert tfr.crc32c(b"") == 0
    assert tfr.crc32c(bytes(32)) == 0x8A9136AA  # RFC 3720 B.4
    assert tfr.crc32c(b"\xff" * 32) == 0x62A8AB43
    assert tfr.crc32c(bytes(range(32))) == 0x46DD794E
    rng = np.random.default_rng(0)
    for n in (2047, 2048, 2049, 4100, 100_003, 1_000_000):  # the numpy path against the loop
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert tfr.crc32c(data) == tfr._raw_small(data, 0xFFFFFFFF) ^ 0xFFFFFFFF, n
    head = struct.pack("<Q", 952947)
    assert tfr.masked_crc32c(head) == struct.unpack("<I", womd_file.read_bytes()[8:12])[0]
