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
            on_road=np.fromiter((v.on_road for v in vs), bool, len(vs)),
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
