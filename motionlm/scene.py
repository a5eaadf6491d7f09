"""The scene schema: one multi-agent driving scene, immutable and typed.

Frames and units: metres, seconds, radians. Positions are in the simulator's world frame
(highway-env: x forward along the road, y *down*, screen style); the kinematics are consistent
in that frame, so we never flip it except at the plotting / rerun boundary (see `motionlm.viz`).
Headings are wrapped to (-pi, pi].

Shapes: A agents, T time steps (at 1/dt Hz), M map polylines, P points per polyline.

Only numpy here: this module is imported by the exported-model runtime too.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

SCHEMA_VERSION = 2
"""2: agent roles, map feature ids and source subtypes, traffic signals, the logged scenario's
current step; the appended agent types, driver label and map kinds of real logs (WOMD, AV2).
Version 1 datasets load with the defaults of the new fields (`motionlm.dataset`)."""

# Driver labels: index stored per agent in `AgentTracks.driver`. Appending is allowed,
# reordering is not (datasets store the index).
DRIVER_LABELS: tuple[str, ...] = (
    "expert",  # our IDM+MOBIL expert (the ego, and expert NPCs)
    "idm",  # highway-env's IDMVehicle with default parameters
    "aggressive",  # highway-env's AggressiveVehicle
    "defensive",  # highway-env's DefensiveVehicle
    "noisy",  # ours: IDM with noisy/late braking and lateral drift
    "reckless",  # ours: unsafe lane changes (MOBIL politeness < 0, tiny safe-decel margin)
    "learner",  # a policy under evaluation (closed-loop rollouts, DAgger rounds)
    "logged",  # a driver recorded in a real log (WOMD, AV2): its quality is not known
)
GOOD_DRIVERS: tuple[str, ...] = ("expert",)

# Agent types (index stored per agent).
AGENT_TYPES: tuple[str, ...] = ("car", "truck", "other", "pedestrian", "cyclist")
VEHICLE_TYPES: tuple[str, ...] = ("car", "truck")  # agents that drive in (car) lanes

# Map polyline kinds (index stored per polyline).
MAP_KINDS: tuple[str, ...] = (
    "centre",  # lane centre line
    "boundary_solid",  # road edge or continuous line
    "boundary_striped",  # dashed lane divider
    "road_edge",  # the edge of the drivable surface (WOMD road_edge, AV2 drivable-area boundary)
    "crosswalk",  # a pedestrian crossing's outline (closed polygon)
    "stop_sign",  # a stop sign (one point)
    "bike_lane",  # a bike lane's centre line
)
# How a map without road-edge polylines marks its edges: highway-env draws only the outer
# lines of its roads solid, so there "boundary_solid" is the road edge (`motionlm.lanes`).

# Agent roles: bit flags per agent in `AgentTracks.role` (a real log says who matters).
ROLE_SDC = 1  # the logging vehicle: WOMD's sdc_track_index, AV2's "AV" track
ROLE_PREDICT = 2  # WOMD tracks_to_predict, AV2 scored tracks (object_category >= 2)
ROLE_INTEREST = 4  # WOMD objects_of_interest (the interactive pair)
ROLE_FOCAL = 8  # AV2's focal track (object_category 3)
ROLE_NAMES: dict[str, int] = {
    "sdc": ROLE_SDC,
    "predict": ROLE_PREDICT,
    "interest": ROLE_INTEREST,
    "focal": ROLE_FOCAL,
}

# Traffic signal states (`TrafficSignals.state`), WOMD's TrafficSignalLaneState codes.
SIGNAL_STATES: tuple[str, ...] = (
    "unknown",
    "arrow_stop",
    "arrow_caution",
    "arrow_go",
    "stop",
    "caution",
    "go",
    "flashing_stop",
    "flashing_caution",
)


class SceneError(ValueError):
    """A scene (or a field of it) is invalid. The message names the scene and the field."""


def wrap_angle(a: Any) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    w = np.remainder(np.asarray(a) + np.pi, 2 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w).astype(np.asarray(a).dtype, copy=False)


@dataclass(frozen=True)
class AgentTracks:
    """Per-agent, per-step state. Invalid steps hold zeros and are masked by `valid`."""

    xy: np.ndarray  # (A, T, 2) float32, world frame, metres
    heading: np.ndarray  # (A, T) float32, radians, wrapped to (-pi, pi]
    speed: np.ndarray  # (A, T) float32, m/s (signed: reversing is negative)
    valid: np.ndarray  # (A, T) bool
    crashed: np.ndarray  # (A, T) bool, sticky once True (highway-env semantics)
    on_road: np.ndarray  # (A, T) bool, centre point on a lane
    length: np.ndarray  # (A,) float32, metres
    width: np.ndarray  # (A,) float32, metres
    agent_type: np.ndarray  # (A,) int8, index into AGENT_TYPES
    driver: np.ndarray  # (A,) int8, index into DRIVER_LABELS
    track_id: np.ndarray  # (A,) int32, unique within the scene
    role: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.uint8))
    """(A,) uint8 ROLE_* bit flags (zeros for simulated scenes; empty = all zeros)."""

    def __post_init__(self) -> None:
        if np.asarray(self.role).size == 0 and np.asarray(self.xy).ndim >= 1:
            object.__setattr__(self, "role", np.zeros(np.asarray(self.xy).shape[0], np.uint8))

    @property
    def num_agents(self) -> int:
        return int(self.xy.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.xy.shape[1])


@dataclass(frozen=True)
class RoadMap:
    """Map polylines (lane centre lines and boundaries), padded to P points."""

    points: np.ndarray  # (M, P, 2) float32, world frame
    valid: np.ndarray  # (M, P) bool, a prefix of each row
    kind: np.ndarray  # (M,) int8, index into MAP_KINDS
    speed_limit: np.ndarray  # (M,) float32, m/s (0 if unknown)
    feature_id: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    """(M,) int64 id of the source map feature (a lane cut into pieces keeps one id); -1 where
    none (simulated maps; empty = all -1)."""
    subtype: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int8))
    """(M,) int8 the source's own type code (WOMD lane / road-line / road-edge type, AV2 lane
    mark type as `motionlm.realdata` lists it); 0 where none (empty = all 0)."""

    def __post_init__(self) -> None:
        m = np.asarray(self.points).shape[0] if np.asarray(self.points).ndim >= 1 else 0
        if np.asarray(self.feature_id).size == 0:
            object.__setattr__(self, "feature_id", np.full(m, -1, np.int64))
        if np.asarray(self.subtype).size == 0:
            object.__setattr__(self, "subtype", np.zeros(m, np.int8))

    @property
    def num_polylines(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True)
class TrafficSignals:
    """Traffic-light states per controlled lane and step (real logs; empty for simulated)."""

    lane_id: np.ndarray  # (Q,) int64, the RoadMap.feature_id of the lane it controls
    stop_xy: np.ndarray  # (Q, 2) float32, the stop point, world frame
    state: np.ndarray  # (Q, T) int8, index into SIGNAL_STATES (0 unknown / not observed)

    @property
    def num_signals(self) -> int:
        return int(self.lane_id.shape[0])

    @staticmethod
    def empty(num_steps: int) -> TrafficSignals:
        return TrafficSignals(
            lane_id=np.zeros(0, np.int64),
            stop_xy=np.zeros((0, 2), np.float32),
            state=np.zeros((0, num_steps), np.int8),
        )


@dataclass(frozen=True)
class Scene:
    """One scene: every actor's trajectory plus the map, and where it came from."""

    scene_id: str
    env: str  # e.g. "highway-v0"
    seed: int  # the env reset seed that produced it
    dt: float  # seconds between steps (0.1 for collected data)
    ego: int  # index of the ego agent in `tracks`
    tracks: AgentTracks
    road: RoadMap
    current_step: int = -1
    """A logged scenario's "now" (WOMD 10, AV2 49): history before it, the future to predict
    after it. -1 for simulated scenes (every step can be a window's t0)."""
    signals: TrafficSignals | None = None  # None: no signals (simulated scenes)

    def replace(self, **changes: Any) -> Scene:
        return dataclasses.replace(self, **changes)

    def validate(self) -> Scene:
        """Check shapes, dtypes, finiteness, masks and wrapping. Returns self; raises SceneError."""
        validate_scene(self)
        return self


_TRACK_SPEC: dict[str, tuple[tuple[str, ...], str]] = {
    # field: (shape symbols, dtype kind) — kinds: f float, b bool, i integer
    "xy": (("A", "T", "2"), "f"),
    "heading": (("A", "T"), "f"),
    "speed": (("A", "T"), "f"),
    "valid": (("A", "T"), "b"),
    "crashed": (("A", "T"), "b"),
    "on_road": (("A", "T"), "b"),
    "length": (("A",), "f"),
    "width": (("A",), "f"),
    "agent_type": (("A",), "i"),
    "driver": (("A",), "i"),
    "track_id": (("A",), "i"),
    "role": (("A",), "i"),
}
_MAP_SPEC: dict[str, tuple[tuple[str, ...], str]] = {
    "points": (("M", "P", "2"), "f"),
    "valid": (("M", "P"), "b"),
    "kind": (("M",), "i"),
    "speed_limit": (("M",), "f"),
    "feature_id": (("M",), "i"),
    "subtype": (("M",), "i"),
}
_SIGNAL_SPEC: dict[str, tuple[tuple[str, ...], str]] = {
    "lane_id": (("Q",), "i"),
    "stop_xy": (("Q", "2"), "f"),
    "state": (("Q", "T"), "i"),
}


def _check_arrays(owner: Any, spec: dict, prefix: str, sid: str, dims: dict[str, int]) -> None:
    for name, (shape, kind) in spec.items():
        arr = getattr(owner, name)
        field = f"{prefix}.{name}"
        if not isinstance(arr, np.ndarray):
            raise SceneError(
                f"scene {sid!r}: field {field} must be a numpy array, got {type(arr).__name__}"
            )
        if arr.ndim != len(shape):
            raise SceneError(
                f"scene {sid!r}: field {field} has shape {arr.shape}, expected ({', '.join(shape)})"
            )
        for axis, sym in enumerate(shape):
            want = 2 if sym == "2" else dims.setdefault(sym, arr.shape[axis])
            if arr.shape[axis] != want:
                raise SceneError(
                    f"scene {sid!r}: field {field} has shape {arr.shape}; axis {axis} ({sym}) should be {want}"
                )
        ok = {
            "f": np.issubdtype(arr.dtype, np.floating),
            "b": arr.dtype == np.bool_,
            "i": np.issubdtype(arr.dtype, np.integer),
        }[kind]
        if not ok:
            raise SceneError(
                f"scene {sid!r}: field {field} has dtype {arr.dtype}, expected kind {kind!r}"
            )
        if kind == "f" and not np.all(np.isfinite(arr)):
            bad = np.argwhere(~np.isfinite(arr))[0].tolist()
            raise SceneError(f"scene {sid!r}: field {field} has a non-finite value at index {bad}")


def validate_scene(scene: Scene) -> None:
    sid = str(scene.scene_id)
    if not isinstance(scene.dt, float | int) or not np.isfinite(scene.dt) or scene.dt <= 0:
        raise SceneError(
            f"scene {sid!r}: field dt must be a positive finite number, got {scene.dt!r}"
        )
    dims: dict[str, int] = {}
    _check_arrays(scene.tracks, _TRACK_SPEC, "tracks", sid, dims)
    _check_arrays(scene.road, _MAP_SPEC, "road", sid, {})
    tr = scene.tracks
    if scene.signals is not None:
        _check_arrays(scene.signals, _SIGNAL_SPEC, "signals", sid, {"T": tr.num_steps})
        st = scene.signals.state
        if st.size and (st.min() < 0 or st.max() >= len(SIGNAL_STATES)):
            raise SceneError(
                f"scene {sid!r}: field signals.state has an index outside "
                f"0..{len(SIGNAL_STATES) - 1}"
            )
    cs = scene.current_step
    if not isinstance(cs, int | np.integer) or not -1 <= int(cs) < tr.num_steps:
        raise SceneError(
            f"scene {sid!r}: field current_step={cs!r} must be -1 or a step index < {tr.num_steps}"
        )
    if not 0 <= scene.ego < tr.num_agents:
        raise SceneError(
            f"scene {sid!r}: field ego={scene.ego} out of range for {tr.num_agents} agents"
        )
    if not tr.valid[scene.ego].any():
        raise SceneError(f"scene {sid!r}: field tracks.valid is all False for the ego")
    h = tr.heading[tr.valid]
    if h.size and (h.max() > np.pi + 1e-6 or h.min() <= -np.pi - 1e-6):
        raise SceneError(
            f"scene {sid!r}: field tracks.heading is not wrapped to (-pi, pi] "
            f"(range {h.min():.3f}..{h.max():.3f}); apply motionlm.scene.wrap_angle"
        )
    for name, table in (("driver", DRIVER_LABELS), ("agent_type", AGENT_TYPES)):
        v = getattr(tr, name)
        if v.size and (v.min() < 0 or v.max() >= len(table)):
            raise SceneError(
                f"scene {sid!r}: field tracks.{name} has an index outside 0..{len(table) - 1}"
            )
    if len(np.unique(tr.track_id)) != tr.num_agents:
        raise SceneError(f"scene {sid!r}: field tracks.track_id has duplicates")
    if np.any(tr.length <= 0) or np.any(tr.width <= 0):
        raise SceneError(f"scene {sid!r}: field tracks.length/width must be positive")
    k = scene.road.kind
    if k.size and (k.min() < 0 or k.max() >= len(MAP_KINDS)):
        raise SceneError(
            f"scene {sid!r}: field road.kind has an index outside 0..{len(MAP_KINDS) - 1}"
        )
    # Map validity must be a prefix of each polyline: valid points first, padding after.
    mv = scene.road.valid
    if mv.size and np.any(mv[:, 1:] & ~mv[:, :-1]):
        raise SceneError(
            f"scene {sid!r}: field road.valid must be a prefix (valid points first) in each row"
        )


def good_agents(scene: Scene, good_labels: tuple[str, ...] = GOOD_DRIVERS) -> np.ndarray:
    """(A,) bool: agents whose driver label is good and who never crash or leave the road."""
    tr = scene.tracks
    ids = [DRIVER_LABELS.index(g) for g in good_labels]
    label_ok = np.isin(tr.driver, ids)
    crash = (tr.crashed & tr.valid).any(axis=1)
    offroad = (~tr.on_road & tr.valid).any(axis=1)
    return label_ok & ~crash & ~offroad
