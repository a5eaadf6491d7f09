"""Collect expert-driven highway-env scenes into a dataset (every actor, every 0.1 s frame).

    motionlm collect --env highway --scenes 200 --out data/highway --workers 2 --seed 0
    motionlm collect --env merge --scenes 20 --out data/merge --duration 15 \\
        --env-config vehicles_count=10 --mix expert=0.5,reckless=0.5 --shard-size 32

    from motionlm.train.collect import CollectConfig, collect
    path = collect(CollectConfig(out="data/h", env="highway", scenes=4, duration=3.0))

Scene i is `env.reset(seed=seed + i)` with the NPC population drawn from the mix, the ego
driven by the IDM+MOBIL expert until the duration or its crash. Workers are separate
processes ('spawn' context, one env type each; or Ray actors, backend="ray", on this
machine or a cluster, `motionlm.parallel`) that simulate scenes by index; the parent
writes them in index order, so the output is byte-identical for any worker count (the
worker count is not stored; info.json holds no timing fields).
"""

from __future__ import annotations

import functools
import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from motionlm.config import from_dict, to_dict
from motionlm.dataset import write_dataset
from motionlm.parallel import RunStats, check_backend, iter_ordered
from motionlm.scene import Scene
from motionlm.sim.conditions import Condition, Suite, suite_from_dict
from motionlm.sim.drivers import DriverMix, parse_mix
from motionlm.sim.env import EGO_TARGET_SPEED, canonical_env_name, make_env
from motionlm.sim.expert import Expert
from motionlm.sim.recorder import SceneRecorder

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CollectConfig:
    """What to simulate. Everything but `out`, `workers`, `envs_per_worker`, `backend` and
    `address` (where and how the scenes are simulated, not what) is saved into info.json."""

    out: str = "data/highway"  # dataset directory to create
    env: str = "highway-v0"  # highway-v0 | merge-v0 | roundabout-v0 (short names work)
    scenes: int = 100  # number of scenes; scene i uses reset seed `seed + i`
    seed: int = 0  # first reset seed (evaluation uses 100000+, DAgger 200000+)
    workers: int = 1  # simulation processes; does not change the output bytes
    backend: str = "local"  # "local" processes or "ray" actors (motionlm.parallel)
    address: str | None = None  # backend "ray": ray.init's address ("auto": running cluster)
    # Scenes per worker task (`motionlm eval --envs-per-worker` batches model replans; the
    # expert has none, so here it only sizes the tasks); does not change the output bytes.
    envs_per_worker: int = 1
    duration: float | None = None  # seconds per scene (None: the env's default duration)
    env_config: dict[str, Any] = field(default_factory=dict)  # extra highway-env config keys
    # NPC driver mix (labels -> probabilities). None: highway-env's stock IDM cars, which the
    # closed-loop evaluator drives in by default (`motionlm eval --mix none`); recorded as "idm".
    mix: dict[str, float] | None = field(default_factory=lambda: DriverMix().to_dict())
    shard_size: int = 64  # scenes per shard file
    ego_target_speed: float = EGO_TARGET_SPEED  # m/s desired speed of the expert ego
    # A covering collection (`motionlm.sim.conditions`, `motionlm collect --suite NAME`): the
    # suite's content (`Suite.to_dict()`). Scene i draws its condition and sampled config
    # keys from its reset seed; `env`, `env_config` and `mix` then come from the condition
    # (`duration`, when set, still overrides the condition's). None: one configuration.
    suite: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        canonical_env_name(self.env)  # raises on unknown names
        if self.mix is not None:
            parse_mix(self.mix)  # raises on unknown labels
        if self.scenes < 1:
            raise ValueError(f"CollectConfig: scenes must be >= 1, got {self.scenes}")
        if self.workers < 1:
            raise ValueError(f"CollectConfig: workers must be >= 1, got {self.workers}")
        check_backend(self.backend)
        if self.envs_per_worker < 1:
            raise ValueError(
                f"CollectConfig: envs_per_worker must be >= 1, got {self.envs_per_worker}"
            )
        if self.duration is not None and self.duration <= 0:
            raise ValueError(f"CollectConfig: duration must be > 0, got {self.duration}")
        if self.suite is not None:
            suite_from_dict(self.suite, "CollectConfig.suite")  # raises naming the key

    @functools.cached_property
    def _suite(self) -> Suite | None:
        # parsed once per config (scene_condition runs per scene)
        return None if self.suite is None else suite_from_dict(self.suite, "CollectConfig.suite")

    def covering(self) -> Suite | None:
        """The suite of a covering collection, or None."""
        return self._suite

    def scene_condition(self, i: int) -> tuple[Condition | None, dict[str, Any]]:
        """Scene i's condition (None without a suite) and its env config (duration included)."""
        suite = self.covering()
        if suite is None:
            return None, self.env_overrides()
        seed = int(self.seed) + int(i)
        cond = suite.draw(seed)
        ov = cond.overrides(seed)
        if self.duration is not None:
            ov["duration"] = float(self.duration)
        return cond, ov

    def env_overrides(self) -> dict[str, Any]:
        ov = dict(self.env_config)
        if self.duration is not None:
            ov["duration"] = float(self.duration)
        return ov

    def saved(self) -> dict[str, Any]:
        """The config as stored in info.json (no output path, no worker / task sizes)."""
        d = to_dict(self)
        for k in ("out", "workers", "backend", "address", "envs_per_worker"):
            d.pop(k)
        d["env"] = canonical_env_name(self.env)
        if self.suite is not None:  # the conditions say which env, config and mix
            for k in ("env", "env_config", "mix"):
                d.pop(k)
        else:
            d.pop("suite")
        return d

    def scene_conditions(self) -> list[dict[str, Any]]:
        """Per scene (index order) of a covering collection: its condition and config."""
        rows = []
        for i in range(int(self.scenes)):
            cond, ov = self.scene_condition(i)
            assert cond is not None
            rows.append(
                {"seed": int(self.seed) + i, "condition": cond.name, "env": cond.env,
                 "env_config": ov, "mix": cond.mix}
            )  # fmt: skip
        return rows


# ------------------------------------------------------------------ one scene (any process)

_WORKER_ENV: dict[str, Any] = {}  # per process: env config key -> the env built from it
_MAX_ENVS = 8  # a covering collection alternates between a few configurations


def _env_for(cfg: CollectConfig, i: int) -> tuple[Any, str]:
    """The env of scene i (built once per configuration and process) and its env name."""
    cond, overrides = cfg.scene_condition(i)
    name = cfg.env if cond is None else cond.env
    mix = cfg.mix if cond is None else cond.mix_dict()
    key = json.dumps([canonical_env_name(name), overrides, mix], sort_keys=True)
    env = _WORKER_ENV.get(key)
    if env is None:
        if len(_WORKER_ENV) >= _MAX_ENVS:
            _WORKER_ENV.pop(next(iter(_WORKER_ENV))).close()
        env = make_env(
            name,
            overrides,
            mix=None if mix is None else parse_mix(mix),
            ego_target_speed=cfg.ego_target_speed,
        )
        _WORKER_ENV[key] = env
    return env, name


def collect_scene(cfg: CollectConfig, i: int) -> Scene:
    """Simulate scene i of `cfg` (reset seed cfg.seed + i) with the expert driving the ego."""
    env, env_name = _env_for(cfg, i)
    seed = int(cfg.seed) + int(i)
    env.reset(seed=seed)
    expert = Expert(env, target_speed=cfg.ego_target_speed)
    rec = SceneRecorder(env, ego_label="expert")
    done = False
    while not done:
        _, _, terminated, truncated, _ = expert.step_env(env)
        rec.record()
        done = bool(terminated or truncated)
    name = canonical_env_name(env_name)
    return rec.scene(f"{name.removesuffix('-v0')}-{seed:08d}", seed=seed, env_name=name)


def _scene_init(cfg_d: dict[str, Any]) -> CollectConfig:
    return from_dict(CollectConfig, cfg_d)


def _scene_task(cfg: CollectConfig, chunk: list[int]) -> list[Scene]:
    """One worker task: envs_per_worker scenes, simulated one after the other."""
    return [collect_scene(cfg, i) for i in chunk]


def _scenes(cfg: CollectConfig, progress: bool, stats: RunStats | None = None) -> Iterator[Scene]:
    """The scenes in index order, streamed from the workers (motionlm.parallel)."""
    n, E = int(cfg.scenes), int(cfg.envs_per_worker)
    chunks = [list(range(i, min(i + E, n))) for i in range(0, n, E)]
    for scenes in iter_ordered(
        _scene_task,
        chunks,
        workers=cfg.workers,
        backend=cfg.backend,
        init=_scene_init,
        init_args=(to_dict(cfg),),
        address=cfg.address,
        progress=progress,
        desc="collect " + (cfg.covering().name if cfg.suite else canonical_env_name(cfg.env)),
        stats=stats,
    ):
        yield from scenes


def _info_extra(cfg: CollectConfig) -> dict[str, Any]:
    """info.json "extra": the collect config; a covering collection adds each scene's
    condition and env config (`scene_conditions`, index order)."""
    extra: dict[str, Any] = {"collect": cfg.saved()}
    if cfg.suite is not None:
        extra["scene_conditions"] = cfg.scene_conditions()
    return extra


def collect(cfg: CollectConfig, progress: bool = False, overwrite: bool = False) -> Path:
    """Simulate `cfg.scenes` scenes and write the dataset to `cfg.out`; returns the path."""
    log.info(
        "collecting %d %s scenes into %s (%d %s workers)",
        cfg.scenes, cfg.covering().name if cfg.suite else cfg.env, cfg.out, cfg.workers,
        cfg.backend,
    )  # fmt: skip
    stats = RunStats()
    path = write_dataset(
        cfg.out,
        _scenes(cfg, progress, stats),
        info_extra=_info_extra(cfg),
        shard_size=cfg.shard_size,
        overwrite=overwrite,
    )
    if stats.restarts:
        log.warning(
            "%s: %d worker restart(s); their scenes were simulated again", path, stats.restarts
        )
    return path
