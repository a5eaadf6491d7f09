"""Waymo Open Motion Dataset: TFRecord files of `waymo.open_dataset.Scenario` -> Scene.

    refs = list_womd_records(["validation/"])      # framing only: [RecordRef], nothing decoded
    scene = read_womd_record(refs[0])               # one validated Scene (env "womd")

Decoded with the wire reader `motionlm.realdata.protowire` (no TensorFlow, no generated
protobuf classes); the field numbers are those of the published scenario.proto / map.proto.
Repeated ObjectState and MapPoint messages are read with numpy structured views when they have
their usual fixed byte layout, field by field otherwise.

What a Scene gets from a Scenario:
- tracks: every track with at least one valid state, in log order (a track never valid carries
  nothing and is dropped; indices such as `Scene.ego` refer to the kept tracks). xy from
  center_x/y (stored float32: at WOMD's coordinates of up to ~10 km that rounds to ~1 mm),
  heading wrapped to (-pi, pi], speed = |velocity| signed by the velocity's direction against
  the heading (negative when reversing). Invalid steps hold zeros. `crashed` is all False and
  `on_road` all True: a log does not say either. length/width come from the first valid state
  (a non-positive size falls back to `DEFAULT_SIZE` of the agent's type). `driver` is "logged".
- agent types: WOMD vehicle -> "car", or "truck" when longer than `TRUCK_LENGTH` m (WOMD has
  one vehicle class; buses and lorries are its long members); pedestrian -> "pedestrian",
  cyclist -> "cyclist", unset / other -> "other". `track_id` is the WOMD id (int32).
- roles: ROLE_SDC for sdc_track_index, ROLE_PREDICT for tracks_to_predict (track indices),
  ROLE_INTEREST for objects_of_interest (track *ids*).
- map: lane -> "centre" ("bike_lane" for lane type 3), subtype the lane type, speed limit
  converted from mph; road_line -> "boundary_striped" for broken types (1, 4, 5) and unknown
  (0), "boundary_solid" for solid ones (2, 3, 6, 7) and passing double yellow (8: one side may
  not cross); road_edge -> "road_edge"; crosswalk -> "crosswalk" (closed polygon); stop_sign ->
  "stop_sign" (one point, its position). Subtype = the source type code. Speed bumps and
  driveways are not stored (no kind for them), nor features with no points. Every polyline is
  resampled and cut as `resample_pieces` does (`polylines.resample_batch`: all in one pass);
  the pieces keep the feature id. A feature's points are read where its repeated MapPoint
  field is written contiguously (as every protobuf serializer writes it). Lane entry / exit
  lanes and neighbours are not stored: the lane graph is rebuilt from end points, and a lane's
  point order is its driving direction.
- signals: dynamic_map_states[t].lane_states -> one row per controlled lane (sorted by lane
  id), its stop point (first seen) and WOMD state code per step (0 where not observed).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from motionlm.realdata import RealDataError, RecordRef
from motionlm.realdata import protowire as pw
from motionlm.realdata.polylines import resample_batch
from motionlm.realdata.tfrecord import read_payload, scan
from motionlm.scene import (
    AGENT_TYPES,
    DRIVER_LABELS,
    MAP_KINDS,
    ROLE_INTEREST,
    ROLE_PREDICT,
    ROLE_SDC,
    SIGNAL_STATES,
    AgentTracks,
    RoadMap,
    Scene,
    SceneError,
    TrafficSignals,
    wrap_angle,
)

DT = 0.1  # seconds between WOMD steps (10 Hz)
MPH = 0.44704  # m/s per mile per hour
TRUCK_LENGTH = 7.0  # metres: a WOMD vehicle longer than this is stored as "truck"
DEFAULT_SIZE: dict[str, tuple[float, float]] = {  # (length, width) m when the log has none
    "car": (4.5, 2.0),
    "truck": (10.0, 2.6),
    "other": (1.0, 1.0),
    "pedestrian": (0.6, 0.6),
    "cyclist": (2.0, 0.7),
}
WOMD_TYPES: dict[int, str] = {0: "other", 1: "car", 2: "pedestrian", 3: "cyclist", 4: "other"}
BROKEN_LINE_TYPES = frozenset({0, 1, 4, 5})  # unknown, broken white / yellow / double yellow
BIKE_LANE_TYPE = 3

# Scenario fields.
_S_TIMESTAMPS, _S_TRACKS, _S_INTEREST, _S_ID, _S_SDC = 1, 2, 4, 5, 6
_S_DYNAMIC, _S_MAP, _S_CURRENT, _S_PREDICT = 7, 8, 10, 11
# MapFeature oneof.
_F_ID, _F_LANE, _F_LINE, _F_EDGE, _F_STOP, _F_CROSS = 1, 3, 4, 5, 7, 8

# ObjectState in its usual layout (all fields present, in field order): 59 bytes + 2.
_STATE_DTYPE, _STATE_TEMPLATE = pw.fixed_layout_dtype(
    3, [(2, "d"), (3, "d"), (4, "d"), (5, "f"), (6, "f"), (7, "f"), (8, "f"), (9, "f"),
        (10, "f"), (11, "b")]
)  # fmt: skip
_STATE_KINDS = {2: "d", 3: "d", 4: "d", 5: "f", 6: "f", 7: "f", 8: "f", 9: "f", 10: "f"}


def _state_record(buf: bytes, a: int, b: int) -> np.ndarray:
    """One ObjectState decoded field by field, as a 1-record array of the fixed layout."""
    rec = np.zeros(1, _STATE_DTYPE)
    for num, wt, val in pw.fields(buf, a, b):
        kind = _STATE_KINDS.get(num)
        if kind == "d" and wt == pw.I64:
            rec[f"f{num}"] = pw.as_double(val)  # type: ignore[arg-type]
        elif kind == "f" and wt == pw.I32:
            rec[f"f{num}"] = pw.as_float(val)  # type: ignore[arg-type]
        elif num == 11 and wt == pw.VARINT:
            rec["f11"] = 1 if val else 0
    return rec


def _point(buf: bytes, a: int, b: int) -> tuple[float, float]:
    """MapPoint (x 1, y 2) decoded field by field."""
    x = y = 0.0
    for num, wt, val in pw.fields(buf, a, b):
        if wt == pw.I64 and num == 1:
            x = pw.as_double(val)  # type: ignore[arg-type]
        elif wt == pw.I64 and num == 2:
            y = pw.as_double(val)  # type: ignore[arg-type]
    return x, y


# An invalid ObjectState is usually written with center_z and valid only: 11 bytes + 2.
_EMPTY_STATE_TEMPLATE = bytes([0x1A, 0x0B, 0x21, 0, 0, 0, 0, 0, 0, 0, 0, 0x58, 0])
_EMPTY_STATE_MASK = np.array([1, 1, 1] + [0] * 8 + [1, 1], bool)


@dataclass(frozen=True)
class _Track:
    track_id: int
    womd_type: int
    states: list[int]  # byte offset of each ObjectState field (its tag) in the payload


def _decode_track(buf: bytes, a: int, b: int) -> _Track:
    """Id, type and where the states are. The states are located by a tight walk over their
    one-byte tags and lengths and decoded later, all tracks at once (`_decode_states`)."""
    tid, womd_type = 0, 0
    states: list[int] = []
    pos = a
    while pos < b:
        # Fast walk: field 3 (tag 0x1a) with a one-byte length.
        while pos < b - 1 and buf[pos] == 0x1A and buf[pos + 1] < 0x80:
            states.append(pos)
            pos += 2 + buf[pos + 1]
        if pos >= b:
            break
        at = pos
        num, wt, val, pos = pw.field_at(buf, pos, b)
        if num == 1 and wt == pw.VARINT:
            tid = pw.signed64(val)  # type: ignore[arg-type]
        elif num == 2 and wt == pw.VARINT:
            womd_type = int(val)  # type: ignore[arg-type]
        elif num == 3 and wt == pw.LEN:
            states.append(-at - 1)  # a long state: decoded field by field (marked negative)
    if pos > b:
        raise pw.WireError(f"a track's states run past the end of the track (byte {b})")
    if not -(2**31) <= tid < 2**31:
        raise RealDataError(f"track id {tid} does not fit int32")
    return _Track(tid, womd_type, states)


def _decode_states(buf: bytes, offsets: np.ndarray) -> np.ndarray:
    """(N,) _STATE_DTYPE records of the ObjectState fields whose tags are at `offsets` (N,).

    The usual full layout and the usual invalid layout are checked and read with numpy; any
    other state (negative offset: -tag offset - 1) is decoded field by field."""
    n = len(offsets)
    size = _STATE_DTYPE.itemsize
    data = np.frombuffer(buf, np.uint8)
    out = np.zeros(n, _STATE_DTYPE)
    pos = np.where(offsets >= 0, offsets, 0)
    cols = np.array([*pw.tag_columns(_STATE_DTYPE), size - 1])  # tags, length, valid byte
    want = np.frombuffer(_STATE_TEMPLATE, np.uint8)
    head = data[np.minimum(pos[:, None] + cols, len(data) - 1)]  # (N, 12)
    full = (offsets >= 0) & (head[:, :-1] == want).all(axis=1) & (head[:, -1] <= 1)
    at = pos[full]
    out[full] = data[at[:, None] + np.arange(size)].view(_STATE_DTYPE)[:, 0]
    m = len(_EMPTY_STATE_TEMPLATE)
    tmpl = np.frombuffer(_EMPTY_STATE_TEMPLATE, np.uint8)
    maybe = np.flatnonzero((offsets >= 0) & ~full & (head[:, 1] == tmpl[1]))
    short = data[np.minimum(pos[maybe, None] + np.arange(m), len(data) - 1)]  # (E, 13)
    fits = ((short == tmpl) | ~_EMPTY_STATE_MASK).all(axis=1) & (short[:, -1] <= 1)
    empty = np.zeros(n, bool)
    empty[maybe[fits]] = True
    if fits.any():
        z = np.ascontiguousarray(short[fits, 3:11]).view("<f8")[:, 0]
        out["f4"][maybe[fits]] = z
        out["f11"][maybe[fits]] = short[fits, -1]
    for i in np.flatnonzero(~full & ~empty).tolist():
        o = int(offsets[i])
        at = o if o >= 0 else -o - 1
        _, _, (s, e), _ = pw.field_at(buf, at, len(buf))  # type: ignore[misc]
        out[i] = _state_record(buf, s, e)[0]
    return out


@dataclass
class _Feature:
    """One map feature to store: what it is, and where its points are."""

    fid: int
    kind: int  # index into MAP_KINDS
    subtype: int
    speed: float  # m/s
    closed: bool
    point_field: int = 0  # field number of its repeated MapPoint
    run_at: int = -1  # byte offset of its first MapPoint field (read in bulk); -1: none
    run_end: int = 0  # end of the message that holds the points
    extra: list[tuple[float, float]] = dataclasses.field(default_factory=list)
    """Points decoded field by field: a stop sign's, or those after the bulk-read run."""


def _subtype(code: int, what: str) -> int:
    if not 0 <= code < 128:
        raise RealDataError(f"{what} type {code} is outside 0..127")
    return code


def _scan_body(buf: bytes, s: int, e: int, point_field: int) -> tuple[dict[int, int], int, float]:
    """The varint fields (last value each) and double field 1 of buf[s:e] before its first
    MapPoint field `point_field`; returns (varints, offset of that field or -1, double 1)."""
    key = (point_field << 3) | pw.LEN
    ints: dict[int, int] = {}
    dbl = 0.0
    pos = s
    while pos < e:
        if buf[pos] == key:
            return ints, pos, dbl
        num, wt, val, pos = pw.field_at(buf, pos, e)
        if wt == pw.VARINT:
            ints[num] = val  # type: ignore[assignment]
        elif wt == pw.I64 and num == 1:
            dbl = pw.as_double(val)  # type: ignore[arg-type]
    return ints, -1, dbl


def _usual_feature(buf: bytes, a: int, b: int) -> tuple[int, tuple[int, int, int]] | None:
    """(id, (kind field, start, end)) of a MapFeature laid out as id then its one kind field
    (the usual layout); None otherwise."""
    if a >= b or buf[a] != 0x08:
        return None
    v, p = pw.varint(buf, a + 1)
    if p >= b or buf[p] >= 0x80 or buf[p] & 7 != pw.LEN:
        return None
    n, q = pw.varint(buf, p + 1)
    return (pw.signed64(v), (buf[p] >> 3, q, b)) if q + n == b else None


def _scan_feature(buf: bytes, a: int, b: int) -> _Feature | None:
    """A map feature's id, kind, type code and where its points start; None for the kinds
    not stored (speed bump, driveway) and for an empty feature."""
    fid = 0
    body: tuple[int, int, int] | None = None  # (oneof field, start, end)
    usual = _usual_feature(buf, a, b)
    if usual is not None:
        fid, body = usual
    else:
        for num, wt, val in pw.fields(buf, a, b):
            if num == _F_ID and wt == pw.VARINT:
                fid = pw.signed64(val)  # type: ignore[arg-type]
            elif wt == pw.LEN and num in (_F_LANE, _F_LINE, _F_EDGE, _F_STOP, _F_CROSS):
                body = (num, *val)  # type: ignore[assignment, misc]
    if body is None or body[0] not in (_F_LANE, _F_LINE, _F_EDGE, _F_STOP, _F_CROSS):
        return None
    which, s, e = body
    if which == _F_STOP:  # one point: its position (field 2)
        f = _Feature(fid, MAP_KINDS.index("stop_sign"), 0, 0.0, False)
        for num, wt, val in pw.fields(buf, s, e):
            if num == 2 and wt == pw.LEN:
                f.extra = [_point(buf, *val)]  # type: ignore[misc]
        return f
    point_field = {_F_LANE: 8, _F_LINE: 2, _F_EDGE: 2, _F_CROSS: 1}[which]
    ints, at, dbl = _scan_body(buf, s, e, point_field)
    if which == _F_LANE:
        code = _subtype(ints.get(2, 0), f"map feature {fid}: lane")
        kind = "bike_lane" if code == BIKE_LANE_TYPE else "centre"
        speed = dbl * MPH if np.isfinite(dbl) and dbl > 0 else 0.0
    elif which == _F_CROSS:
        code, kind, speed = 0, "crosswalk", 0.0
    else:
        what = "road line" if which == _F_LINE else "road edge"
        code = _subtype(ints.get(1, 0), f"map feature {fid}: {what}")
        speed = 0.0
        if which == _F_EDGE:
            kind = "road_edge"
        else:
            kind = "boundary_striped" if code in BROKEN_LINE_TYPES else "boundary_solid"
    return _Feature(fid, MAP_KINDS.index(kind), code, speed, which == _F_CROSS, point_field, at, e)


_POINT_BYTES = 29  # a MapPoint field in the usual layout: key, length 27, 3 x (tag, double)
_POINT_TAG_COLUMNS = np.array([1, 2, 11, 20])  # length, x tag, y tag, z tag
_POINT_TAGS = np.array([27, 0x09, 0x11, 0x19], np.uint8)
_POINT_XY_COLUMNS = np.concatenate([np.arange(3, 11), np.arange(12, 20)])


def _feature_points(buf: bytes, feats: list[_Feature]) -> list[np.ndarray]:
    """(K, 2) float64 points of every feature.

    The runs of MapPoints in the usual layout of all features are checked and read in one
    numpy gather; a feature's points after its run (a MapPoint in another layout, and all
    that follow it) are decoded field by field."""
    data = np.frombuffer(buf, np.uint8)
    runs = [i for i, f in enumerate(feats) if f.run_at >= 0]
    starts = np.array([feats[i].run_at for i in runs], np.int64)  # (R,)
    cap = np.array(
        [(feats[i].run_end - feats[i].run_at) // _POINT_BYTES for i in runs], np.int64
    )  # (R,) most records each run can hold
    run_len = np.zeros(len(runs), np.int64)
    xy = np.zeros((0, 2))
    total = int(cap.sum()) if len(runs) else 0
    if total:
        first = np.cumsum(cap) - cap  # (R,) first record of each run in the flat arrays
        local = np.arange(total) - np.repeat(first, cap)  # (N,) record index inside its run
        rec = np.repeat(starts, cap) + local * _POINT_BYTES  # (N,) byte offsets
        keys = np.repeat(data[starts], cap)
        ok = (data[rec] == keys) & (data[rec[:, None] + _POINT_TAG_COLUMNS] == _POINT_TAGS).all(1)
        # A run ends at its first record that does not match (or at its capacity).
        stop = np.where(ok, total, local)
        has = cap > 0
        run_len[has] = np.minimum(np.minimum.reduceat(stop, first[has]), cap[has])
        take = local < np.repeat(run_len, cap)
        xy = np.ascontiguousarray(data[rec[take][:, None] + _POINT_XY_COLUMNS]).view("<f8")
    ends = np.cumsum(run_len)
    bulk: dict[int, np.ndarray] = {}
    for r, i in enumerate(runs):
        f = feats[i]
        bulk[i] = xy[ends[r] - run_len[r] : ends[r]]
        after = f.run_at + int(run_len[r]) * _POINT_BYTES
        # Points go on after the run only if a MapPoint field follows it (a serializer writes
        # a repeated field contiguously; the lane's later fields need no decoding).
        if after < f.run_end and buf[after] == buf[f.run_at]:
            for num, wt, val in pw.fields(buf, after, f.run_end):
                if num == f.point_field and wt == pw.LEN:
                    f.extra.append(_point(buf, *val))  # type: ignore[misc]
    out = []
    for i, f in enumerate(feats):
        pts = bulk.get(i, np.zeros((0, 2)))
        if f.extra:
            pts = np.concatenate([pts, np.array(f.extra, np.float64).reshape(-1, 2)])
        out.append(pts)
    return out


def _decode_map(buf: bytes, ranges: list[tuple[int, int]]) -> RoadMap:
    feats = []
    for i, (a, b) in enumerate(ranges):
        try:
            f = _scan_feature(buf, a, b)
        except pw.WireError as e:
            raise RealDataError(f"map_features[{i}]: {e}") from e
        if f is not None:
            feats.append(f)
    polys = _feature_points(buf, feats)
    pts, valid, src = resample_batch(polys, [f.closed for f in feats])
    return RoadMap(
        points=pts,
        valid=valid,
        kind=np.array([f.kind for f in feats], np.int8)[src],
        speed_limit=np.array([f.speed for f in feats], np.float32)[src],
        feature_id=np.array([f.fid for f in feats], np.int64)[src],
        subtype=np.array([f.subtype for f in feats], np.int8)[src],
    )


def _lane_state(buf: bytes, a: int, b: int) -> tuple[int, int, tuple[int, int] | None]:
    """(lane, state, stop-point range) of a TrafficSignalLaneState."""
    lane, state = 0, 0
    stop: tuple[int, int] | None = None
    pos = a
    # Usual layout: lane (tag 0x08), state (0x10, one byte), stop point (0x1a, last field).
    if pos < b and buf[pos] == 0x08:
        lane, pos = pw.varint(buf, pos + 1)
        if pos + 1 < b and buf[pos] == 0x10 and buf[pos + 1] < 0x80:
            state = buf[pos + 1]
            pos += 2
            if pos + 1 < b and buf[pos] == 0x1A and pos + 2 + buf[pos + 1] == b:
                return pw.signed64(lane), state, (pos + 2, b)
    for num, wt, val in pw.fields(buf, pos, b):
        if num == 1 and wt == pw.VARINT:
            lane = val  # type: ignore[assignment]
        elif num == 2 and wt == pw.VARINT:
            state = val  # type: ignore[assignment]
        elif num == 3 and wt == pw.LEN:
            stop = val  # type: ignore[assignment]
    return pw.signed64(lane), int(state), stop


def _lane_state_ranges(buf: bytes, a: int, b: int) -> list[tuple[int, int]]:
    """Byte ranges of the lane_states (field 1) of a DynamicMapState."""
    out = []
    pos = a
    while pos < b:
        if buf[pos] == 0x0A and pos + 1 < b and buf[pos + 1] < 0x80:  # one-byte length
            end = pos + 2 + buf[pos + 1]
            if end > b:
                raise pw.WireError(f"a lane state runs past the end of its message (byte {b})")
            out.append((pos + 2, end))
            pos = end
            continue
        num, wt, val, pos = pw.field_at(buf, pos, b)
        if num == 1 and wt == pw.LEN:
            out.append(val)  # type: ignore[arg-type]
    return out


def _decode_signals(buf: bytes, ranges: list[tuple[int, int]], num_steps: int) -> TrafficSignals:
    if len(ranges) > num_steps:
        raise RealDataError(f"dynamic_map_states has {len(ranges)} steps, the tracks {num_steps}")
    rows: dict[int, int] = {}  # lane id -> row in order of appearance
    stops: list[tuple[float, float]] = []
    cells: list[tuple[int, int, int]] = []  # (row, step, state)
    for t, (a, b) in enumerate(ranges):
        for s, e in _lane_state_ranges(buf, a, b):
            lane, state, stop = _lane_state(buf, s, e)
            if not 0 <= state < len(SIGNAL_STATES):
                raise RealDataError(
                    f"dynamic_map_states[{t}]: lane {lane} has signal state {state}, "
                    f"outside 0..{len(SIGNAL_STATES) - 1}"
                )
            row = rows.get(lane)
            if row is None:
                row = rows[lane] = len(stops)
                stops.append(_point(buf, *stop) if stop is not None else (0.0, 0.0))
            cells.append((row, t, state))
    order = sorted(rows)
    remap = np.empty(len(order), np.int64)
    for new, lane in enumerate(order):
        remap[rows[lane]] = new
    codes = np.zeros((len(order), num_steps), np.int8)  # (Q, T)
    if cells:
        c = np.array(cells, np.int64)
        codes[remap[c[:, 0]], c[:, 1]] = c[:, 2]
    stop_xy = np.array([stops[rows[k]] for k in order], np.float32).reshape(-1, 2)
    return TrafficSignals(lane_id=np.array(order, np.int64), stop_xy=stop_xy, state=codes)


def decode_scenario(buf: bytes) -> Scene:
    """A serialized Scenario -> a Scene (not yet validated). Raises RealDataError / WireError
    with the field at fault; `read_womd_record` adds the file and record."""
    scenario_id = ""
    current, sdc = 0, -1
    num_timestamps = 0
    track_ranges: list[tuple[int, int]] = []
    dyn_ranges: list[tuple[int, int]] = []
    map_ranges: list[tuple[int, int]] = []
    predict: list[int] = []
    interest: list[int] = []
    for num, wt, val in pw.fields(buf, 0, len(buf)):
        if num == _S_TRACKS and wt == pw.LEN:
            track_ranges.append(val)  # type: ignore[arg-type]
        elif num == _S_MAP and wt == pw.LEN:
            map_ranges.append(val)  # type: ignore[arg-type]
        elif num == _S_DYNAMIC and wt == pw.LEN:
            dyn_ranges.append(val)  # type: ignore[arg-type]
        elif num == _S_TIMESTAMPS:
            num_timestamps += 1 if wt == pw.I64 else (val[1] - val[0]) // 8  # type: ignore[index]
        elif num == _S_ID and wt == pw.LEN:
            a, b = val  # type: ignore[misc]
            scenario_id = bytes(buf[a:b]).decode("utf-8", errors="replace")
        elif num == _S_CURRENT and wt == pw.VARINT:
            current = pw.signed64(val)  # type: ignore[arg-type]
        elif num == _S_SDC and wt == pw.VARINT:
            sdc = pw.signed64(val)  # type: ignore[arg-type]
        elif num == _S_INTEREST:
            interest += [pw.signed64(v) for v in pw.repeated_varints(wt, val, buf)]
        elif num == _S_PREDICT and wt == pw.LEN:
            for n2, w2, v2 in pw.fields(buf, *val):  # type: ignore[misc]
                if n2 == 1 and w2 == pw.VARINT:
                    predict.append(pw.signed64(v2))  # type: ignore[arg-type]

    tracks = [_decode_track(buf, a, b) for a, b in track_ranges]
    if not tracks:
        raise RealDataError("the scenario has no tracks")
    num_steps = len(tracks[0].states)
    for i, tr in enumerate(tracks):
        if len(tr.states) != num_steps:
            raise RealDataError(
                f"tracks[{i}] (id {tr.track_id}) has {len(tr.states)} states, "
                f"tracks[0] has {num_steps}"
            )
    if num_timestamps and num_timestamps != num_steps:
        raise RealDataError(
            f"timestamps_seconds has {num_timestamps} steps, the tracks {num_steps}"
        )
    if not 0 <= sdc < len(tracks):
        raise RealDataError(f"sdc_track_index {sdc} is outside 0..{len(tracks) - 1}")
    for i in predict:
        if not 0 <= i < len(tracks):
            raise RealDataError(f"tracks_to_predict index {i} is outside 0..{len(tracks) - 1}")

    offsets = np.array([o for tr in tracks for o in tr.states], np.int64)
    st = _decode_states(buf, offsets).reshape(len(tracks), num_steps)  # (A0, T) structured
    valid0 = st["f11"].astype(bool)  # (A0, T)
    keep = np.flatnonzero(valid0.any(axis=1))
    if sdc not in set(keep.tolist()):
        raise RealDataError(f"the SDC track (index {sdc}) has no valid state")
    st, valid = st[keep], valid0[keep]
    a = len(keep)
    new_index = np.full(len(tracks), -1, np.int64)
    new_index[keep] = np.arange(a)

    xy = np.stack([st["f2"], st["f3"]], axis=-1).astype(np.float32)  # (A, T, 2)
    heading = wrap_angle(st["f8"].astype(np.float32))  # (A, T)
    vx, vy = st["f9"].astype(np.float32), st["f10"].astype(np.float32)
    speed = np.hypot(vx, vy)
    along = vx * np.cos(heading) + vy * np.sin(heading)
    speed = np.where(along < 0, -speed, speed).astype(np.float32)
    xy[~valid] = 0.0
    heading[~valid] = 0.0
    speed[~valid] = 0.0

    first = valid.argmax(axis=1)  # (A,) first valid step
    rows = np.arange(a)
    length = st["f5"][rows, first].astype(np.float32)
    width = st["f6"][rows, first].astype(np.float32)
    types = []
    for i, k in enumerate(keep):
        name = WOMD_TYPES.get(tracks[k].womd_type, "other")
        if name == "car" and length[i] > TRUCK_LENGTH:
            name = "truck"
        if not (length[i] > 0 and width[i] > 0 and np.isfinite(length[i] + width[i])):
            length[i], width[i] = DEFAULT_SIZE[name]
        types.append(AGENT_TYPES.index(name))
    track_id = np.array([tracks[k].track_id for k in keep], np.int32)

    role = np.zeros(a, np.uint8)
    role[new_index[sdc]] |= ROLE_SDC
    for i in predict:
        if new_index[i] >= 0:  # a track to predict that is never valid has been dropped
            role[new_index[i]] |= ROLE_PREDICT
    by_id = {int(t): j for j, t in enumerate(track_id)}
    all_ids = {tr.track_id for tr in tracks}
    for tid in interest:
        if tid not in all_ids:
            raise RealDataError(f"objects_of_interest names track id {tid}, not in the tracks")
        if tid in by_id:
            role[by_id[tid]] |= ROLE_INTEREST

    agents = AgentTracks(
        xy=xy,
        heading=heading,
        speed=speed,
        valid=valid,
        crashed=np.zeros((a, num_steps), bool),
        on_road=np.ones((a, num_steps), bool),
        length=length,
        width=width,
        agent_type=np.array(types, np.int8),
        driver=np.full(a, DRIVER_LABELS.index("logged"), np.int8),
        track_id=track_id,
        role=role,
    )
    return Scene(
        scene_id=scenario_id,
        env="womd",
        seed=0,
        dt=DT,
        ego=int(new_index[sdc]),
        tracks=agents,
        road=_decode_map(buf, map_ranges),
        current_step=int(current),
        signals=_decode_signals(buf, dyn_ranges, num_steps),
    )


def list_womd_records(paths: list[str]) -> list[RecordRef]:
    """Every Scenario record in `paths`: TFRecord files, or directories searched recursively
    for files whose name contains ".tfrecord" (sorted). Reads the record headers only."""
    files: list[str] = []
    for p in paths:
        path = Path(p)
        if path.is_dir():
            found = sorted(str(f) for f in path.rglob("*") if ".tfrecord" in f.name and f.is_file())
            files += found
        elif path.is_file():
            files.append(str(path))
        else:
            raise RealDataError(f"{p}: no such WOMD file or directory")
    refs = []
    for f in files:
        for i, (offset, length) in enumerate(scan(f)):
            refs.append(RecordRef("womd", f, i, offset, length))
    return refs


def read_womd_record(ref: RecordRef, check_crc: bool = True) -> Scene:
    """Decode one record into a validated Scene; RealDataError names the file and record."""
    if ref.format != "womd":
        raise RealDataError(f"{ref.name()}: not a WOMD record (format {ref.format!r})")
    buf = read_payload(ref.path, ref.offset, ref.length, check_crc=check_crc, index=ref.index)
    try:
        scene = decode_scenario(buf)
        return scene.validate()
    except (RealDataError, pw.WireError, SceneError) as e:
        raise RealDataError(f"{ref.name()}: {e}") from e
    except (ValueError, IndexError, OverflowError) as e:  # malformed values deep in a message
        raise RealDataError(f"{ref.name()}: cannot decode the Scenario: {e}") from e
