"""NPC driver population: labelled vehicle classes with randomised per-instance parameters.

    from motionlm.sim.drivers import DriverMix, parse_mix
    mix = parse_mix("expert=0.3,idm=0.25,aggressive=0.1,defensive=0.1,noisy=0.15,reckless=0.1")
    env = make_env("highway", mix=mix)   # NPCs are replaced after every reset

Labels are `motionlm.scene.DRIVER_LABELS`:
- expert: `ExpertVehicle`, the IDM+MOBIL parameters the ego's expert uses (good driving).
- idm: highway-env's IDMVehicle (randomised DELTA, as upstream).
- aggressive / defensive: highway-env's AggressiveVehicle / DefensiveVehicle.
- noisy: `NoisyVehicle`, IDM with a reaction delay, noisy and late braking and lateral drift.
- reckless: `RecklessVehicle`, MOBIL with negative politeness, a tiny safe-braking margin
  and short headways: it cuts into small gaps and occasionally crashes.

All parameters are instance attributes (never class attributes: highway-env's classes are
shared process-wide) drawn from `env.np_random`, so a seeded reset reproduces the population.
Each NPC carries its label in `vehicle.motionlm_driver`.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from highway_env.vehicle.behavior import (
    AggressiveVehicle,
    DefensiveVehicle,
    IDMVehicle,
    LinearVehicle,
)
from highway_env.vehicle.kinematics import Vehicle

from motionlm.scene import DRIVER_LABELS

log = logging.getLogger(__name__)

DRIVER_ATTR = "motionlm_driver"


class DriverMixError(ValueError):
    """A driver mix names an unknown label or has invalid probabilities."""


class ExpertVehicle(IDMVehicle):
    """IDM + MOBIL with the expert's parameters (the ego's shadow and the expert NPCs)."""

    POLITENESS = 0.1  # a little cooperative: accounts for the followers' braking
    LANE_CHANGE_MIN_ACC_GAIN = 0.2  # m/s^2
    LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0  # m/s^2
    TIME_WANTED = 1.5  # s
    DELTA = 4.0

    def randomize_behavior(self) -> None:  # the expert is deterministic
        return None


class NoisyVehicle(IDMVehicle):
    """IDM with a reaction delay, noisy / late braking and a slowly drifting lane offset."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.reaction_steps = 3  # frames between perception and action
        self.acc_noise = 0.6  # m/s^2 std of the applied acceleration
        self.brake_scale = 0.6  # < 1: brakes softer than IDM wants (late braking)
        self.drift_std = 0.02  # rad std of the steering drift innovation
        self.drift_decay = 0.95  # per-frame decay of the drift (OU process)
        self._drift = 0.0
        self._pending: deque[float] = deque()

    def act(self, action: dict | str | None = None) -> None:
        if self.crashed:
            return
        super().act()
        rng = self.road.np_random
        acc = float(self.action["acceleration"])
        if acc < 0:
            acc *= self.brake_scale
        acc += float(rng.normal(0.0, self.acc_noise))
        self._pending.append(acc)
        while len(self._pending) > self.reaction_steps + 1:
            self._pending.popleft()
        self._drift = self.drift_decay * self._drift + float(rng.normal(0.0, self.drift_std))
        self.action["acceleration"] = float(np.clip(self._pending[0], -self.ACC_MAX, self.ACC_MAX))
        self.action["steering"] = float(
            np.clip(
                self.action["steering"] + self._drift,
                -self.MAX_STEERING_ANGLE,
                self.MAX_STEERING_ANGLE,
            )
        )


class RecklessVehicle(IDMVehicle):
    """Unsafe lane changes: negative politeness, tiny safe-braking margin, short headway."""

    POLITENESS = -0.5
    LANE_CHANGE_MIN_ACC_GAIN = 0.05
    LANE_CHANGE_MAX_BRAKING_IMPOSED = 9.0  # accepts cutting in where the follower must slam
    LANE_CHANGE_DELAY = 0.5
    TIME_WANTED = 0.6
    DISTANCE_WANTED = 2.0 + Vehicle.LENGTH


LABEL_CLASSES: dict[str, type] = {
    "expert": ExpertVehicle,
    "idm": IDMVehicle,
    "aggressive": AggressiveVehicle,
    "defensive": DefensiveVehicle,
    "noisy": NoisyVehicle,
    "reckless": RecklessVehicle,
}
NPC_LABELS: tuple[str, ...] = tuple(LABEL_CLASSES)

# Target speed factors (relative to the spawn speed, which highway-env draws at 0.7-0.8 of the
# lane speed limit): (low, high).
_TARGET_FACTOR: dict[str, tuple[float, float]] = {
    "expert": (1.0, 1.25),
    "idm": (1.0, 1.0),
    "aggressive": (1.1, 1.3),
    "defensive": (0.9, 1.0),
    "noisy": (0.95, 1.15),
    "reckless": (1.2, 1.45),
}


@dataclass(frozen=True)
class DriverMix:
    """Probability per NPC driver label (normalised on use). Saved into dataset info."""

    probs: dict[str, float] = field(
        default_factory=lambda: {
            "expert": 0.3,
            "idm": 0.25,
            "aggressive": 0.1,
            "defensive": 0.1,
            "noisy": 0.15,
            "reckless": 0.1,
        }
    )

    def __post_init__(self) -> None:
        for k, v in self.probs.items():
            if k not in LABEL_CLASSES:
                raise DriverMixError(
                    f"driver mix: unknown label {k!r}; known NPC labels: {', '.join(NPC_LABELS)}"
                )
            if not np.isfinite(v) or v < 0:
                raise DriverMixError(f"driver mix: probability of {k!r} must be >= 0, got {v}")
        if sum(self.probs.values()) <= 0:
            raise DriverMixError("driver mix: probabilities sum to 0")

    def labels_and_p(self) -> tuple[tuple[str, ...], np.ndarray]:
        labels = tuple(k for k in NPC_LABELS if self.probs.get(k, 0.0) > 0)
        p = np.array([self.probs[k] for k in labels], dtype=np.float64)
        return labels, p / p.sum()

    def to_dict(self) -> dict[str, float]:
        return {k: float(self.probs[k]) for k in NPC_LABELS if k in self.probs}


def parse_mix(text: str | dict[str, float] | None) -> DriverMix:
    """'expert=0.5,idm=0.5' (or a dict, or None for the default) -> DriverMix."""
    if text is None:
        return DriverMix()
    if isinstance(text, dict):
        return DriverMix({str(k): float(v) for k, v in text.items()})
    probs: dict[str, float] = {}
    for item in str(text).split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise DriverMixError(f"driver mix item {item!r} must look like label=probability")
        k, v = item.split("=", 1)
        try:
            probs[k.strip()] = float(v)
        except ValueError:
            raise DriverMixError(f"driver mix item {item!r}: {v!r} is not a number") from None
    return DriverMix(probs)


def driver_label(vehicle: Any, default: str = "idm") -> str:
    """The label of a vehicle: its `motionlm_driver` attribute, else from its class."""
    lab = getattr(vehicle, DRIVER_ATTR, None)
    if lab is not None:
        return str(lab)
    for name, cls in (
        ("aggressive", AggressiveVehicle),
        ("defensive", DefensiveVehicle),
        ("noisy", NoisyVehicle),
        ("reckless", RecklessVehicle),
        ("expert", ExpertVehicle),
        ("idm", IDMVehicle),
    ):
        if type(vehicle) is cls:
            return name
    return default


def _randomise(v: IDMVehicle, label: str, rng: np.random.Generator) -> None:
    """Per-instance parameters for one NPC (instance attributes only)."""
    lo, hi = _TARGET_FACTOR[label]
    v.target_speed = float(v.target_speed * rng.uniform(lo, hi))
    if label == "idm" or label in ("aggressive", "defensive"):
        v.randomize_behavior()  # upstream: DELTA (+ linear gains), set on the instance
    if isinstance(v, LinearVehicle):
        v.collecting_data = False  # upstream appends features every frame otherwise
    if label == "noisy":
        v.reaction_steps = int(rng.integers(2, 6))  # 0.2-0.5 s
        v.acc_noise = float(rng.uniform(0.3, 1.0))
        v.brake_scale = float(rng.uniform(0.4, 0.8))
        v.drift_std = float(rng.uniform(0.005, 0.03))
        v.TIME_WANTED = float(rng.uniform(0.9, 1.5))
    elif label == "reckless":
        v.POLITENESS = float(rng.uniform(-1.0, -0.2))
        v.LANE_CHANGE_MAX_BRAKING_IMPOSED = float(rng.uniform(6.0, 12.0))
        v.LANE_CHANGE_MIN_ACC_GAIN = float(rng.uniform(0.0, 0.1))
        v.TIME_WANTED = float(rng.uniform(0.4, 0.8))
        v.COMFORT_ACC_MAX = float(rng.uniform(3.0, 4.5))
    setattr(v, DRIVER_ATTR, label)


def populate(env: Any, mix: DriverMix) -> None:
    """Replace every non-controlled vehicle of `env.unwrapped.road` by a drawn driver class.

    Deterministic per reset seed: one vectorised label draw, then parameters, all from
    `env.unwrapped.np_random`. Kinematic state, lane targets, routes and timers carry over.
    """
    u = env.unwrapped
    road = u.road
    controlled = {id(v) for v in u.controlled_vehicles}
    idx = [i for i, v in enumerate(road.vehicles) if id(v) not in controlled]
    if not idx:
        return
    rng = u.np_random
    labels, p = mix.labels_and_p()
    draws = rng.choice(len(labels), size=len(idx), p=p)  # (n,)
    for i, d in zip(idx, draws):
        old = road.vehicles[i]
        label = labels[int(d)]
        new = LABEL_CLASSES[label].create_from(old)
        _randomise(new, label, rng)
        road.vehicles[i] = new
    log.debug("populated %d NPCs: %s", len(idx), np.bincount(draws, minlength=len(labels)))


assert set(NPC_LABELS) <= set(DRIVER_LABELS)
