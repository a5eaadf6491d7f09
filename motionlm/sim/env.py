"""highway-env as the simulator of record: one constructor with our fixed conventions.

    from motionlm.sim import make_env
    env = make_env("highway", {"vehicles_count": 20, "duration": 10})
    env.reset(seed=3)
    obs, reward, terminated, truncated, info = env.step(env_action(env, [0.5, 0.0]))

Conventions (see docs/CONTRACTS.md):
- simulation_frequency == policy_frequency == 10 Hz: one `env.step` is one 0.1 s frame, and
  every frame is logged.
- `ContinuousAction` with acceleration in [-6, 6] m/s^2 and steering in [-pi/3, pi/3] rad (the
  ranges IDM vehicles use, so expert labels are never clipped). `env.step` takes the
  normalised action in [-1, 1]; `env_action` converts [acc, steer] in physical units.
- The ego gets a `target_speed` (IDM followers read it as v0; MOBIL needs it).
- Episodes are truncated by counting steps, not by the float `env.time`.
- merge-v0 / roundabout-v0 reward code breaks on a 2-D action: `_rewards` is overridden.
- The observation defaults to a cheap ego state vector (`EgoStateObservation`); motionlm reads
  `env.unwrapped.road.vehicles`, never observations.
- An optional driver population (`motionlm.sim.drivers.DriverMix`) replaces the NPCs on
  every reset, drawn from `env.np_random`, so `reset(seed=s)` stays bit-identical.

The returned object is the highway-env environment itself (no gymnasium wrappers), so
`env.unwrapped is env`.
"""

from __future__ import annotations

import itertools
import logging
from typing import Any

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.action import action_factory
from highway_env.envs.common.observation import ObservationType
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.envs.roundabout_env import RoundaboutEnv

from motionlm.sim.drivers import DriverMix, populate

log = logging.getLogger(__name__)

SIM_HZ = 10  # simulation == policy frequency: one env.step is one logged frame
DT = 1.0 / SIM_HZ
ACCEL_RANGE = (-6.0, 6.0)  # m/s^2, as IDMVehicle.ACC_MAX
STEER_RANGE = (-np.pi / 3, np.pi / 3)  # rad, as ControlledVehicle.MAX_STEERING_ANGLE
EGO_TARGET_SPEED = 30.0  # m/s; IDM clips it by each lane's speed limit

ENV_ALIASES: dict[str, str] = {
    "highway": "highway-v0",
    "highway-v0": "highway-v0",
    "merge": "merge-v0",
    "merge-v0": "merge-v0",
    "roundabout": "roundabout-v0",
    "roundabout-v0": "roundabout-v0",
}
UNSUPPORTED: dict[str, str] = {
    "intersection": (
        "intersection-v0 is not supported: its yielding is not IDM (it lives in "
        "highway_env/road/regulation.py, RegulatedRoad priorities), so the IDM+MOBIL expert "
        "has no valid label there, and the env mutates IDMVehicle class attributes "
        "(DISTANCE_WANTED, COMFORT_ACC_MAX/MIN) for the whole process, which would change "
        "every other env type's NPCs. Supporting it needs an expert with RegulatedRoad "
        "yielding (or a look-ahead) and its own IDM vehicle subclass"
    ),
}
UNSUPPORTED["intersection-v0"] = UNSUPPORTED["intersection"]


EGO_STATE_OBS = "EgoState"  # our cheap default observation (see EgoStateObservation)


class EgoStateObservation(ObservationType):
    """(6,) float32 [x, y, vx, vy, heading, speed] of the ego, world frame.

    The default observation: highway-env's Kinematics observation costs about 3 ms a step
    (pandas) and nothing in motionlm reads observations (state comes from `road.vehicles`).
    Pass {"observation": {"type": "Kinematics"}} in the overrides to get upstream's.
    """

    def space(self) -> spaces.Space:
        return spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float32)

    def observe(self) -> np.ndarray:
        v = self.observer_vehicle
        if v is None:
            return np.zeros(6, np.float32)
        vel = v.velocity
        return np.array(
            [v.position[0], v.position[1], vel[0], vel[1], v.heading, v.speed], np.float32
        )


def route_centre_line(
    network: Any, lane_index: tuple[str, str, int], destination: str, spacing: float = 1.0
) -> np.ndarray:
    """(P, 2) the centre line, `spacing` metres apart, of the route from the lane `lane_index`
    (its start) through `destination` (highway-env's shortest path) and on along the road's
    only continuation until it ends (roundabout: the exit, then its straight road out). Each
    edge's lane is the one that starts nearest the previous lane's end (the start lane first),
    so the line runs on without jumps where a ring has several lanes."""
    origin, end, lane_id = lane_index
    nodes = [origin, *network.shortest_path(end, destination)]
    if len(nodes) < 3 or nodes[-1] != destination:
        raise EnvConfigError(f"route_centre_line: no road from {lane_index} to {destination!r}")
    while len(network.graph.get(nodes[-1], {})) == 1 and len(nodes) < 1000:
        nodes.append(next(iter(network.graph[nodes[-1]])))
    pts: list[np.ndarray] = []
    for a, b in itertools.pairwise(nodes):
        lanes = network.graph[a][b]
        if not pts:
            lane = lanes[min(int(lane_id), len(lanes) - 1)]
        else:
            lane = min(
                lanes, key=lambda la: float(np.linalg.norm(la.position(0.0, 0.0) - pts[-1][-1]))
            )
        s = np.append(np.arange(0.0, float(lane.length), spacing), float(lane.length))
        pts.append(np.array([lane.position(float(x), 0.0) for x in s], np.float64))
    return np.concatenate(pts)


class EnvConfigError(ValueError):
    """An env name or env config key is unknown. The message names it."""


def _base_config() -> dict[str, Any]:
    return {
        "simulation_frequency": SIM_HZ,
        "policy_frequency": SIM_HZ,
        "action": {
            "type": "ContinuousAction",
            "acceleration_range": list(ACCEL_RANGE),
            "steering_range": list(STEER_RANGE),
        },
        "observation": {"type": EGO_STATE_OBS},
        "offscreen_rendering": True,
        "real_time_rendering": False,
        "show_trajectories": False,
    }


class _MotionlmMixin:
    """Shared overrides: step-counted truncation, ego target speed, driver population."""

    motionlm_name: str = ""
    motionlm_mix: DriverMix | None = None
    motionlm_ego_target_speed: float = EGO_TARGET_SPEED
    motionlm_destination: str | None = None  # route goal for the ego's expert (roundabout)

    def define_spaces(self) -> None:
        if self.config["observation"].get("type") != EGO_STATE_OBS:  # type: ignore[attr-defined]
            super().define_spaces()  # type: ignore[misc]
            return
        self.observation_type = EgoStateObservation(self)
        self.action_type = action_factory(self, self.config["action"])  # type: ignore[attr-defined]
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    def _reset(self) -> None:  # type: ignore[override]
        super()._reset()  # type: ignore[misc]
        ego = self.vehicle  # type: ignore[attr-defined]
        ego.target_speed = float(self.motionlm_ego_target_speed)
        self._motionlm_route: np.ndarray | None = None
        if self.motionlm_destination is not None:
            road = self.road  # type: ignore[attr-defined]
            self._motionlm_route = route_centre_line(
                road.network, ego.lane_index, self.motionlm_destination
            )
        if self.motionlm_mix is not None:
            populate(self, self.motionlm_mix)  # type: ignore[arg-type]

    def ego_route(self) -> np.ndarray | None:
        """(P, 2) world: the centre line of the ego's route where the road gives it a
        destination (roundabout: to the north exit and out; `route_centre_line`), as a
        navigation system would; None on roads without one."""
        return getattr(self, "_motionlm_route", None)

    def episode_extras(self) -> dict[str, Any]:
        """What the metrics need beyond the recorded scene (`eval.metrics.EpisodeLog`): the
        ego's route, along which progress is measured (laps of a ring past the exit add none)."""
        route = self.ego_route()
        return {} if route is None else {"route_path": route}

    @property
    def step_count(self) -> int:
        """Policy steps since reset (== frames, since both run at 10 Hz)."""
        cfg = self.config  # type: ignore[attr-defined]
        frames = int(cfg["simulation_frequency"] // cfg["policy_frequency"])
        return int(self.steps) // frames  # type: ignore[attr-defined]

    @property
    def max_steps(self) -> int:
        cfg = self.config  # type: ignore[attr-defined]
        return round(float(cfg["duration"]) * cfg["policy_frequency"])

    def _is_truncated(self) -> bool:
        return self.step_count >= self.max_steps


class MotionlmHighwayEnv(_MotionlmMixin, HighwayEnv):
    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update(_base_config())
        cfg.update({"vehicles_count": 30, "duration": 40})
        return cfg


class MotionlmMergeEnv(_MotionlmMixin, MergeEnv):
    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update(_base_config())
        cfg.update({"duration": 15})
        return cfg

    def _rewards(self, action: Any) -> dict[str, float]:
        # Upstream evaluates `action in [0, 2]`, which raises for a 2-D continuous action.
        scaled = float(np.interp(self.vehicle.speed, self.config["reward_speed_range"], [0, 1]))
        return {
            "collision_reward": float(self.vehicle.crashed),
            "right_lane_reward": float(self.vehicle.lane_index[2]),
            "high_speed_reward": scaled,
            "lane_change_reward": 0.0,
            "merging_speed_reward": 0.0,
        }


class MotionlmRoundaboutEnv(_MotionlmMixin, RoundaboutEnv):
    motionlm_destination = "nxs"

    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update(_base_config())
        cfg.update({"duration": 15})
        return cfg

    def _rewards(self, action: Any) -> dict[str, float]:
        # Upstream evaluates `action in [0, 2]` and a discrete speed index.
        return {
            "collision_reward": float(self.vehicle.crashed),
            "high_speed_reward": float(np.clip(self.vehicle.speed / 16.0, 0, 1)),
            "lane_change_reward": 0.0,
            "on_road_reward": float(self.vehicle.on_road),
        }


ENV_CLASSES: dict[str, type] = {
    "highway-v0": MotionlmHighwayEnv,
    "merge-v0": MotionlmMergeEnv,
    "roundabout-v0": MotionlmRoundaboutEnv,
}


def canonical_env_name(name: str) -> str:
    """'highway' -> 'highway-v0'; unknown names raise EnvConfigError listing the known ones."""
    key = str(name).strip().lower()
    if key in UNSUPPORTED:
        raise EnvConfigError(UNSUPPORTED[key])
    if key not in ENV_ALIASES:
        raise EnvConfigError(
            f"unknown env {name!r}; known envs: {', '.join(sorted(set(ENV_ALIASES)))}"
        )
    return ENV_ALIASES[key]


def make_env(
    name: str = "highway-v0",
    overrides: dict[str, Any] | None = None,
    mix: DriverMix | None = None,
    ego_target_speed: float = EGO_TARGET_SPEED,
) -> Any:
    """Build a highway-env environment with motionlm's conventions (see module docstring).

    `overrides` are env config keys (e.g. {"vehicles_count": 8, "duration": 3}); an unknown
    top-level key raises EnvConfigError naming it. `mix` (optional) replaces the NPCs after
    every reset with a labelled driver population. The constructor already ran an unseeded
    reset; call `env.reset(seed=s)` before use.
    """
    canon = canonical_env_name(name)
    cls = ENV_CLASSES[canon]
    config = cls.default_config()
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(config))
    if unknown:
        import difflib

        hint = difflib.get_close_matches(unknown[0], list(config), n=1)
        extra = f" (did you mean {hint[0]!r}?)" if hint else ""
        raise EnvConfigError(
            f"unknown env config key {unknown[0]!r} for {canon}{extra}; "
            f"known keys: {', '.join(sorted(config))}"
        )
    for fixed in ("simulation_frequency", "policy_frequency"):
        if fixed in overrides and overrides[fixed] != SIM_HZ:
            raise EnvConfigError(
                f"env config key {fixed!r} is fixed at {SIM_HZ} Hz (every frame is logged)"
            )
    if "action" in overrides:
        raise EnvConfigError(
            "env config key 'action' is fixed (ContinuousAction, acceleration [-6, 6], "
            "steering [-pi/3, pi/3])"
        )
    config.update(overrides)
    # These switches are read inside reset(), which the constructor runs: set them as
    # instance attributes before __init__ (per instance, and they survive deepcopy).
    attrs = {
        "motionlm_name": canon,
        "motionlm_mix": mix,
        "motionlm_ego_target_speed": float(ego_target_speed),
    }
    env = _instantiate(cls, config, attrs)
    log.debug("made %s with overrides %s", canon, overrides)
    return env


def _instantiate(cls: type, config: dict[str, Any], attrs: dict[str, Any]) -> Any:
    env = cls.__new__(cls)
    env.__dict__.update(attrs)  # instance attributes, read by _reset during __init__
    cls.__init__(env, config=config, render_mode=None)
    return env


def env_action(env: Any, action: np.ndarray | list[float]) -> np.ndarray:
    """[acceleration m/s^2, steering rad] -> the normalised [-1, 1] action `env.step` takes."""
    a = np.asarray(action, dtype=np.float64)
    at = env.unwrapped.action_type
    lo = np.array([at.acceleration_range[0], at.steering_range[0]], dtype=np.float64)
    hi = np.array([at.acceleration_range[1], at.steering_range[1]], dtype=np.float64)
    return np.clip(2.0 * (a - lo) / (hi - lo) - 1.0, -1.0, 1.0)
