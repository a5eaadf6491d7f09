"""Log replay: drive the ego of a converted real scene closed loop, the others from the log.

    env = ReplayEnv.from_dirs(["data/womd-val"], others="log")      # or ReplayEnv([scene, ...])
    env.reset(seed=0)                     # scene 0 mod n, starts at its current_step
    rec = env.make_recorder("learner")    # or motionlm.sim.make_recorder(env)
    while not done:
        obs, reward, terminated, truncated, info = env.step(env_action(env, [acc, steer]))
        rec.record(); done = terminated or truncated
    scene = rec.scene("replay-0", seed=0)  # the map, the log's agents, the ego's crashes

The interface is highway-env's as motionlm reads it (`env.unwrapped` is the env,
`config["policy_frequency"]`, `step_count`, `action_type.acceleration_range/steering_range`,
`vehicle` with position / heading / speed / target_speed / LENGTH / WIDTH / crashed /
on_road), so the policies, `run_episode` and the DAgger rollouts drive it unchanged. Only numpy
and motionlm's core: no highway-env.

Which scene a reset uses: `options={"scene": i}` picks scene i mod n; without it the scene is
seed mod n (seed None: 0). Scenes are in the order given (`from_dirs`: the dirs in order, each
dataset's scenes in its index order). An episode starts at the scene's `current_step` (WOMD
10, AV2 49) with the logged history 0..current_step already there (the recorder's reset logs
it: a model sees its 1 s of history) and ends at the log's last step (truncated: WOMD after
80 steps, AV2 after 60). `step_count` is the scene step index (current_step right after a
reset), so the recorder holds step_count + 1 steps, as in highway-env where both start at 0.

Dynamics:
- the ego (the SDC by default, or `ego=` an agent index or "track:<id>") moves by
  `motionlm.agent.controller.bicycle_step`, highway-env's kinematic bicycle that the plan
  controller inverts, with the controller's wheelbase (5 m) whatever the logged box; the
  action is the normalised [-1, 1] pair (`from_env_action` with the controller's
  ACC_RANGE / STEER_RANGE, as highway-env's ContinuousAction). `ego_control="log"` sets the ego
  to its logged state every step and ignores actions (metric checks, the log's own score).
- the others replay their logged states (`others="log"`), or with `others="idm"` a vehicle
  (car / truck) switches, for the rest of the episode, to IDM speed along its own logged path
  when the ego is its lead on that path (the ego's centre within half their widths plus
  0.3 m of the path, ahead of it) and either its logged next box would overlap the ego, or
  the ego is behind where the log had it (by more than 1 m along that path) while IDM with
  the ego as lead brakes harder than the log did. Once switched it tracks its logged speed
  profile when free (never faster) and IDM (highway-env's parameters) behind the ego; it
  ignores the other agents (they are logged, and the log is consistent among them).

Events, computed for the ego at every step from current_step on (earlier steps are the log's
history: not crashed, on the road) and written to the recorded scene's `crashed` (sticky, as
highway-env) / `on_road`:
- collision: the ego's box overlaps the box of another agent valid at that step
  (`motionlm.geometry.boxes_overlap`, touching counts);
- off-road: a corner of the ego's box is off the drivable area: no lane-centre point within
  OFFROAD_NO_LANE_M of the ego's centre, or the segment from the nearest lane-centre point to
  that corner crosses a road-edge segment (road edges are not oriented in the data, and
  WOMD's closed ones are medians / islands, so no side or inside test is used). AV2
  (AREA_EDGE_ENVS): its road edges are the outlines of drivable-area polygons (the pieces of
  one feature id, closed), and two adjacent areas share a seam that is no edge (the AV2
  fixture's logged ego crosses one at steps 57-75, which the crossing test flags). There a
  corner is off-road when it is outside every area and farther than AREA_TOLERANCE_M from
  every outline: resampled every 5 m (`motionlm.realdata.polylines`) the outlines cut the
  areas' corners by chords, which leaves gaps up to 1.1 m wide along the fixture's seam;
- red light: the ego's centre crosses the stop point of a signal-controlled lane it is
  matched to (`LANE_MATCH_RADIUS`, heading within 45 degrees, at this or the previous step)
  while the signal is in a stop state (arrow_stop, stop; flashing_stop is a stop sign: passing
  it after stopping is allowed, so it is not counted). `episode_extras()["red_light"]`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from motionlm.agent.controller import (
    ACC_RANGE,
    STEER_RANGE,
    ControllerConfig,
    VehicleState,
    bicycle_step,
    from_env_action,
    track,
)
from motionlm.geometry import box_corners, boxes_overlap
from motionlm.scene import (
    AGENT_TYPES,
    DRIVER_LABELS,
    MAP_KINDS,
    ROLE_SDC,
    SIGNAL_STATES,
    VEHICLE_TYPES,
    AgentTracks,
    Scene,
    TrafficSignals,
    wrap_angle,
)

ENV_NAME = "replay"
POLICY_HZ = 10
WHEELBASE = ControllerConfig().vehicle_length  # m: the bicycle the controller inverts
OFFROAD_NO_LANE_M = 4.0  # m: no lane centre this near the ego's centre = off the road
LANE_MATCH_RADIUS = 2.0  # m, as motionlm.lanes
LANE_MAX_HEADING_ERROR = math.pi / 4  # rad, as motionlm.lanes
STOP_STATES: tuple[int, ...] = tuple(SIGNAL_STATES.index(s) for s in ("arrow_stop", "stop"))
STOP_LATERAL_M = 3.0  # m: how far beside a stop point the ego's centre may pass and count
# highway-env's IDMVehicle parameters. Its gap is centre to centre with a 10 m minimum
# (5 m + its 5 m cars); with real lengths we use the bumper gap plus IDM_LENGTH.
IDM_ACC_MAX = 6.0
IDM_COMFORT_ACC_MAX = 3.0
IDM_COMFORT_ACC_MIN = -5.0
IDM_DISTANCE_WANTED = 10.0
IDM_TIME_WANTED = 1.5
IDM_DELTA = 4.0
IDM_LENGTH = 5.0
IDM_REACH_M = 60.0  # m: leads farther along the path are ignored
IDM_BEHIND_LOG_M = 1.0  # m: the ego this far behind its logged position = off its log
EXPERT_BLEND_S = 2.0  # s: the replay expert returns to the logged path over this time
AREA_EDGE_ENVS: tuple[str, ...] = ("av2",)  # whose road edges are drivable-area outlines
AREA_TOLERANCE_M = 1.2  # m: a corner this near an area outline is on it (map resolution)
_VEHICLES = np.array([AGENT_TYPES.index(t) for t in VEHICLE_TYPES])
_LOGGED = DRIVER_LABELS.index("logged")


class ReplayError(ValueError):
    """A replay input is unusable (a missing / empty data dir, a scene without the ego, a step
    past the end). The message names the dir, scene or field."""


def idm_acceleration(v: float, v0: float, gap: float, closing: float) -> float:
    """highway-env's IDM acceleration (m/s^2) at speed v with desired speed v0, a bumper gap
    (m; inf: no lead) and closing speed (m/s, + = approaching), clipped to +-IDM_ACC_MAX."""
    v0 = max(float(v0), 1e-3)
    acc = IDM_COMFORT_ACC_MAX * (1.0 - (max(v, 0.0) / v0) ** IDM_DELTA)
    if math.isfinite(gap):
        ab = -IDM_COMFORT_ACC_MAX * IDM_COMFORT_ACC_MIN
        d_star = IDM_DISTANCE_WANTED + v * IDM_TIME_WANTED + v * closing / (2 * math.sqrt(ab))
        d = max(gap + IDM_LENGTH, 1e-3)
        acc -= IDM_COMFORT_ACC_MAX * (max(d_star, 0.0) / d) ** 2
    return float(np.clip(acc, -IDM_ACC_MAX, IDM_ACC_MAX))


# ----------------------------------------------------------------------------- paths


class Path2D:
    """A polyline parametrised by arc length, extrapolated straight past both ends."""

    def __init__(self, points: np.ndarray, heading: float | None = None) -> None:
        """heading: the direction of a path that never moves (a car standing all log: its
        logged heading), which has no direction of its own; default +x."""
        p = np.asarray(points, np.float64).reshape(-1, 2)
        keep = [0]
        for i in range(1, len(p)):  # drop standstill jitter (< 5 cm): no direction there
            if np.hypot(*(p[i] - p[keep[-1]])) > 0.05:
                keep.append(i)
        p = p[keep]
        if len(p) == 1:
            h = 0.0 if heading is None else float(heading)
            p = np.concatenate([p, p + 1e-3 * np.array([math.cos(h), math.sin(h)])])
        self.points = p  # (K, 2)
        seg = np.diff(p, axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)  # (K-1,)
        self.u = seg / self.seg_len[:, None]  # (K-1, 2) unit directions
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_len)])  # (K,)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (..., 2) and unit tangents (..., 2) at arc lengths s (...)."""
        s = np.asarray(s, np.float64)
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.u) - 1)
        u = self.u[i]
        return self.points[i] + (s - self.s[i])[..., None] * u, u

    def project(self, xy: np.ndarray) -> tuple[float, float]:
        """(arc length, signed lateral offset + left) of the nearest path point to xy (2,);
        past the ends the straight extensions count."""
        rel = np.asarray(xy, np.float64) - self.points[:-1]  # (K-1, 2)
        t = np.einsum("kd,kd->k", rel, self.u)
        lo = np.where(np.arange(len(t)) == 0, -np.inf, 0.0)
        hi = np.where(np.arange(len(t)) == len(t) - 1, np.inf, self.seg_len)
        tc = np.clip(t, lo, hi)
        d = rel - tc[:, None] * self.u
        k = int(np.argmin(np.einsum("kd,kd->k", d, d)))
        lat = float(self.u[k, 0] * d[k, 1] - self.u[k, 1] * d[k, 0])
        return float(self.s[k] + tc[k]), lat


# ----------------------------------------------------------------------------- the map


@dataclass(frozen=True)
class RoadGeometry:
    """A scene's lane centres and road edges as segments, for the per-step event tests."""

    ca: np.ndarray  # (G, 2) lane-centre segment starts
    cb: np.ndarray  # (G, 2) ends
    cu: np.ndarray  # (G, 2) unit directions (the driving direction)
    cpoly: np.ndarray  # (G,) int: the polyline of each segment
    ea: np.ndarray  # (E, 2) road-edge segment starts
    eb: np.ndarray  # (E, 2) ends
    feature_id: np.ndarray  # (M,) int64 per polyline
    areas: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    """AV2's drivable-area polygons, per area its outline's edge starts / ends (K, 2) each;
    empty for maps whose road edges are lines (module docstring)."""

    @staticmethod
    def of(scene: Scene) -> RoadGeometry:
        road = scene.road

        def segs(kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            rows = np.flatnonzero(road.kind == MAP_KINDS.index(kind))
            pts = road.points[rows].astype(np.float64)
            ok = road.valid[rows, 1:] & road.valid[rows, :-1]
            a, b = pts[:, :-1][ok], pts[:, 1:][ok]
            poly = np.broadcast_to(rows[:, None], ok.shape)[ok]
            keep = np.linalg.norm(b - a, axis=-1) > 1e-6
            return a[keep], b[keep], poly[keep]

        ca, cb, cpoly = segs("centre")
        ea, eb, _ = segs("road_edge")
        d = cb - ca
        cu = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
        areas = []
        if scene.env in AREA_EDGE_ENVS:  # road edges = drivable-area outlines (closed)
            rows = np.flatnonzero(road.kind == MAP_KINDS.index("road_edge"))
            for fid in np.unique(road.feature_id[rows]):
                rr = rows[road.feature_id[rows] == fid]  # the area's pieces, in order
                pts = np.concatenate([road.points[i][road.valid[i]] for i in rr]).astype(float)
                if len(pts) >= 3:
                    areas.append((pts, np.roll(pts, -1, axis=0)))  # closes the ring
        fids = np.asarray(road.feature_id, np.int64)
        return RoadGeometry(ca, cb, cu, cpoly, ea, eb, fids, tuple(areas))

    def nearest_centre(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G, 2) nearest point of every centre segment to xy (2,), and (G,) distances."""
        rel = np.asarray(xy, np.float64) - self.ca
        seg = self.cb - self.ca
        t = np.clip(np.einsum("gd,gd->g", rel, seg) / np.einsum("gd,gd->g", seg, seg), 0, 1)
        q = self.ca + t[:, None] * seg
        return q, np.linalg.norm(q - xy, axis=-1)

    def lane_of(self, xy: np.ndarray, heading: float) -> int:
        """The polyline of the lane the pose is on (motionlm.lanes' rule), -1 if none."""
        if len(self.ca) == 0:
            return -1
        _, dist = self.nearest_centre(xy)
        cos = self.cu @ np.array([math.cos(heading), math.sin(heading)])
        cand = (dist < LANE_MATCH_RADIUS) & (cos > math.cos(LANE_MAX_HEADING_ERROR))
        if not cand.any():
            return -1
        return int(self.cpoly[np.argmin(np.where(cand, dist, np.inf))])

    def off_road(self, xy: np.ndarray, heading: float, length: float, width: float) -> bool:
        """Whether the box leaves the drivable area (module docstring)."""
        if self.areas:
            c = box_corners(np.asarray(xy, np.float64), np.float64(heading), length, width)
            inside = np.zeros(4, bool)
            for a, b in self.areas:
                inside |= points_in_polygon(c, a, b)
            if inside.all():
                return False
            a = np.concatenate([a for a, _ in self.areas])
            b = np.concatenate([b for _, b in self.areas])
            return bool((_point_segment_distance(c[~inside], a, b) > AREA_TOLERANCE_M).any())
        if len(self.ca) == 0:
            return True
        q, dist = self.nearest_centre(xy)
        k = int(np.argmin(dist))
        if dist[k] > OFFROAD_NO_LANE_M:
            return True
        if len(self.ea) == 0:
            return False
        corners = box_corners(np.asarray(xy, np.float64), np.float64(heading), length, width)
        return bool(segments_cross(q[k][None], corners, self.ea, self.eb).any())


def points_in_polygon(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) bool: points p (N, 2) inside the polygon of edges a->b (K, 2) (even-odd rule)."""
    px, py = p[:, None, 0], p[:, None, 1]
    up = (a[None, :, 1] > py) != (b[None, :, 1] > py)  # (N, K) edges straddling the ray
    with np.errstate(divide="ignore", invalid="ignore"):
        x = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (
            b[None, :, 1] - a[None, :, 1]
        )
    return ((up & (px < x)).sum(1) % 2) == 1


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) distance of each point p (N, 2) to the nearest of the segments a->b (K, 2)."""
    d = b - a  # (K, 2)
    rel = p[:, None] - a[None]  # (N, K, 2)
    t = np.clip((rel * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(rel - t[..., None] * d, axis=-1).min(1)


def segments_cross(p: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, E) bool: does segment p->q (N rows, p broadcast) properly cross segment a->b?"""
    p, q = np.broadcast_arrays(np.asarray(p, np.float64), np.asarray(q, np.float64))

    def orient(o: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        return (u[..., 0] - o[..., 0]) * (w[..., 1] - o[..., 1]) - (u[..., 1] - o[..., 1]) * (
            w[..., 0] - o[..., 0]
        )

    P, Q = p[:, None], q[:, None]  # (N, 1, 2)
    A, B = a[None], b[None]  # (1, E, 2)
    d1, d2 = orient(A, B, P), orient(A, B, Q)
    d3, d4 = orient(P, Q, A), orient(P, Q, B)
    return (d1 * d2 < 0) & (d3 * d4 < 0)


# ----------------------------------------------------------------------------- scenes


class SceneSource:
    """Scenes of several converted datasets in a fixed order, loaded on demand."""

    def __init__(self, items: list[tuple[Any, int]] | None = None, scenes: list | None = None):
        self._items = items or []
        self._scenes = list(scenes or [])

    @staticmethod
    def from_dirs(dirs: Sequence[str | os.PathLike]) -> SceneSource:
        from pathlib import Path

        from motionlm.dataset import Dataset

        if isinstance(dirs, str | os.PathLike):
            dirs = [dirs]
        if not dirs:
            raise ReplayError("replay: no data dir given (--data DIR [DIR ...])")
        items: list[tuple[Any, int]] = []
        for d in dirs:
            p = Path(d)
            if not p.is_dir():
                raise ReplayError(f"replay: data dir {p} does not exist")
            if not (p / "meta" / "info.json").is_file():
                raise ReplayError(
                    f"replay: {p} is not a converted dataset (no meta/info.json); make one with "
                    "`motionlm data convert`"
                )
            ds = Dataset(p)
            if len(ds) == 0:
                raise ReplayError(f"replay: data dir {p} holds no scenes")
            items += [(ds, i) for i in range(len(ds))]
        return SceneSource(items=items)

    def __len__(self) -> int:
        return len(self._scenes) or len(self._items)

    def __getitem__(self, i: int) -> Scene:
        if self._scenes:
            return self._scenes[i]
        ds, j = self._items[i]
        return ds[j]

    def name(self, i: int) -> str:
        if self._scenes:
            return f"scene {i} ({self._scenes[i].scene_id})"
        ds, j = self._items[i]
        return f"{ds.root} scene {j}" if hasattr(ds, "root") else f"scene {j}"


def resolve_ego(scene: Scene, ego: int | str | None, where: str) -> int:
    """The ego's agent index: None / "sdc" = the ROLE_SDC agent (scene.ego without roles),
    an int = an agent index, "track:<id>" = the agent with that track id."""
    tr = scene.tracks
    if ego is None or str(ego).lower() == "sdc":
        sdc = np.flatnonzero(tr.role & ROLE_SDC)
        idx = int(sdc[0]) if sdc.size else int(scene.ego)
    elif isinstance(ego, str) and ego.startswith("track:"):
        tid = int(ego.split(":", 1)[1])
        hit = np.flatnonzero(tr.track_id == tid)
        if hit.size == 0:
            raise ReplayError(f"replay: {where} has no agent with track id {tid} (field ego)")
        idx = int(hit[0])
    else:
        try:
            idx = int(ego)
        except (TypeError, ValueError):
            raise ReplayError(
                f"replay: ego={ego!r}: expected 'sdc', an agent index or 'track:<id>'"
            ) from None
        if not 0 <= idx < tr.num_agents:
            raise ReplayError(
                f"replay: {where} has {tr.num_agents} agents; ego={idx} is out of range"
            )
    cs = max(int(scene.current_step), 0)
    if not tr.valid[idx, cs]:
        raise ReplayError(
            f"replay: {where}: the ego (agent {idx}, track {int(tr.track_id[idx])}) is not "
            f"valid at current_step={cs} (field tracks.valid)"
        )
    return idx


# ----------------------------------------------------------------------------- the env


class ReplayVehicle:
    """The ego as policies read it (highway-env's Vehicle attributes)."""

    def __init__(self, length: float, width: float) -> None:
        self.LENGTH, self.WIDTH = float(length), float(width)
        self.position = np.zeros(2)
        self.heading = 0.0
        self.speed = 0.0
        self.target_speed = 0.0
        self.crashed = False
        self.on_road = True

    @property
    def velocity(self) -> np.ndarray:
        return self.speed * np.array([math.cos(self.heading), math.sin(self.heading)])

    @property
    def direction(self) -> np.ndarray:
        return np.array([math.cos(self.heading), math.sin(self.heading)])


@dataclass(frozen=True)
class ReplayActionType:
    acceleration_range: tuple[float, float] = ACC_RANGE
    steering_range: tuple[float, float] = STEER_RANGE


class ReplayEnv:
    """Closed-loop replay of logged scenes (module docstring)."""

    OTHERS = ("log", "idm")
    EGO_CONTROLS = ("policy", "log")

    def __init__(
        self,
        scenes: Sequence[Scene] | SceneSource,
        ego: int | str | None = None,
        others: str = "log",
        ego_control: str = "policy",
    ) -> None:
        if others not in self.OTHERS:
            raise ReplayError(f"replay: others={others!r}; expected one of {self.OTHERS}")
        if ego_control not in self.EGO_CONTROLS:
            raise ReplayError(
                f"replay: ego_control={ego_control!r}; expected one of {self.EGO_CONTROLS}"
            )
        self.source = (
            scenes if isinstance(scenes, SceneSource) else SceneSource(scenes=list(scenes))
        )
        if len(self.source) == 0:
            raise ReplayError("replay: no scenes given")
        self.ego_spec, self.others, self.ego_control = ego, others, ego_control
        self.config: dict[str, Any] = {
            "policy_frequency": POLICY_HZ,
            "simulation_frequency": POLICY_HZ,
            "others": others,
            "ego_control": ego_control,
        }
        self.action_type = ReplayActionType()
        self.motionlm_name = ENV_NAME
        self.scene: Scene | None = None
        self.scene_index = -1
        self.vehicle = ReplayVehicle(5.0, 2.0)
        self.t = 0

    @classmethod
    def from_dirs(cls, dirs: Sequence[str | os.PathLike], **kw: Any) -> ReplayEnv:
        return cls(SceneSource.from_dirs(dirs), **kw)

    @property
    def _sc(self) -> Scene:
        """The scene of the current episode (ReplayError before the first reset)."""
        if self.scene is None:
            raise ReplayError("ReplayEnv: no scene yet (call reset() first)")
        return self.scene

    @property
    def unwrapped(self) -> ReplayEnv:
        return self

    @property
    def num_scenes(self) -> int:
        return len(self.source)

    @property
    def step_count(self) -> int:
        """The scene step index (current_step right after reset)."""
        return self.t

    @property
    def max_steps(self) -> int:
        return self.T - 1

    def close(self) -> None:
        self.scene = None

    # ------------------------------------------------------------------ reset / step
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        n = len(self.source)
        if options and "scene" in options:
            i = int(options["scene"]) % n
        else:
            i = (0 if seed is None else int(seed)) % n
        sc = self.source[i]
        where = self.source.name(i)
        if sc.dt <= 0 or abs(sc.dt * POLICY_HZ - 1.0) > 1e-6:
            raise ReplayError(f"replay: {where} has dt={sc.dt}; the replay runs at 0.1 s")
        self.scene, self.scene_index, self.seed = sc, i, seed
        self.where = where
        tr = sc.tracks
        self.T = tr.num_steps
        self.cs = max(int(sc.current_step), 0)
        if self.cs >= self.T - 1:
            raise ReplayError(
                f"replay: {where}: current_step={sc.current_step} leaves no step to drive "
                f"({self.T} steps)"
            )
        self.ego = resolve_ego(sc, self.ego_spec, where)
        self.geom = RoadGeometry.of(sc)
        self.xy = tr.xy.astype(np.float64).copy()  # (A, T, 2) simulated; the log until driven
        self.heading = tr.heading.astype(np.float64).copy()
        self.speed = tr.speed.astype(np.float64).copy()
        self.valid = tr.valid.copy()
        self.crashed = np.zeros_like(tr.valid)  # only the ego's row is simulated
        self.on_road = tr.on_road.copy()
        self.on_road[self.ego] = True
        self.red_light = np.zeros(self.T, bool)
        self.t = self.cs
        e = self.ego
        self.vehicle = ReplayVehicle(float(tr.length[e]), float(tr.width[e]))
        self._idm: dict[int, list[float]] = {}  # agent -> [arc, speed] once switched to IDM
        self._paths: dict[int, Path2D] = {}
        self._sync_vehicle()
        self._events(self.t)
        return self._obs(), self._info()

    def _sync_vehicle(self) -> None:
        v, e, t = self.vehicle, self.ego, self.t
        v.position = self.xy[e, t].copy()
        v.heading = float(self.heading[e, t])
        v.speed = float(self.speed[e, t])
        v.crashed = bool(self.crashed[e, t])
        v.on_road = bool(self.on_road[e, t])

    def _obs(self) -> np.ndarray:
        v = self.vehicle
        return np.array([*v.position, v.heading, v.speed], np.float32)

    def _info(self) -> dict[str, Any]:
        v = self.vehicle
        return {
            "scene": self._sc.scene_id,
            "scene_step": self.t,
            "crashed": v.crashed,
            "on_road": v.on_road,
            "red_light": bool(self.red_light[self.t]),
        }

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self.scene is None:
            raise ReplayError("replay: step() before reset()")
        if self.t >= self.T - 1:
            raise ReplayError(
                f"replay: {self.where} ended at step {self.t} (truncated); call reset()"
            )
        t, e = self.t, self.ego
        tr = self._sc.tracks
        if self.ego_control == "log":
            if tr.valid[e, t + 1]:
                nxt = VehicleState(tr.xy[e, t + 1].astype(np.float64), float(tr.heading[e, t + 1]),
                                   float(tr.speed[e, t + 1]))  # fmt: skip
            else:
                nxt = VehicleState(self.xy[e, t], float(self.heading[e, t]), 0.0)
        else:
            acc, steer = from_env_action(action, ACC_RANGE, STEER_RANGE)
            v = self.vehicle
            cur = VehicleState(np.array(v.position, np.float64), float(v.heading), float(v.speed))
            nxt = bicycle_step(cur, float(acc), float(steer), 1.0 / POLICY_HZ, WHEELBASE)
        if self.others == "idm":
            self._idm_step(t)
        self.t = t + 1
        self.xy[e, t + 1] = nxt.xy
        self.heading[e, t + 1] = float(wrap_angle(np.float64(nxt.heading)))
        self.speed[e, t + 1] = nxt.speed
        self.valid[e, t + 1] = True
        self._sync_vehicle()
        self.vehicle.heading = float(nxt.heading)  # unwrapped, as highway-env keeps it
        self._events(t + 1)
        truncated = self.t >= self.T - 1
        return self._obs(), 0.0, False, truncated, self._info()

    # ------------------------------------------------------------------ events
    def _events(self, t: int) -> None:
        e, tr = self.ego, self._sc.tracks
        if t < self.cs:
            return
        L, W = float(tr.length[e]), float(tr.width[e])
        xy, h = self.xy[e, t], float(self.heading[e, t])
        others = self.valid[:, t].copy()
        others[e] = False
        hit = False
        if others.any():
            idx = np.flatnonzero(others)
            near = np.linalg.norm(self.xy[idx, t] - xy, axis=-1) < 0.5 * (
                math.hypot(L, W) + np.hypot(tr.length[idx], tr.width[idx])
            )
            idx = idx[near]
            if idx.size:
                mine = box_corners(xy, np.float64(h), L, W)
                theirs = box_corners(
                    self.xy[idx, t], self.heading[idx, t], tr.length[idx], tr.width[idx]
                )
                hit = bool(boxes_overlap(mine[None], theirs).any())
        prev = bool(self.crashed[e, t - 1]) if t > self.cs else False
        self.crashed[e, t] = prev or hit
        self.on_road[e, t] = not self.geom.off_road(xy, h, L, W)
        if t > self.cs:
            self.red_light[t] = self._ran_red(t)
        self.vehicle.crashed = bool(self.crashed[e, t])
        self.vehicle.on_road = bool(self.on_road[e, t])

    def _ran_red(self, t: int) -> bool:
        sig = self._sc.signals
        if sig is None or sig.num_signals == 0:
            return False
        e = self.ego
        p0, p1 = self.xy[e, t - 1], self.xy[e, t]
        lanes = {
            self.geom.lane_of(p0, float(self.heading[e, t - 1])),
            self.geom.lane_of(p1, float(self.heading[e, t])),
        } - {-1}
        for poly in lanes:
            fid = self.geom.feature_id[poly]
            for q in np.flatnonzero(sig.lane_id == fid):
                if int(sig.state[q, t]) not in STOP_STATES:
                    continue
                stop = sig.stop_xy[q].astype(np.float64)
                seg = np.flatnonzero(self.geom.cpoly == poly)
                _, dist = self.geom.nearest_centre(stop)
                u = self.geom.cu[seg[np.argmin(dist[seg])]]
                d0, d1 = float((p0 - stop) @ u), float((p1 - stop) @ u)
                lat = abs(float(u[0] * (p1 - stop)[1] - u[1] * (p1 - stop)[0]))
                if d0 < 0.0 <= d1 and lat < STOP_LATERAL_M:
                    return True
        return False

    # ------------------------------------------------------------------ IDM others
    def _path(self, i: int) -> Path2D:
        p = self._paths.get(i)
        if p is None:
            tr = self._sc.tracks
            ok = tr.valid[i]
            p = Path2D(tr.xy[i][ok], heading=float(tr.heading[i][ok][0]) if ok.any() else None)
            self._paths[i] = p
        return p

    def _ego_lead(self, i: int, t: int, s_i: float, ego_xy: np.ndarray) -> tuple[float, float]:
        """(bumper gap, ego's arc) along agent i's path when the ego is its lead, else inf."""
        tr, e = self._sc.tracks, self.ego
        path = self._path(i)
        s_e, lat = path.project(ego_xy)
        tol = 0.5 * (tr.width[i] + tr.width[e]) + 0.3
        gap = s_e - s_i - 0.5 * (tr.length[i] + tr.length[e])
        if abs(lat) < tol and s_e > s_i and gap < IDM_REACH_M:
            return float(gap), s_e
        return math.inf, s_e

    def _idm_step(self, t: int) -> None:
        """Advance the IDM followers to t+1 (and switch new ones); see the module docstring."""
        tr, e = self._sc.tracks, self.ego
        dt = 1.0 / POLICY_HZ
        ego_xy, ego_v = self.xy[e, t], self.vehicle.velocity
        cand = (
            self.valid[:, t]
            & tr.valid[:, t + 1]
            & np.isin(tr.agent_type, _VEHICLES)
            & (np.linalg.norm(self.xy[:, t] - ego_xy, axis=-1) < IDM_REACH_M + 10.0)
        )
        cand[e] = False
        for i in (int(k) for k in np.flatnonzero(cand)):
            if i in self._idm or self._path(i).length < 1.0:
                continue
            path = self._path(i)
            s_i, _ = path.project(self.xy[i, t])
            gap, s_e = self._ego_lead(i, t, s_i, ego_xy)
            if not math.isfinite(gap):
                continue
            mine = box_corners(tr.xy[i, t + 1], tr.heading[i, t + 1], tr.length[i], tr.width[i])
            ego_box = box_corners(ego_xy, np.float64(self.heading[e, t]), tr.length[e], tr.width[e])
            hits = bool(boxes_overlap(mine, ego_box))
            v = float(self.speed[i, t])
            _, u = path.at(np.array(s_i))
            a_idm = idm_acceleration(v, max(v, 1.0), gap, float((v * u - ego_v) @ u))
            a_log = (float(tr.speed[i, t + 1]) - v) / dt
            s_log, _ = path.project(tr.xy[e, t]) if tr.valid[e, t] else (math.inf, 0.0)
            behind = s_e < s_log - IDM_BEHIND_LOG_M
            if hits or (behind and a_idm < a_log):
                self._idm[i] = [s_i, v]
        for i, state in self._idm.items():
            if not tr.valid[i, t + 1]:
                self.valid[i, t + 1] = False
                continue
            s, v = state
            path = self._path(i)
            gap, _ = self._ego_lead(i, t, s, ego_xy)
            _, u = path.at(np.array(s))
            v_log = float(tr.speed[i, t + 1])
            a = min(
                (v_log - v) / dt,
                idm_acceleration(v, max(v_log, 1.0), gap, float((v * u - ego_v) @ u)),
            )
            a = float(np.clip(a, -IDM_ACC_MAX, IDM_COMFORT_ACC_MAX))
            v1 = max(v + a * dt, 0.0)
            s1 = s + 0.5 * (v + v1) * dt
            xy, u1 = path.at(np.array(s1))
            self.xy[i, t + 1] = xy
            self.heading[i, t + 1] = math.atan2(u1[1], u1[0])
            self.speed[i, t + 1] = v1
            state[0], state[1] = s1, v1

    @property
    def idm_agents(self) -> list[int]:
        """The agents that switched to IDM in this episode (others="idm")."""
        return sorted(self._idm)

    # ------------------------------------------------------------------ episode outputs
    def episode_extras(self) -> dict[str, Any]:
        """What the metrics need beyond the recorded scene: the logged ego route, red-light
        events per step and the source scene's id (steps 0..step_count)."""
        tr, e, n = self._sc.tracks, self.ego, self.t + 1
        return {
            "route_xy": tr.xy[e, :n].astype(np.float64),
            "route_valid": tr.valid[e, :n].copy(),
            "red_light": self.red_light[:n].copy(),
            "source_scene": str(self._sc.scene_id),
        }

    def make_recorder(self, ego_label: str = "learner", **_: Any) -> ReplayRecorder:
        return ReplayRecorder(self, ego_label)

    def make_expert(self) -> ReplayExpert:
        return ReplayExpert(self)


# ----------------------------------------------------------------------------- recorder


class ReplayRecorder:
    """SceneRecorder's interface over a ReplayEnv: record / num_steps / scene / recent_scene
    / reset. Scenes carry the real map, the log's agent types, sizes, roles and track ids,
    the signals of the recorded steps and the log's current_step; env "replay"."""

    def __init__(self, env: Any, ego_label: str = "learner", history_capacity: int = 64) -> None:
        if ego_label not in DRIVER_LABELS:
            raise ValueError(f"ReplayRecorder: unknown ego_label {ego_label!r}")
        self.env = env.unwrapped
        self.ego_label = ego_label
        self.history_capacity = int(history_capacity)
        self.reset()

    def reset(self) -> None:
        """Forget the log and record the env's steps 0..step_count (the logged history)."""
        self._steps: list[tuple[np.ndarray, ...]] = []
        for k in range(self.env.t + 1):
            self._snap(k)

    def _snap(self, k: int) -> None:
        u = self.env
        self._steps.append(
            (
                u.xy[:, k].astype(np.float32),
                wrap_angle(u.heading[:, k]).astype(np.float32),
                u.speed[:, k].astype(np.float32),
                u.valid[:, k].copy(),
                u.crashed[:, k].copy(),
                u.on_road[:, k].copy(),
            )
        )

    def record(self) -> None:
        """Log the env's current step (call after every env.step)."""
        if len(self._steps) > self.env.t:
            raise ValueError(
                f"ReplayRecorder.record: step {self.env.t} is already recorded (one record "
                "per env.step)"
            )
        self._snap(self.env.t)

    @property
    def num_steps(self) -> int:
        return len(self._steps)

    def _make(self, lo: int, scene_id: str, seed: int, env_name: str | None, cs: int) -> Scene:
        u = self.env
        log = u.scene
        tr = log.tracks
        steps = self._steps[lo:]
        xy, heading, speed, valid, crashed, on_road = (np.stack(x, 1) for x in zip(*steps))
        xy = np.where(valid[..., None], xy, 0.0).astype(np.float32)
        driver = np.full(tr.num_agents, _LOGGED, np.int8)
        driver[u.ego] = DRIVER_LABELS.index(self.ego_label)
        tracks = AgentTracks(
            xy=xy,
            heading=np.where(valid, heading, 0.0).astype(np.float32),
            speed=np.where(valid, speed, 0.0).astype(np.float32),
            valid=valid,
            crashed=crashed & valid,
            on_road=on_road,
            length=tr.length.copy(),
            width=tr.width.copy(),
            agent_type=tr.agent_type.copy(),
            driver=driver,
            track_id=tr.track_id.copy(),
            role=tr.role.copy(),
        )
        n = len(self._steps)
        sig = log.signals
        if sig is not None:
            sig = TrafficSignals(sig.lane_id, sig.stop_xy, sig.state[:, lo:n].copy())
        return Scene(
            scene_id=str(scene_id),
            env=str(env_name or ENV_NAME),
            seed=int(seed),
            dt=float(log.dt),
            ego=int(u.ego),
            tracks=tracks,
            road=log.road,
            current_step=cs,
            signals=sig,
        )

    def scene(
        self, scene_id: str, seed: int = -1, env_name: str | None = None, validate: bool = True
    ) -> Scene:
        """Steps 0..num_steps-1 as a Scene (current_step = the log's)."""
        if not self._steps:
            raise ValueError("ReplayRecorder.scene: nothing recorded")
        sc = self._make(0, scene_id, seed, env_name, int(self.env.cs))
        return sc.validate() if validate else sc

    def recent_scene(self, history_steps: int, scene_id: str = "live") -> Scene:
        """The last H+1 recorded steps (t0 = the last one), current_step -1. Not validated."""
        n = int(history_steps) + 1
        if n > self.history_capacity:
            raise ValueError(
                f"recent_scene: history_steps={history_steps} needs history_capacity >= {n}"
            )
        return self._make(max(len(self._steps) - n, 0), scene_id, -1, None, -1)


# ----------------------------------------------------------------------------- expert


class ReplayExpert:
    """The log as an expert: the logged ego continuation re-aligned to the visited state.

    `continuation(env, S)`: from the ego's current position, its longitudinal and lateral
    offsets to the logged path (the arc length against where the log was at this step, the
    signed distance across the path) are blended out with a raised cosine over
    EXPERT_BLEND_S; afterwards it is the logged path at the logged arc lengths (past the log's
    end: straight on at the last logged speed). Same return as `motionlm.sim.Expert`:
    xy (S, 2), heading (S,), speed (S,), world frame, steps t+1..t+S.
    `act(vehicle)`: [acc, steer] tracking the first second of it with the plan controller.
    """

    def __init__(self, env: Any) -> None:
        self.env = env.unwrapped
        self.dt = 1.0 / POLICY_HZ
        self.cfg = ControllerConfig()
        self._key: tuple | None = None  # (scene index, scene id, ego) of the log arrays

    def _sync(self) -> None:
        """The logged path of the env's current scene and ego: one expert serves every
        episode of an env (a DAgger round makes it once, before the first reset)."""
        u = self.env
        if u.scene is None:
            raise ReplayError("ReplayExpert: the replay env has no scene yet (call reset())")
        key = (int(u.scene_index), str(u.scene.scene_id), int(u.ego))
        if key == self._key:
            return
        tr, e = u.scene.tracks, u.ego
        ok = tr.valid[e]
        steps = np.flatnonzero(ok)
        self.path = Path2D(tr.xy[e][ok], heading=float(tr.heading[e, steps[0]]))
        s = np.array([self.path.project(p)[0] for p in tr.xy[e][ok]])
        s = np.maximum.accumulate(s)
        self.s_log = np.interp(np.arange(tr.num_steps), steps, s)  # (T,) arc per step
        self.v_end = float(max(tr.speed[e, steps[-1]], 0.0))
        self._key = key

    def _s_at(self, k: np.ndarray) -> np.ndarray:
        T = len(self.s_log)
        past = np.maximum(k - (T - 1), 0)
        return self.s_log[np.minimum(k, T - 1)] + past * self.v_end * self.dt

    def continuation(
        self, env: Any, horizon_steps: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self._sync()
        u = env.unwrapped
        v = u.vehicle
        S, t = int(horizon_steps), int(u.t)
        p = np.array(v.position, np.float64)
        s_p, lat_p = self.path.project(p)
        k = np.arange(1, S + 1)
        blend = round(EXPERT_BLEND_S / self.dt)
        w = 0.5 * (1.0 + np.cos(np.pi * np.minimum(k / blend, 1.0)))  # (S,) 1 -> 0
        s = self._s_at(t + k) + (s_p - self.s_log[min(t, len(self.s_log) - 1)]) * w
        s = np.maximum.accumulate(np.maximum(s, s_p))  # never back along the path
        base, tang = self.path.at(s)
        normal = np.stack([-tang[:, 1], tang[:, 0]], -1)
        xy = base + (lat_p * w)[:, None] * normal  # (S, 2)
        d = np.diff(np.concatenate([p[None], xy]), axis=0)
        step = np.linalg.norm(d, axis=-1)
        tang_h = np.arctan2(tang[:, 1], tang[:, 0])
        heading = np.where(step > 1e-3, np.arctan2(d[:, 1], d[:, 0]), tang_h)
        return xy, wrap_angle(heading), step / self.dt

    def act(self, vehicle: Any) -> np.ndarray:
        xy, _, _ = self.continuation(self.env, round(1.0 / self.dt))
        st = VehicleState.of(vehicle)
        dense = np.concatenate([st.xy[None], xy])
        return np.array(track(st, dense, 0, self.cfg), np.float64)


def make_replay_env(
    data: Sequence[str | os.PathLike] | str,
    ego: int | str | None = None,
    others: str = "log",
    ego_control: str = "policy",
) -> ReplayEnv:
    """The replay env over converted dataset dirs (what `motionlm eval --env replay` makes)."""
    return ReplayEnv.from_dirs([data] if isinstance(data, str) else list(data), ego=ego,
                               others=others, ego_control=ego_control)  # fmt: skip


__all__ = [
    "ENV_NAME",
    "Path2D",
    "ReplayEnv",
    "ReplayError",
    "ReplayExpert",
    "ReplayRecorder",
    "ReplayVehicle",
    "RoadGeometry",
    "SceneSource",
    "idm_acceleration",
    "make_replay_env",
    "resolve_ego",
    "segments_cross",
]
