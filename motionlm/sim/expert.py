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
# A car moving more than this off the ego's heading crosses its path (a lane change turns
# highway-env's cars by at most about 0.25 rad; a roundabout's ring meets an entry at ~1 rad).
CROSSING_RAD = 0.5


class Expert:
    """IDM + MOBIL expert for the controlled vehicles of one env (see module docstring).

    `target_speed` is the desired speed (m/s), capped by each lane's speed limit inside IDM.
    """

    def __init__(
        self, env: Any, target_speed: float = EGO_TARGET_SPEED, yield_horizon: float = 3.0
    ) -> None:
        self.target_speed = float(target_speed)
        self.yield_horizon = float(yield_horizon)  # s; 0 disables the crossing check
        u = env.unwrapped
        self.destination: str | None = getattr(u, "motionlm_destination", None)
        self.dt = float(1.0 / u.config["simulation_frequency"])

    def _yield_acc(self, sh: ExpertVehicle, ego: Any, vs: list) -> float:
        """IDM acceleration towards the first predicted crossing conflict (inf if none).

        IDM only sees vehicles on its own lane, so it drives into cars crossing its path
        (roundabout entries, cut-ins). Every vehicle within 60 m is extrapolated at constant
        velocity for `yield_horizon` s; the first one whose box would overlap the ego's while
        ahead of it, or while crossing its path (moving more than CROSSING_RAD off the ego's
        heading, not from behind), is treated as a leader at that point, moving at its speed
        along the ego's heading. Same-lane leaders give a larger gap than IDM's own, so this
        only binds at crossings. A crossing car that would reach the ego's flank counts: a
        roundabout's entry yields to the ring (without it, the ego entered at 13 m/s into a
        ring car's side in 2 of 8 episodes).
        """
        others = [v for v in vs if v is not ego]
        if not others:
            return np.inf
        P = np.array([v.position for v in others], np.float64)  # (n, 2)
        near = np.linalg.norm(P - ego.position, axis=1) < 60.0
        if not near.any():
            return np.inf
        V = np.array([v.velocity for v in others], np.float64)[near]  # (n, 2)
        P = P[near]
        h = np.array([np.cos(ego.heading), np.sin(ego.heading)])  # (2,)
        n = np.array([-h[1], h[0]])
        t = np.arange(1, round(self.yield_horizon / self.dt) + 1) * self.dt  # (K,)
        rel = (
            P[:, None]
            + V[:, None] * t[None, :, None]
            - (ego.position + ego.velocity * t[:, None])[None]
        )
        lon = rel @ h  # (n, K)
        lat = rel @ n  # (n, K)
        speed = np.linalg.norm(V, axis=1)  # (n,)
        along = (V @ h) / np.maximum(speed, 1e-6)  # cos of the angle to the ego's heading
        crossing = (speed > 1.0) & (along < np.cos(CROSSING_RAD))  # (n,)
        overlap = (np.abs(lon) < ego.LENGTH + 0.5) & (np.abs(lat) < ego.WIDTH + 0.3)
        hit = overlap & ((lon > 0) | (crossing[:, None] & (lon > -ego.LENGTH)))
        if not hit.any():
            return np.inf
        k = np.argmax(hit, axis=1)  # first conflict step per vehicle
        has = hit.any(axis=1)
        cand = np.flatnonzero(has)
        ahead = ((P[cand] + V[cand] * t[k[cand], None]) - ego.position) @ h  # (c,) metres
        j = int(np.argmin(ahead))
        gap = max(float(ahead[j]), 0.5)
        v_other = float(V[cand[j]] @ h)
        v = max(float(ego.speed), 0.0)
        d_star = (
            sh.DISTANCE_WANTED
            + v * sh.TIME_WANTED
            + v * (v - v_other) / (2 * np.sqrt(-sh.COMFORT_ACC_MAX * sh.COMFORT_ACC_MIN))
        )
        v0 = max(float(sh.target_speed), 1e-3)
        if ego.lane is not None and ego.lane.speed_limit is not None:
            v0 = max(min(v0, float(ego.lane.speed_limit)), 1e-3)
        acc = sh.COMFORT_ACC_MAX * (1 - (v / v0) ** sh.DELTA - (max(d_star, 0.0) / gap) ** 2)
        return float(acc)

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
        if self.yield_horizon > 0 and not sh.crashed:
            out[0] = min(out[0], self._yield_acc(sh, vehicle, vs))
        # Brake to a stop, never into reverse (IDM's braking behind a stopped car otherwise
        # takes the speed below 0: highway-env lets a car reverse at up to 40 m/s).
        out[0] = max(out[0], -max(float(vehicle.speed), 0.0) / max(self.dt, 1e-6))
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
