"""IDM + MOBIL shadow expert: a driving label for any state of a controlled vehicle.

    env = make_env("highway"); env.reset(seed=0)
    expert = Expert(env)
    acc, steer = expert.act(env.unwrapped.vehicle)          # physical units
    env.step(env_action(env, [acc, steer]))
    xy, heading, speed = expert.continuation(env, horizon_steps=40)   # (40, 2), (40,), (40,)

How it works: every controlled vehicle gets one persistent shadow `ExpertVehicle` (stored on
the vehicle itself as `motionlm_shadow`, so `copy.deepcopy(env.unwrapped)` copies the shadow
with the road it points at, and its lane-change timer and target lane carry over between
queries). A query copies the vehicle's state into the shadow, swaps the shadow into
`road.vehicles` in place of the vehicle (otherwise the shadow sees a car 0 m ahead), calls
`act()`, swaps back and advances the shadow's timer by one frame.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from motionlm.scene import wrap_angle
from motionlm.sim.drivers import ExpertVehicle
from motionlm.sim.env import EGO_TARGET_SPEED, env_action

log = logging.getLogger(__name__)

SHADOW_ATTR = "motionlm_shadow"


class Expert:
    """IDM + MOBIL expert for the controlled vehicles of one env (see module docstring).

    `target_speed` is the desired speed (m/s), capped by each lane's speed limit inside IDM.
    """

    def __init__(self, env: Any, target_speed: float = EGO_TARGET_SPEED) -> None:
        self.target_speed = float(target_speed)
        u = env.unwrapped
        self.destination: str | None = getattr(u, "motionlm_destination", None)
        self.dt = float(1.0 / u.config["simulation_frequency"])

    def _shadow(self, vehicle: Any) -> ExpertVehicle:
        sh = vehicle.__dict__.get(SHADOW_ATTR)
        if sh is None or sh.road is not vehicle.road:
            sh = ExpertVehicle(
                vehicle.road,
                np.array(vehicle.position, dtype=np.float64),
                heading=float(vehicle.heading),
                speed=float(vehicle.speed),
                target_speed=self.target_speed,
            )
            if self.destination is not None:
                sh.plan_route_to(self.destination)
            vehicle.__dict__[SHADOW_ATTR] = sh
        return sh

    def act(self, vehicle: Any) -> np.ndarray:
        """(2,) [acceleration m/s^2, steering rad] the expert applies in this state."""
        sh = self._shadow(vehicle)
        sh.position = np.array(vehicle.position, dtype=np.float64)
        sh.heading = float(vehicle.heading)
        sh.speed = float(vehicle.speed)
        sh.lane_index = vehicle.lane_index
        sh.lane = vehicle.lane
        sh.crashed = bool(vehicle.crashed)
        sh.target_speed = self.target_speed
        # If the vehicle was driven elsewhere (a learner), drop a stale far-away target lane.
        tgt = sh.target_lane_index
        if tgt is None or (
            tgt[:2] == vehicle.lane_index[:2] and abs(int(tgt[2]) - int(vehicle.lane_index[2])) > 1
        ):
            sh.target_lane_index = vehicle.lane_index
        road = vehicle.road
        vs = road.vehicles
        i = next((k for k, v in enumerate(vs) if v is vehicle), -1)
        appended = i < 0  # a vehicle not on the road list (e.g. a probe): add the shadow
        if appended:
            vs.append(sh)
            i = len(vs) - 1
        vs[i] = sh
        try:
            if sh.crashed:  # IDM does nothing when crashed: brake to a stop, wheels straight
                out = np.array([-float(vehicle.speed) / max(self.dt, 1e-6), 0.0])
            else:
                sh.act()
                out = np.array(
                    [float(sh.action["acceleration"]), float(sh.action["steering"])],
                    dtype=np.float64,
                )
        finally:
            if appended:
                vs.pop(i)
            else:
                vs[i] = vehicle
        sh.timer += self.dt
        return np.clip(out, [-6.0, -np.pi / 3], [6.0, np.pi / 3])

    def step_env(self, env: Any) -> tuple[Any, float, bool, bool, dict]:
        """One env.step with the expert driving the (first) controlled vehicle."""
        a = self.act(env.unwrapped.vehicle)
        return env.step(env_action(env, a))

    def continuation(
        self, env: Any, horizon_steps: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The ego's future when the expert drives from now: steps 1..T at 10 Hz.

        Runs on `copy.deepcopy(env.unwrapped)` reduced by `simplify()` (vehicles within
        200 m); the real env, its RNG and its shadow state are not touched.
        Returns xy (T, 2), heading (T,) wrapped, speed (T,), float64.
        """
        T = int(horizon_steps)
        sim = env.unwrapped.simplify()  # deepcopy inside (shadow state copied with the ego)
        ego = sim.vehicle
        road = sim.road
        xy = np.zeros((T, 2))  # (T, 2)
        heading = np.zeros(T)  # (T,)
        speed = np.zeros(T)  # (T,)
        for t in range(T):
            a = self.act(ego)
            ego.act({"acceleration": float(a[0]), "steering": float(a[1])})
            road.act()
            road.step(self.dt)
            xy[t] = ego.position
            heading[t] = ego.heading
            speed[t] = ego.speed
        return xy, wrap_angle(heading), speed


def drive(env: Any, expert: Expert | None = None, steps: int | None = None) -> dict[str, Any]:
    """Drive the ego with the expert until the episode ends (or `steps`); small summary."""
    expert = expert or Expert(env)
    u = env.unwrapped
    x0 = float(u.vehicle.position[0])
    n = 0
    terminated = truncated = False
    while not (terminated or truncated) and (steps is None or n < steps):
        _, _, terminated, truncated, _ = expert.step_env(env)
        n += 1
    return {
        "steps": n,
        "crashed": bool(u.vehicle.crashed),
        "progress_m": float(u.vehicle.position[0] - x0),
    }


__all__ = ["Expert", "drive"]
