"""Argoverse 2 motion-forecasting scenarios -> `motionlm.scene.Scene`.

    refs = list_av2_records(["av2/val"])     # one RecordRef per scenario folder, sorted
    scene = read_av2_record(refs[0])         # Scene(env="av2", 110 steps, current_step 49)

A record is one scenario folder, `<id>/scenario_<id>.parquet` (one row per track and
timestep) beside `<id>/log_map_archive_<id>.json` (the local vector map), as the dataset is
distributed. The parquet is read with pyarrow (imported inside `read_av2_record`, so
importing motionlm stays light), the map with json.

Tracks: one agent per `track_id`, in the order the file first lists them; `Scene.ego` is the
"AV" track. The scenario keeps its native length (`num_timestamps`, normally 110 steps at
10 Hz: 5 s observed + 6 s future); `current_step` is the last observed timestep (49).
A step is valid where the track has a row. Per agent:
- `speed` = the norm of the logged velocity, negative when the velocity points against the
  heading (reversing);
- `crashed` False and `on_road` True everywhere: a log records neither, and a logged agent is
  taken to drive where it may (off-road steps are not derived from the map here);
- `length` / `width`: AV2 has no box sizes, so `TYPE_SIZES` gives per-type defaults;
- `track_id` int32: an all-digit id (AV2's usual "138902") is its value; any other id ("AV"
  and any non-numeric string) maps to a negative id, -1 for "AV" and
  -(2 + crc32(id) mod (2**31 - 3)) otherwise, stable across runs and machines;
- `role`: ROLE_SDC for "AV", ROLE_PREDICT for scored tracks (object_category >= 2), ROLE_FOCAL
  for the focal track (category 3, and `focal_track_id`).

Map (each polyline resampled as `motionlm.realdata.polylines.resample_pieces` does, all in one
`resample_batch` pass; feature_id the AV2 id; speed_limit 0 = unknown: AV2 maps have none):
- a lane segment's centre line -> "centre" ("bike_lane" for BIKE lanes; VEHICLE and BUS
  lanes are "centre"), subtype = index of its lane_type in `LANE_TYPES`;
- its left and right boundaries -> by mark type (`MARK_KINDS`): solid, double solid and the
  mixed dashed/solid marks -> "boundary_solid" (mixed marks may not be crossed from one side,
  so the conservative kind; the subtype keeps the exact type); dashed and double dashed ->
  "boundary_striped"; NONE and UNKNOWN (no paint) -> skipped. subtype = index of the mark
  type in `LANE_MARK_TYPES`, feature_id = the lane's id. A boundary two neighbouring lanes
  share (the same points, either direction) is kept once, with the first lane's id (lanes
  in id order);
- a drivable area's `area_boundary` -> "road_edge" (closed polygon; AV2 has no road-edge
  lines, the drivable surface's outline is the edge);
- a pedestrian crossing -> "crosswalk": the closed polygon edge1 then edge2 reversed.
AV2 maps have no stop signs and no traffic lights: `Scene.signals` is None.
"""

from __future__ import annotations

import json
import os
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from motionlm.realdata import RealDataError, RecordRef
from motionlm.realdata.polylines import resample_batch
from motionlm.scene import (
    AGENT_TYPES,
    DRIVER_LABELS,
    MAP_KINDS,
    ROLE_FOCAL,
    ROLE_PREDICT,
    ROLE_SDC,
    AgentTracks,
    RoadMap,
    Scene,
    SceneError,
    wrap_angle,
)

DT = 0.1  # seconds between AV2 timesteps (10 Hz)
AV_TRACK = "AV"  # the logging vehicle's track_id
AV_TRACK_ID = -1  # its int32 track id

# AV2's ObjectType values -> AGENT_TYPES.
OBJECT_TYPES: dict[str, str] = {
    "vehicle": "car",
    "bus": "truck",
    "pedestrian": "pedestrian",
    "cyclist": "cyclist",
    "motorcyclist": "cyclist",
    "riderless_bicycle": "cyclist",
    "static": "other",
    "background": "other",
    "construction": "other",
    "unknown": "other",
}
OTHER_TYPE = "other"  # an object_type not listed above

# (length, width) in metres per AV2 object_type; the log has no boxes.
TYPE_SIZES: dict[str, tuple[float, float]] = {
    "vehicle": (4.0, 2.0),  # the av2 package's scenario visualiser
    "cyclist": (2.0, 0.7),  # the same visualiser (it draws motorcyclists alike)
    "motorcyclist": (2.0, 0.7),
    "riderless_bicycle": (2.0, 0.7),  # a bicycle is a bicycle, ridden or not
    "bus": (12.0, 2.5),  # a rigid city bus (12 m; 2.5 m is under the 2.55-2.6 m legal widths)
    "pedestrian": (0.5, 0.5),  # a walking person's footprint
}
DEFAULT_SIZE = (1.0, 1.0)  # static, background, construction, unknown: size not known

# AV2 LaneType and LaneMarkType values (the av2 package's map enums); the index is the
# RoadMap.subtype. Append only.
LANE_TYPES: tuple[str, ...] = ("VEHICLE", "BIKE", "BUS")
LANE_MARK_TYPES: tuple[str, ...] = (
    "NONE",
    "UNKNOWN",
    "SOLID_WHITE",
    "SOLID_YELLOW",
    "SOLID_BLUE",
    "DOUBLE_SOLID_WHITE",
    "DOUBLE_SOLID_YELLOW",
    "DASHED_WHITE",
    "DASHED_YELLOW",
    "DOUBLE_DASH_WHITE",
    "DOUBLE_DASH_YELLOW",
    "DASH_SOLID_WHITE",
    "DASH_SOLID_YELLOW",
    "SOLID_DASH_WHITE",
    "SOLID_DASH_YELLOW",
)
# mark type -> MAP_KINDS name; None: no painted line, not stored.
MARK_KINDS: dict[str, str | None] = {
    "NONE": None,
    "UNKNOWN": None,
    "SOLID_WHITE": "boundary_solid",
    "SOLID_YELLOW": "boundary_solid",
    "SOLID_BLUE": "boundary_solid",
    "DOUBLE_SOLID_WHITE": "boundary_solid",
    "DOUBLE_SOLID_YELLOW": "boundary_solid",
    "DASHED_WHITE": "boundary_striped",
    "DASHED_YELLOW": "boundary_striped",
    "DOUBLE_DASH_WHITE": "boundary_striped",
    "DOUBLE_DASH_YELLOW": "boundary_striped",
    "DASH_SOLID_WHITE": "boundary_solid",
    "DASH_SOLID_YELLOW": "boundary_solid",
    "SOLID_DASH_WHITE": "boundary_solid",
    "SOLID_DASH_YELLOW": "boundary_solid",
}

COLUMNS: tuple[str, ...] = (
    "scenario_id",
    "track_id",
    "object_type",
    "object_category",
    "focal_track_id",
    "num_timestamps",
    "timestep",
    "observed",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
)
_FLOAT_COLUMNS = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")

_KIND = {name: np.int8(i) for i, name in enumerate(MAP_KINDS)}
_TYPE = {name: np.int8(i) for i, name in enumerate(AGENT_TYPES)}
_LOGGED = np.int8(DRIVER_LABELS.index("logged"))


def _is_scenario_file(name: str) -> bool:
    return name.startswith("scenario_") and name.endswith(".parquet")


def list_av2_records(paths: list[str]) -> list[RecordRef]:
    """One RecordRef per scenario folder under `paths`, sorted by folder path.

    A path may be a scenario folder (it holds a `scenario_*.parquet`), a split folder (or any
    folder above scenario folders: searched recursively), or a scenario's parquet file (its
    folder is the record). Raises RealDataError for a path that does not exist or holds no
    scenario."""
    found: set[str] = set()
    for p in paths:
        path = Path(p)
        if path.is_file():
            if not _is_scenario_file(path.name):
                raise RealDataError(f"{path}: not an AV2 scenario_*.parquet file or folder")
            found.add(str(path.parent))
            continue
        if not path.is_dir():
            raise RealDataError(f"{path}: no such AV2 scenario file or folder")
        here = 0
        for root, dirs, files in os.walk(path):
            if any(_is_scenario_file(f) for f in files):
                found.add(root)
                here += 1
                dirs[:] = []  # a scenario folder holds no further scenarios
            else:
                dirs.sort()
        if not here:
            raise RealDataError(f"{path}: holds no AV2 scenario folder (scenario_*.parquet)")
    return [RecordRef(format="av2", path=f) for f in sorted(found)]


def _scenario_files(folder: Path) -> tuple[Path, Path]:
    """The scenario's parquet and map json; RealDataError if either is missing."""
    if not folder.is_dir():
        raise RealDataError(f"{folder}: AV2 scenario folder does not exist")
    parquet = folder / f"scenario_{folder.name}.parquet"
    if not parquet.is_file():
        found = sorted(folder.glob("scenario_*.parquet"))
        if len(found) != 1:
            raise RealDataError(
                f"{folder}: expected one scenario_*.parquet (scenario_{folder.name}.parquet), "
                f"found {len(found)}"
            )
        parquet = found[0]
    sid = parquet.stem[len("scenario_") :]
    map_json = folder / f"log_map_archive_{sid}.json"
    if not map_json.is_file():
        found = sorted(folder.glob("log_map_archive_*.json"))
        if len(found) != 1:
            raise RealDataError(
                f"{folder}: map file {map_json.name} is missing "
                f"(found {len(found)} log_map_archive_*.json)"
            )
        map_json = found[0]
    return parquet, map_json


def av2_track_id(track_id: str) -> int:
    """The int32 id of an AV2 track id string (see the module docstring)."""
    if track_id == AV_TRACK:
        return AV_TRACK_ID
    if track_id.isascii() and track_id.isdigit() and int(track_id) < 2**31:
        return int(track_id)
    return -(2 + zlib.crc32(track_id.encode()) % (2**31 - 3))


def _read_table(parquet: Path) -> Any:
    """The COLUMNS of the scenario parquet as a pyarrow Table (the file is parsed once; its
    schema is consulted only to explain a failure)."""
    import pyarrow.parquet as pq

    try:
        return pq.read_table(parquet, columns=list(COLUMNS), use_threads=False)
    except Exception as e:  # pyarrow raises ArrowInvalid / OSError / ... on a bad file
        error = e
    try:
        names = pq.read_schema(parquet).names
    except Exception:
        names = None
    missing = [c for c in COLUMNS if names is not None and c not in names]
    if missing:
        raise RealDataError(f"{parquet}: missing column(s) {', '.join(missing)}") from error
    raise RealDataError(f"{parquet}: unreadable parquet file ({error})") from error


def _column(table: Any, name: str, parquet: Path, dtype: Any) -> np.ndarray:
    col = table.column(name)
    if col.null_count:
        raise RealDataError(f"{parquet}: column {name} has {col.null_count} null value(s)")
    try:
        return np.asarray(col.to_numpy(), dtype=dtype)
    except (TypeError, ValueError) as e:
        raise RealDataError(f"{parquet}: column {name} is not {np.dtype(dtype).name} ({e})") from e


def _read_tracks(parquet: Path) -> tuple[str, AgentTracks, int, int]:
    """(scenario_id, tracks, ego index, current step) of one scenario parquet."""
    import pyarrow.compute as pc

    table = _read_table(parquet)
    if table.num_rows == 0:
        raise RealDataError(f"{parquet}: no rows")
    for name in ("scenario_id", "track_id", "object_type", "focal_track_id"):
        if table.column(name).null_count:
            raise RealDataError(f"{parquet}: column {name} has null values")
    enc = pc.dictionary_encode(table.column("track_id")).combine_chunks()
    names = [str(s) for s in enc.dictionary.to_pylist()]  # first-appearance order
    agent = np.asarray(enc.indices.to_numpy(), np.int64)  # (R,) row -> agent
    A = len(names)
    ts = _column(table, "timestep", parquet, np.int64)
    n_ts = np.unique(_column(table, "num_timestamps", parquet, np.int64))
    if len(n_ts) != 1 or n_ts[0] <= 0:
        raise RealDataError(f"{parquet}: column num_timestamps is not one positive value: {n_ts}")
    T = int(n_ts[0])
    if ts.min() < 0 or ts.max() >= T:
        raise RealDataError(
            f"{parquet}: column timestep has values {ts.min()}..{ts.max()} outside "
            f"0..{T - 1} (num_timestamps {T})"
        )
    flat = agent * T + ts
    if len(np.unique(flat)) != len(flat):
        dup = np.flatnonzero(np.bincount(flat) > 1)[0]
        raise RealDataError(
            f"{parquet}: track {names[dup // T]} has more than one row at timestep {dup % T}"
        )
    cols = {c: _column(table, c, parquet, np.float64) for c in _FLOAT_COLUMNS}
    for c, v in cols.items():
        bad = ~np.isfinite(v)
        if bad.any():
            r = int(np.flatnonzero(bad)[0])
            raise RealDataError(
                f"{parquet}: column {c} is not finite (track {names[agent[r]]}, "
                f"timestep {ts[r]}; {int(bad.sum())} row(s))"
            )
    observed = _column(table, "observed", parquet, bool)
    if not observed.any():
        raise RealDataError(f"{parquet}: column observed is False in every row")
    current = int(ts[observed].max())

    valid = np.zeros(A * T, bool)
    valid[flat] = True
    xy = np.zeros((A * T, 2), np.float32)
    xy[flat, 0] = cols["position_x"]
    xy[flat, 1] = cols["position_y"]
    h = wrap_angle(cols["heading"])
    heading = np.zeros(A * T, np.float32)
    heading[flat] = h
    vx, vy = cols["velocity_x"], cols["velocity_y"]
    along = vx * np.cos(h) + vy * np.sin(h)
    speed = np.zeros(A * T, np.float32)
    speed[flat] = np.where(along < 0, -1.0, 1.0) * np.hypot(vx, vy)

    first = np.full(A, len(agent), np.int64)  # first row of each agent
    np.minimum.at(first, agent, np.arange(len(agent)))
    otype = table.column("object_type").take(first).to_pylist()
    category = np.zeros(A, np.int64)
    np.maximum.at(category, agent, _column(table, "object_category", parquet, np.int64))
    focal_ids = set(pc.unique(table.column("focal_track_id")).to_pylist())

    role = np.zeros(A, np.uint8)
    role[category >= 2] |= ROLE_PREDICT
    role[category == 3] |= ROLE_FOCAL
    for a, n in enumerate(names):
        if n in focal_ids:
            role[a] |= ROLE_FOCAL
    if AV_TRACK not in names:
        raise RealDataError(f"{parquet}: no {AV_TRACK!r} track (the logging vehicle)")
    ego = names.index(AV_TRACK)
    role[ego] |= ROLE_SDC

    track_id = np.asarray([av2_track_id(n) for n in names], np.int64)
    if len(np.unique(track_id)) != A:
        raise RealDataError(f"{parquet}: column track_id has ids that map to the same int32 id")
    sizes = np.asarray([TYPE_SIZES.get(t, DEFAULT_SIZE) for t in otype], np.float32)
    tracks = AgentTracks(
        xy=xy.reshape(A, T, 2),
        heading=heading.reshape(A, T),
        speed=speed.reshape(A, T),
        valid=valid.reshape(A, T),
        crashed=np.zeros((A, T), bool),
        on_road=np.ones((A, T), bool),
        length=sizes[:, 0].copy(),
        width=sizes[:, 1].copy(),
        agent_type=np.asarray([_TYPE[OBJECT_TYPES.get(t, OTHER_TYPE)] for t in otype], np.int8),
        driver=np.full(A, _LOGGED, np.int8),
        track_id=track_id.astype(np.int32),
        role=role,
    )
    sid = str(table.column("scenario_id")[0].as_py())
    return sid, tracks, ego, current


def _xy(points: Any, where: str, map_json: Path) -> np.ndarray:
    """(K, 2) float64 from AV2's [{"x":, "y":, "z":}, ...] (finiteness: `_read_map`)."""
    try:
        xy = np.asarray([(p["x"], p["y"]) for p in points], np.float64).reshape(-1, 2)
    except (KeyError, TypeError, ValueError) as e:
        raise RealDataError(f"{map_json}: {where} is not a list of x/y points ({e})") from e
    return xy


def _field(obj: dict, key: str, where: str, map_json: Path) -> Any:
    try:
        return obj[key]
    except (KeyError, TypeError):
        raise RealDataError(f"{map_json}: {where} has no field {key!r}") from None


def _read_map(map_json: Path) -> RoadMap:
    try:
        with open(map_json, encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RealDataError(f"{map_json}: unreadable map json ({e})") from e
    if not isinstance(data, dict):
        raise RealDataError(f"{map_json}: map json is not an object")
    lanes = _field(data, "lane_segments", "the map", map_json)
    areas = _field(data, "drivable_areas", "the map", map_json)
    crossings = _field(data, "pedestrian_crossings", "the map", map_json)

    lines: list[np.ndarray] = []  # source polylines, (K, 2) each
    closes: list[bool] = []
    meta: list[tuple[np.int8, int, int]] = []  # (kind, feature id, subtype) per source line
    wheres: list[str] = []  # what each source line is, for error messages

    def add(
        xy: np.ndarray, kind: str, fid: int, sub: int, where: str, closed: bool = False
    ) -> None:
        lines.append(xy)
        wheres.append(where)
        closes.append(closed)
        meta.append((_KIND[kind], fid, sub))

    def ordered(table: Any, what: str) -> list[tuple[int, dict]]:
        if not isinstance(table, dict):
            raise RealDataError(f"{map_json}: {what} is not an object of id -> feature")
        try:
            return sorted((int(k), v) for k, v in table.items())
        except ValueError as e:
            raise RealDataError(f"{map_json}: {what} has a non-integer id ({e})") from e

    seen: set[bytes] = set()
    for fid, lane in ordered(lanes, "lane_segments"):
        where = f"lane segment {fid}"
        lane_type = _field(lane, "lane_type", where, map_json)
        if lane_type not in LANE_TYPES:
            raise RealDataError(f"{map_json}: {where} has an unknown lane_type {lane_type!r}")
        centre = _xy(_field(lane, "centerline", where, map_json), f"{where} centerline", map_json)
        add(
            centre,
            "bike_lane" if lane_type == "BIKE" else "centre",
            fid,
            LANE_TYPES.index(lane_type),
            f"{where} centerline",
        )
        for side in ("left", "right"):
            mark = _field(lane, f"{side}_lane_mark_type", where, map_json)
            if mark not in MARK_KINDS:
                raise RealDataError(
                    f"{map_json}: {where} has an unknown {side}_lane_mark_type {mark!r}"
                )
            kind = MARK_KINDS[mark]
            if kind is None:
                continue
            key = f"{where} {side}_lane_boundary"
            line = _xy(_field(lane, f"{side}_lane_boundary", where, map_json), key, map_json)
            if np.isfinite(line).all():  # (a non-finite line is reported below)
                cm = np.round(line * 100).astype(np.int64)  # centimetres
                fwd, back = cm.tobytes(), cm[::-1].copy().tobytes()
                if fwd in seen or back in seen:
                    continue  # the neighbouring lane's boundary, already stored
                seen.add(fwd)
            add(line, kind, fid, LANE_MARK_TYPES.index(mark), key)
    for fid, area in ordered(areas, "drivable_areas"):
        where = f"drivable area {fid}"
        ring = _xy(
            _field(area, "area_boundary", where, map_json), f"{where} area_boundary", map_json
        )
        add(ring, "road_edge", fid, 0, f"{where} area_boundary", closed=True)
    for fid, xing in ordered(crossings, "pedestrian_crossings"):
        where = f"pedestrian crossing {fid}"
        e1 = _xy(_field(xing, "edge1", where, map_json), f"{where} edge1", map_json)
        e2 = _xy(_field(xing, "edge2", where, map_json), f"{where} edge2", map_json)
        add(np.concatenate([e1, e2[::-1]]), "crosswalk", fid, 0, f"{where} edges", closed=True)

    if lines and not np.isfinite(np.concatenate(lines)).all():
        bad = next(w for w, x in zip(wheres, lines, strict=True) if not np.isfinite(x).all())
        raise RealDataError(f"{map_json}: {bad} has a non-finite point")
    pts, valid, src = resample_batch(lines, closes)
    M = len(src)
    info = np.asarray(meta, np.int64).reshape(-1, 3)[src]  # (M, 3)
    return RoadMap(
        points=pts,
        valid=valid,
        kind=info[:, 0].astype(np.int8),
        speed_limit=np.zeros(M, np.float32),
        feature_id=info[:, 1].copy(),
        subtype=info[:, 2].astype(np.int8),
    )


def read_av2_record(ref: RecordRef) -> Scene:
    """The validated Scene of one AV2 scenario folder (RealDataError names the file)."""
    if ref.format != "av2":
        raise RealDataError(f"{ref.name()}: not an AV2 record (format {ref.format!r})")
    folder = Path(ref.path)
    parquet, map_json = _scenario_files(folder)
    sid, tracks, ego, current = _read_tracks(parquet)
    road = _read_map(map_json)
    scene = Scene(
        scene_id=sid,
        env="av2",
        seed=0,
        dt=DT,
        ego=ego,
        tracks=tracks,
        road=road,
        current_step=current,
        signals=None,
    )
    try:
        return scene.validate()
    except SceneError as e:
        raise RealDataError(f"{folder}: {e}") from e
