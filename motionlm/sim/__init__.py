"""highway-env adapter: env construction, IDM+MOBIL expert, NPC drivers, recorder, road map.

from motionlm.sim import make_env, Expert, SceneRecorder, env_action
env = make_env("highway", {"vehicles_count": 20}, mix=DriverMix())
env.reset(seed=0)
expert, rec = Expert(env), SceneRecorder(env)
for _ in range(100):
    env.step(env_action(env, expert.act(env.unwrapped.vehicle)))
    rec.record()
scene = rec.scene("highway-000000", seed=0)
"""

from motionlm.sim.drivers import (
    DriverMix,
    DriverMixError,
    ExpertVehicle,
    NoisyVehicle,
    RecklessVehicle,
    driver_label,
    parse_mix,
    populate,
)
from motionlm.sim.env import (
    ACCEL_RANGE,
    DT,
    STEER_RANGE,
    EnvConfigError,
    canonical_env_name,
    env_action,
    make_env,
)
from motionlm.sim.expert import Expert, drive
from motionlm.sim.recorder import SceneRecorder
from motionlm.sim.roadmap import road_map

__all__ = [
    "ACCEL_RANGE",
    "DT",
    "STEER_RANGE",
    "DriverMix",
    "DriverMixError",
    "EnvConfigError",
    "Expert",
    "ExpertVehicle",
    "NoisyVehicle",
    "RecklessVehicle",
    "SceneRecorder",
    "canonical_env_name",
    "drive",
    "driver_label",
    "env_action",
    "make_env",
    "parse_mix",
    "populate",
    "road_map",
]
