"""motionlm.realdata.av2 against an independent pandas / json reading of the AV2 fixture.

The fixture (tests/data/av2, see its NOTICE) is one Argoverse 2 scenario: 58 tracks over
110 steps, 71 lane segments, 6 pedestrian crossings, 2 drivable areas.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from motionlm.realdata import RealDataError, RecordRef, list_records, read_record
from motionlm.realdata.av2 import (
    LANE_MARK_TYPES,
    LANE_TYPES,
    av2_track_id,
    list_av2_records,
    read_av2_record,
)
from motionlm.realdata.polylines import POINT_SPACING, POLYLINE_POINTS
from motionlm.scene import (
    AGENT_TYPES,
    DRIVER_LABELS,
    MAP_KINDS,
    ROLE_FOCAL,
    ROLE_PREDICT,
    ROLE_SDC,
)

SID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
AV2_DIR = Path(__file__).parent / "data" / "av2" / SID
PARQUET = AV2_DIR / f"scenario_{SID}.parquet"
MAP_JSON = AV2_DIR / f"log_map_archive_{SID}.json"


@pytest.fixture(scope="module")
def raw() -> pd.DataFrame:
    return pd.read_parquet(PARQUET)


@pytest.fixture(scope="module")
def raw_map() -> dict:
    return json.loads(MAP_JSON.read_text())


@pytest.fixture(scope="module")
def scene():
    return read_av2_record(RecordRef("av2", str(AV2_DIR)))


def _index(scene, track: str) -> int:
    return int(np.flatnonzero(scene.tracks.track_id == av2_track_id(track))[0])


def _kind(name: str) -> int:
    return MAP_KINDS.index(name)


def _pts(points: list[dict]) -> np.ndarray:
    return np.array([[p["x"], p["y"]] for p in points], np.float64)


# ---- tracks ------------------------------------------------------------------------------


def test_scene_header(scene, raw):
    assert scene.env == "av2" and scene.scene_id == SID == raw.scenario_id.iloc[0]
    assert scene.dt == pytest.approx(0.1) and scene.seed == 0 and scene.signals is None
    assert scene.tracks.num_steps == 110 == int(raw.num_timestamps.iloc[0])
    assert scene.current_step == 49 == int(raw.timestep[raw.observed].max())
    assert scene.tracks.num_agents == 58 == raw.track_id.nunique()
    assert (scene.tracks.driver == DRIVER_LABELS.index("logged")).all()
    assert not scene.tracks.crashed.any() and scene.tracks.on_road.all()


def test_agent_counts_and_valid_steps_by_type(scene, raw):
    raw_types = raw.groupby("object_type").track_id.nunique().to_dict()
    assert raw_types == {
        "background": 2,
        "pedestrian": 12,
        "riderless_bicycle": 4,
        "static": 8,
        "vehicle": 32,
    }
    ours = {t: int((scene.tracks.agent_type == i).sum()) for i, t in enumerate(AGENT_TYPES)}
    assert ours == {"car": 32, "truck": 0, "other": 10, "pedestrian": 12, "cyclist": 4}
    rows = raw.groupby("object_type").size().to_dict()
    steps = {
        t: int(scene.tracks.valid[scene.tracks.agent_type == i].sum())
        for i, t in enumerate(AGENT_TYPES)
    }
    assert steps["car"] == rows["vehicle"] == 1774
    assert steps["pedestrian"] == rows["pedestrian"] == 329
    assert steps["cyclist"] == rows["riderless_bicycle"] == 142
    assert steps["other"] == rows["static"] + rows["background"] == 189
    # Per track: valid exactly at the timesteps that have a row.
    for tid, g in raw.groupby("track_id"):
        a = _index(scene, tid)
        assert np.flatnonzero(scene.tracks.valid[a]).tolist() == sorted(g.timestep.tolist())


def test_sizes_by_type(scene):
    tr = scene.tracks
    car = tr.agent_type == AGENT_TYPES.index("car")
    ped = tr.agent_type == AGENT_TYPES.index("pedestrian")
    cyc = tr.agent_type == AGENT_TYPES.index("cyclist")
    oth = tr.agent_type == AGENT_TYPES.index("other")
    assert (tr.length[car] == 4.0).all() and (tr.width[car] == 2.0).all()
    assert (tr.length[ped] == 0.5).all() and (tr.width[ped] == 0.5).all()
    assert (tr.length[cyc] == 2.0).all() and np.allclose(tr.width[cyc], 0.7)
    assert (tr.length[oth] == 1.0).all() and (tr.width[oth] == 1.0).all()


def test_focal_track_states_match_the_parquet(scene, raw):
    focal = raw.focal_track_id.iloc[0]
    assert focal == "138951"
    g = raw[raw.track_id == focal].sort_values("timestep")
    a = _index(scene, focal)
    t = g.timestep.to_numpy()
    assert len(t) == 110
    want = g[["position_x", "position_y"]].to_numpy()
    got = scene.tracks.xy[a, t].astype(np.float64)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=0)
    dh = np.angle(np.exp(1j * (scene.tracks.heading[a, t] - g.heading.to_numpy())))
    assert np.abs(dh).max() < 1e-5
    v = np.hypot(g.velocity_x, g.velocity_y).to_numpy()
    np.testing.assert_allclose(np.abs(scene.tracks.speed[a, t]), v, rtol=1e-5, atol=1e-6)


def test_speed_sign_follows_heading(scene, raw):
    along = raw.velocity_x * np.cos(raw.heading) + raw.velocity_y * np.sin(raw.heading)
    a = np.array([_index(scene, t) for t in raw.track_id])
    speed = scene.tracks.speed[a, raw.timestep.to_numpy()]
    np.testing.assert_array_equal(speed < 0, along.to_numpy() < 0)
    assert (along < 0).sum() > 0  # the fixture has rows moving against their heading


def test_ego_and_roles(scene, raw):
    tr = scene.tracks
    assert scene.ego == _index(scene, "AV") and tr.track_id[scene.ego] == -1
    assert tr.role[scene.ego] == ROLE_SDC  # the AV is unscored (category 1) here
    assert (tr.role & ROLE_SDC).sum() == 1
    focal = _index(scene, "138951")
    assert tr.role[focal] == ROLE_FOCAL | ROLE_PREDICT
    assert np.flatnonzero(tr.role & ROLE_FOCAL).tolist() == [focal]
    scored = raw[raw.object_category >= 2].track_id.unique()
    assert sorted(scored) == ["138951", "139344"]
    assert sorted(np.flatnonzero(tr.role & ROLE_PREDICT).tolist()) == sorted(
        _index(scene, t) for t in scored
    )
    # Integer ids keep their value.
    assert sorted(tr.track_id[tr.track_id >= 0].tolist()) == sorted(
        int(t) for t in raw.track_id.unique() if t != "AV"
    )


def test_track_ids():
    assert av2_track_id("138902") == 138902 and av2_track_id("AV") == -1
    other = av2_track_id("parked-7")
    assert other < -1 and other == av2_track_id("parked-7")
    assert av2_track_id("99999999999") < -1  # beyond int32: named, not truncated


# ---- map ---------------------------------------------------------------------------------


def _line_starts(road, kind: int) -> list[int]:
    """Piece indices that begin a source polyline of `kind` (pieces of one line share ends)."""
    idx = np.flatnonzero(road.kind == kind)
    starts = []
    for j, m in enumerate(idx):
        if j == 0 or road.feature_id[idx[j - 1]] != road.feature_id[m] or idx[j - 1] != m - 1:
            starts.append(m)
            continue
        prev = road.points[m - 1][road.valid[m - 1]][-1]
        if not np.array_equal(prev, road.points[m, 0]):
            starts.append(m)
    return starts


def _lines(road, kind: int) -> list[np.ndarray]:
    """The resampled source polylines of `kind`, pieces joined."""
    idx = np.flatnonzero(road.kind == kind).tolist()
    pos = [idx.index(m) for m in _line_starts(road, kind)]
    out = []
    for s, e in zip(pos, [*pos[1:], len(idx)], strict=True):
        parts = [road.points[m][road.valid[m]] for m in idx[s:e]]
        out.append(np.concatenate([parts[0]] + [p[1:] for p in parts[1:]]).astype(np.float64))
    return out


def _off_line(q: np.ndarray, line: np.ndarray) -> np.ndarray:
    """(N,) distance of each point q (N, 2) to the polyline `line` (K, 2)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    t = ((q[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12)
    near = a + np.clip(t, 0, 1)[..., None] * ab
    return np.linalg.norm(q[:, None] - near, axis=-1).min(axis=1)


def test_map_features_by_kind(scene, raw_map):
    road = scene.road
    lanes, xings, areas = (
        raw_map["lane_segments"],
        raw_map["pedestrian_crossings"],
        raw_map["drivable_areas"],
    )
    assert (len(lanes), len(xings), len(areas)) == (71, 6, 2)
    ids = {k: set(road.feature_id[road.kind == _kind(k)].tolist()) for k in MAP_KINDS}
    bike = {int(k) for k, v in lanes.items() if v["lane_type"] == "BIKE"}
    other = {int(k) for k, v in lanes.items() if v["lane_type"] != "BIKE"}
    assert (len(bike), len(other)) == (37, 34)
    assert ids["bike_lane"] == bike and ids["centre"] == other
    assert ids["crosswalk"] == {int(k) for k in xings}
    assert ids["road_edge"] == {int(k) for k in areas}
    assert ids["stop_sign"] == set()
    counts = {k: int((road.kind == _kind(k)).sum()) for k in MAP_KINDS}
    assert counts == {
        "centre": 38,
        "boundary_solid": 15,
        "boundary_striped": 23,
        "road_edge": 24,
        "crosswalk": 6,
        "stop_sign": 0,
        "bike_lane": 37,
    }
    assert (road.speed_limit == 0).all()
    for k in ("centre", "bike_lane"):
        sub = road.subtype[road.kind == _kind(k)]
        fid = road.feature_id[road.kind == _kind(k)]
        for s, f in zip(sub, fid, strict=True):
            assert LANE_TYPES[s] == lanes[str(f)]["lane_type"]


def test_pieces_follow_the_raw_polylines(scene, raw_map):
    road = scene.road
    assert road.points.shape[1] == POLYLINE_POINTS
    n = road.valid.sum(axis=1)
    assert n.min() >= 2 and n.max() <= POLYLINE_POINTS
    for m in range(road.num_polylines):
        step = np.linalg.norm(np.diff(road.points[m][road.valid[m]], axis=0), axis=1)
        assert step.max() <= POINT_SPACING + 1e-3
    lanes = dict(sorted(raw_map["lane_segments"].items(), key=lambda kv: int(kv[0])))
    for k in ("centre", "bike_lane"):
        want = [
            _pts(v["centerline"])
            for v in lanes.values()
            if (v["lane_type"] == "BIKE") == (k == "bike_lane")
        ]
        got = _lines(road, _kind(k))
        assert len(got) == len(want)
        for g, w in zip(got, want, strict=True):
            assert np.abs(g[0] - w[0]).max() < 1e-3 and np.abs(g[-1] - w[-1]).max() < 1e-3
            raw_len = np.linalg.norm(np.diff(w, axis=0), axis=1).sum()
            our_len = np.linalg.norm(np.diff(g, axis=0), axis=1).sum()
            assert 0.95 * raw_len <= our_len <= raw_len + 1e-3  # chords cut curves short
            assert _off_line(g, w).max() < 1e-3  # every resampled point lies on the raw line
    # Crossings: closed polygons edge1 -> reversed edge2.
    xings = dict(sorted(raw_map["pedestrian_crossings"].items(), key=lambda kv: int(kv[0])))
    for g, w in zip(_lines(road, _kind("crosswalk")), xings.values(), strict=True):
        e1, e2 = _pts(w["edge1"]), _pts(w["edge2"])
        assert np.abs(g[0] - e1[0]).max() < 1e-3 and np.abs(g[-1] - e1[0]).max() < 1e-3
        ring = np.vstack([e1, e2[::-1], e1[:1]])
        perim = np.linalg.norm(np.diff(ring, axis=0), axis=1).sum()
        assert 0.8 * perim <= np.linalg.norm(np.diff(g, axis=0), axis=1).sum() <= perim + 1e-3
        assert _off_line(g, ring).max() < 1e-3
    # Drivable areas: closed rings.
    areas = dict(sorted(raw_map["drivable_areas"].items(), key=lambda kv: int(kv[0])))
    got = _lines(road, _kind("road_edge"))
    assert len(got) == 2
    for g, w in zip(got, areas.values(), strict=True):
        ring = _pts(w["area_boundary"])
        assert np.abs(g[0] - ring[0]).max() < 1e-3 and np.abs(g[-1] - ring[0]).max() < 1e-3
        assert _off_line(g, np.vstack([ring, ring[:1]])).max() < 1e-3


def test_boundaries_by_mark_type(scene, raw_map):
    road = scene.road
    lanes = dict(sorted(raw_map["lane_segments"].items(), key=lambda kv: int(kv[0])))
    marked = []  # distinct painted boundaries, first lane wins (either direction)
    seen = set()
    for lid, v in lanes.items():
        for side in ("left", "right"):
            mark = v[f"{side}_lane_mark_type"]
            if mark in ("NONE", "UNKNOWN"):
                continue
            key = tuple((round(p["x"], 2), round(p["y"], 2)) for p in v[f"{side}_lane_boundary"])
            if key in seen or key[::-1] in seen:
                continue
            seen.add(key)
            marked.append((int(lid), mark, _pts(v[f"{side}_lane_boundary"])))
    assert len(marked) == 37  # of 50 painted lane sides
    got = []
    for k in ("boundary_solid", "boundary_striped"):
        for m, line in zip(_line_starts(road, _kind(k)), _lines(road, _kind(k)), strict=True):
            got.append((int(road.feature_id[m]), LANE_MARK_TYPES[road.subtype[m]], k, line))
    assert len(got) == 37
    for fid, mark, line in marked:
        hit = [g for g in got if g[0] == fid and g[1] == mark and np.allclose(g[3][0], line[0])]
        assert len(hit) == 1, (fid, mark)
        _, _, kind, ours = hit[0]
        assert np.abs(ours[-1] - line[-1]).max() < 1e-3
        assert kind == ("boundary_striped" if mark.startswith("DASHED") else "boundary_solid")
    marks = {g[1] for g in got}
    assert marks == {"DASHED_YELLOW", "SOLID_WHITE", "DASHED_WHITE", "DOUBLE_SOLID_YELLOW"}


# ---- listing -----------------------------------------------------------------------------


def test_list_records(tmp_path):
    split = tmp_path / "val"
    for sub in ("b/" + SID, "a/" + SID):
        shutil.copytree(AV2_DIR, split / sub)
    (split / "empty").mkdir()
    refs = list_av2_records([str(split)])
    assert [Path(r.path).relative_to(split).as_posix() for r in refs] == [
        f"a/{SID}",
        f"b/{SID}",
    ]
    assert list_records("av2", [str(AV2_DIR)]) == [RecordRef("av2", str(AV2_DIR))]
    assert list_av2_records([str(PARQUET)]) == [RecordRef("av2", str(AV2_DIR))]
    with pytest.raises(RealDataError, match="no such"):
        list_av2_records([str(tmp_path / "missing")])
    with pytest.raises(RealDataError, match="holds no AV2 scenario"):
        list_av2_records([str(split / "empty")])
    scene = read_record(refs[0])
    assert scene.tracks.num_agents == 58


# ---- bad input ---------------------------------------------------------------------------


def _copy(tmp_path: Path) -> Path:
    folder = tmp_path / SID
    shutil.copytree(AV2_DIR, folder)
    for f in folder.iterdir():
        f.chmod(0o644)
    return folder


def test_missing_map_file(tmp_path):
    folder = _copy(tmp_path)
    (folder / MAP_JSON.name).unlink()
    with pytest.raises(RealDataError, match=f"{folder}.*log_map_archive_{SID}.json"):
        read_av2_record(RecordRef("av2", str(folder)))


def test_nan_position_names_the_track(tmp_path):
    folder = _copy(tmp_path)
    table = pq.read_table(folder / PARQUET.name)
    x = table.column("position_x").to_numpy().copy()
    tid = table.column("track_id").to_pylist()
    row = tid.index("139344")
    x[row + 3] = np.nan
    table = table.set_column(table.schema.get_field_index("position_x"), "position_x", pa.array(x))
    pq.write_table(table, folder / PARQUET.name)
    with pytest.raises(RealDataError, match=r"position_x.*track 139344") as e:
        read_av2_record(RecordRef("av2", str(folder)))
    assert PARQUET.name in str(e.value)


def test_corrupt_parquet_names_the_file(tmp_path):
    folder = _copy(tmp_path)
    path = folder / PARQUET.name
    data = bytearray(path.read_bytes())
    data[-200:] = b"\xff" * 200  # the footer (schema and column offsets) and its magic
    path.write_bytes(bytes(data))
    with pytest.raises(RealDataError, match=f"{path}.*unreadable parquet"):
        read_av2_record(RecordRef("av2", str(folder)))


def test_missing_column_names_it(tmp_path):
    folder = _copy(tmp_path)
    path = folder / PARQUET.name
    pq.write_table(pq.read_table(path).drop_columns(["heading"]), path)
    with pytest.raises(RealDataError, match=f"{path}.*missing column.*heading"):
        read_av2_record(RecordRef("av2", str(folder)))


def test_bad_map_field_names_the_lane(tmp_path, raw_map):
    folder = _copy(tmp_path)
    bad = json.loads(json.dumps(raw_map))
    lane = sorted(bad["lane_segments"])[0]
    del bad["lane_segments"][lane]["centerline"]
    (folder / MAP_JSON.name).write_text(json.dumps(bad))
    with pytest.raises(RealDataError, match=f"lane segment {lane} has no field 'centerline'"):
        read_av2_record(RecordRef("av2", str(folder)))
