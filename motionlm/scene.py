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

SCHEMA_VERSION = 1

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
)
GOOD_DRIVERS: tuple[str, ...] = ("expert",)

# Agent types (index stored per agent).
AGENT_TYPES: tuple[str, ...] = ("car", "truck", "other")

# Map polyline kinds (index stored per polyline).
MAP_KINDS: tuple[str, ...] = (
    "centre",  # lane centre line
    "boundary_solid",  # road edge or continuous line
    "boundary_striped",  # dashed lane divider
)


class SceneError(ValueError):
    """A scene (or a field of it) is invalid. The message names the scene and the field."""


def wrap_angle(a: np.ndarray) -> np.ndarray:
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

    @property
    def num_polylines(self) -> int:
        return int(self.points.shape[0])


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
}
_MAP_SPEC: dict[str, tuple[tuple[str, ...], str]] = {
    "points": (("M", "P", "2"), "f"),
    "valid": (("M", "P"), "b"),
    "kind": (("M",), "i"),
    "speed_limit": (("M",), "f"),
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
