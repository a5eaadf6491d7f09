"""Log every actor of a highway-env road, step by step, into `Scene`s.

    env.reset(seed=s); rec = SceneRecorder(env); rec.reset()      # logs step 0
    while not done:
        ...; env.step(action); rec.record()
    scene = rec.scene(scene_id="highway-000007", seed=s)          # whole episode, validated
    recent = rec.recent_scene(history_steps=10)                   # last 11 steps (closed loop)

Track ids are our own attribute on each vehicle (`motionlm_track_id`), assigned on first
sight in road order, so they are stable and never reused (unlike `id()`). A vehicle that
appears later or disappears is invalid outside the steps it was seen. The ego (the first
controlled vehicle) is labelled `ego_label` ("expert" by default, "learner" in closed loop);
NPCs carry their driver label (`motionlm.sim.drivers.driver_label`).
"""

from __future__ import annotations

import itertools
import logging
import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from motionlm.scene import AGENT_TYPES, DRIVER_LABELS, AgentTracks, RoadMap, Scene, wrap_angle
from motionlm.sim.drivers import driver_label
from motionlm.sim.roadmap import road_lines, road_map

log = logging.getLogger(__name__)

TRACK_ATTR = "motionlm_track_id"
_OWNER_ATTR = "motionlm_track_owner"
_CAR = AGENT_TYPES.index("car")
_TOKENS = itertools.count(1)


# Off-road is the centre outside the drivable area, the union of the road network's lanes,
# with two allowances for where highway-env's lane shapes do not meet:
# - within JUNCTION_REACH_M of a lane's start or end the lane is JUNCTION_MARGIN_M wider
#   (a roundabout's entry curve and its ring leave corners of up to 0.2 m between them);
# - a lane that ends where no other lane starts (the road leaves the map) goes on beyond
#   its end, and one that starts where no lane ends reaches back before its start.
JUNCTION_REACH_M = 8.0
JUNCTION_MARGIN_M = 0.5


def on_drivable_area(vehicle: Any) -> bool:
    """Whether a highway-env vehicle's centre is on the drivable area (see above).

    highway-env's own `vehicle.on_road` asks only the vehicle's current lane (the one it was
    assigned at its last step), so a car crossing from a roundabout's ring onto an exit, or
    between the segments of a merge, reads as off the road while it is on the next lane, and
    a car past the last lane of its route reads as off the road though the map just ends
    there. The current lane is asked first (the common case) and the others when it says no.
    """
    if vehicle.on_road:
        return True
    network = getattr(getattr(vehicle, "road", None), "network", None)
    if network is None:
        return False
    graph = network.graph
    ends = {to for nxt in graph.values() for to in nxt}  # nodes some lane ends at
    position = vehicle.position
    for start, nxt in graph.items():
        open_before = start not in ends  # no lane arrives at the start node: the map begins
        for end, lanes in nxt.items():
            open_after = not graph.get(end)  # no lane leaves the end node: the map ends
            for lane in lanes:
                s, lat = lane.local_coordinates(position)
                lo = -math.inf if open_before else -lane.VEHICLE_LENGTH
                hi = math.inf if open_after else lane.length + lane.VEHICLE_LENGTH
                if not lo <= s < hi:
                    continue
                near_joint = s < JUNCTION_REACH_M or s > lane.length - JUNCTION_REACH_M
                margin = JUNCTION_MARGIN_M if near_joint else 0.0
                if abs(lat) <= lane.width_at(s) / 2 + margin:
                    return True
    return False


@dataclass(frozen=True)
class _Step:
    """One logged frame: n vehicles present."""

    track: np.ndarray  # (n,) int32 track ids
    xy: np.ndarray  # (n, 2) float64
    heading: np.ndarray  # (n,) float64, wrapped
    speed: np.ndarray  # (n,)
    crashed: np.ndarray  # (n,) bool
    on_road: np.ndarray  # (n,) bool


class SceneRecorder:
    """Records all vehicles of `env.unwrapped.road` (see module docstring).

    `history_capacity` bounds the ring buffer that `recent_scene` reads (H + 1 <= capacity).
    `map_margin` (m) is how far around the vehicles the map is cropped on straight roads.
    """

    def __init__(
        self,
        env: Any,
        ego_label: str = "expert",
        history_capacity: int = 64,
        map_margin: float = 100.0,
    ) -> None:
        if ego_label not in DRIVER_LABELS:
            raise ValueError(
                f"SceneRecorder: unknown ego_label {ego_label!r}; known {DRIVER_LABELS}"
            )
        self.env = env
        self.ego_label = ego_label
        self.history_capacity = int(history_capacity)
        self.map_margin = float(map_margin)
        self.reset()

    # ---------------------------------------------------------------- logging
    def reset(self) -> None:
        """Forget the log and record the current (post-reset) state as step 0."""
        self._steps: list[_Step] = []
        self._recent: deque[_Step] = deque(maxlen=self.history_capacity)
        self._next_id = 0
        self._token = next(_TOKENS)  # which recorder (and which reset) tagged a vehicle
        # per track id: static attributes, in first-seen order
        self._length: list[float] = []
        self._width: list[float] = []
        self._driver: list[int] = []
        self._type: list[int] = []
        self._ego_id = -1
        self._map_cache: dict[Any, RoadMap] = {}
        self._full_map: RoadMap | None = None
        self._lines: list | None = None  # the road's sampled lines, cropped per replan
        self._straight = self._is_straight()
        self.record()

    def _is_straight(self) -> bool:
        from highway_env.road.lane import StraightLane

        lanes = self.env.unwrapped.road.network.lanes_list()
        return (
            bool(lanes)
            and all(type(la) is StraightLane for la in lanes)
            and (max(la.length for la in lanes) > 1000.0)
        )

    def _tag(self, v: Any, is_ego: bool) -> int:
        d = v.__dict__
        tid = d.get(TRACK_ATTR)
        if tid is None or d.get(_OWNER_ATTR) != self._token:
            tid = self._next_id
            self._next_id += 1
            d[TRACK_ATTR] = tid
            d[_OWNER_ATTR] = self._token
            self._length.append(float(v.LENGTH))
            self._width.append(float(v.WIDTH))
            label = self.ego_label if is_ego else driver_label(v)
            self._driver.append(DRIVER_LABELS.index(label) if label in DRIVER_LABELS else 1)
            self._type.append(_CAR)
        return int(tid)

    def record(self) -> None:
        """Log the current state of every vehicle (call after every env.step)."""
        u = self.env.unwrapped
        vs = u.road.vehicles
        ego = u.vehicle
        ids = np.fromiter((self._tag(v, v is ego) for v in vs), np.int32, len(vs))
        if self._ego_id < 0:
            self._ego_id = int(ego.__dict__[TRACK_ATTR])
        st = _Step(
            track=ids,
            xy=np.array([v.position for v in vs], np.float64).reshape(len(vs), 2),
            heading=wrap_angle(np.fromiter((v.heading for v in vs), np.float64, len(vs))),
            speed=np.fromiter((v.speed for v in vs), np.float64, len(vs)),
            crashed=np.fromiter((v.crashed for v in vs), bool, len(vs)),
            on_road=np.fromiter((on_drivable_area(v) for v in vs), bool, len(vs)),
        )
        self._steps.append(st)
        self._recent.append(st)

    @property
    def num_steps(self) -> int:
        return len(self._steps)

    # ---------------------------------------------------------------- scenes
    def _tracks(self, steps: list[_Step]) -> tuple[AgentTracks, int]:
        """Assemble steps into AgentTracks over the agents seen in them (first-seen order)."""
        T = len(steps)
        all_ids = np.concatenate([s.track for s in steps])  # (K,)
        step_of = np.repeat(np.arange(T), [len(s.track) for s in steps])  # (K,)
        uniq, first = np.unique(all_ids, return_index=True)
        order = uniq[np.argsort(first, kind="stable")]  # (A,) track ids in first-seen order
        # Ego first among equals is not required; keep first-seen order, record its index.
        lut = np.full(int(order.max()) + 1, -1, np.int64)
        lut[order] = np.arange(len(order))
        a_of = lut[all_ids]  # (K,)
        A = len(order)
        xy = np.zeros((A, T, 2), np.float32)
        heading = np.zeros((A, T), np.float32)
        speed = np.zeros((A, T), np.float32)
        valid = np.zeros((A, T), bool)
        crashed = np.zeros((A, T), bool)
        on_road = np.zeros((A, T), bool)
        xy[a_of, step_of] = np.concatenate([s.xy for s in steps])
        heading[a_of, step_of] = np.concatenate([s.heading for s in steps])
        speed[a_of, step_of] = np.concatenate([s.speed for s in steps])
        valid[a_of, step_of] = True
        crashed[a_of, step_of] = np.concatenate([s.crashed for s in steps])
        on_road[a_of, step_of] = np.concatenate([s.on_road for s in steps])
        heading = wrap_angle(heading)
        sel = order
        tracks = AgentTracks(
            xy=xy,
            heading=heading,
            speed=speed,
            valid=valid,
            crashed=crashed,
            on_road=on_road,
            length=np.asarray(self._length, np.float32)[sel],
            width=np.asarray(self._width, np.float32)[sel],
            agent_type=np.asarray(self._type, np.int8)[sel],
            driver=np.asarray(self._driver, np.int8)[sel],
            track_id=order.astype(np.int32),
        )
        ego = int(lut[self._ego_id])
        return tracks, ego

    def _map_for(self, x_lo: float, x_hi: float) -> RoadMap:
        if not self._straight:
            if self._full_map is None:
                self._full_map = road_map(self.env)
            return self._full_map
        q = 50.0  # quantise the crop so consecutive replans share a cached map
        key = (np.floor((x_lo - self.map_margin) / q), np.ceil((x_hi + self.map_margin) / q))
        rm = self._map_cache.get(key)
        if rm is None:
            if len(self._map_cache) > 64:
                self._map_cache.clear()
            if self._lines is None:
                self._lines = road_lines(self.env)
            rm = road_map(self.env, x_range=(key[0] * q, key[1] * q), lines=self._lines)
            self._map_cache[key] = rm
        return rm

    def scene(
        self, scene_id: str, seed: int = -1, env_name: str | None = None, validate: bool = True
    ) -> Scene:
        """The whole episode as a Scene (map cropped to the x range the vehicles covered)."""
        if not self._steps:
            raise ValueError("SceneRecorder.scene: nothing recorded (call reset() after env.reset)")
        return self._make(self._steps, scene_id, seed, env_name, validate)

    def recent_scene(self, history_steps: int, scene_id: str = "live") -> Scene:
        """The last H+1 recorded steps (t0 = the last one), ego at `scene.ego`. Not validated."""
        n = int(history_steps) + 1
        if n > self.history_capacity:
            raise ValueError(
                f"recent_scene: history_steps={history_steps} needs history_capacity >= {n}, "
                f"recorder has {self.history_capacity}"
            )
        steps = list(self._recent)[-n:]
        return self._make(steps, scene_id, -1, None, validate=False)

    def _make(
        self, steps: list[_Step], scene_id: str, seed: int, env_name: str | None, validate: bool
    ) -> Scene:
        tracks, ego = self._tracks(steps)
        xs = tracks.xy[..., 0][tracks.valid]
        road = self._map_for(float(xs.min()), float(xs.max()))
        u = self.env.unwrapped
        sc = Scene(
            scene_id=str(scene_id),
            env=str(env_name or getattr(u, "motionlm_name", "") or type(u).__name__),
            seed=int(seed),
            dt=float(1.0 / u.config["policy_frequency"]),
            ego=ego,
            tracks=tracks,
            road=road,
        )
        return sc.validate() if validate else sc
