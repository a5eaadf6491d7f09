"""Simulators: the highway-env adapter (env construction, IDM+MOBIL expert, NPC drivers,
recorder, road map) and the log-replay simulator over converted real scenes.

from motionlm.sim import make_env, Expert, SceneRecorder, env_action
env = make_env("highway", {"vehicles_count": 20}, mix=DriverMix())
env.reset(seed=0)
expert, rec = Expert(env), make_recorder(env)
for _ in range(100):
    env.step(env_action(env, expert.act(env.unwrapped.vehicle)))
    rec.record()
scene = rec.scene("highway-000000", seed=0)

The log replay (`motionlm.sim.replay.ReplayEnv`) has the same duck-typed interface and needs
no highway-env: names are imported on first use (PEP 562), so `import motionlm.sim.replay`
does not load highway-env.
"""

from __future__ import annotations

import importlib
from typing import Any

_NAMES: dict[str, str] = {
    "DriverMix": "motionlm.sim.drivers",
    "DriverMixError": "motionlm.sim.drivers",
    "ExpertVehicle": "motionlm.sim.drivers",
    "NoisyVehicle": "motionlm.sim.drivers",
    "RecklessVehicle": "motionlm.sim.drivers",
    "driver_label": "motionlm.sim.drivers",
    "parse_mix": "motionlm.sim.drivers",
    "populate": "motionlm.sim.drivers",
    "ACCEL_RANGE": "motionlm.sim.env",
    "DT": "motionlm.sim.env",
    "STEER_RANGE": "motionlm.sim.env",
    "EnvConfigError": "motionlm.sim.env",
    "canonical_env_name": "motionlm.sim.env",
    "env_action": "motionlm.sim.env",
    "make_env": "motionlm.sim.env",
    "Expert": "motionlm.sim.expert",
    "drive": "motionlm.sim.expert",
    "SceneRecorder": "motionlm.sim.recorder",
    "road_map": "motionlm.sim.roadmap",
    "ReplayEnv": "motionlm.sim.replay",
    "ReplayError": "motionlm.sim.replay",
}


def make_recorder(env: Any, ego_label: str = "learner", **kw: Any) -> Any:
    """The recorder of an env: the env's own (`env.unwrapped.make_recorder`, the log replay's
    `ReplayRecorder`) or a highway-env `SceneRecorder`. Every caller that logs an episode
    (closed-loop evaluation, plan followers, DAgger rollouts) makes its recorder here."""
    own = getattr(env.unwrapped, "make_recorder", None)
    if own is not None:
        return own(ego_label=ego_label, **kw)
    from motionlm.sim.recorder import SceneRecorder

    return SceneRecorder(env, ego_label=ego_label, **kw)


def __getattr__(name: str) -> Any:
    mod = _NAMES.get(name)
    if mod is None:
        raise AttributeError(f"module 'motionlm.sim' has no attribute {name!r}")
    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value
    return value


__all__ = sorted([*_NAMES, "make_recorder"])
