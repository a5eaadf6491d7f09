"""Driving conditions and condition suites: where the data did not go, as data.

    from motionlm.sim.conditions import load_suite
    suite = load_suite("default")             # motionlm/sim/suites/default.toml
    suite = load_suite("my_suite.toml")       # or any file of the same format
    for cond in suite.conditions:
        env = cond.make_env(seed=suite.seed)  # highway-env with the condition's config
        env.reset(seed=suite.seed)

A *condition* is one highway-env configuration: the road (highway / merge / roundabout),
highway-env config keys (lane count, vehicle count and density, episode duration), the NPC
driver mix, and optionally config keys *sampled* per seed from ranges (for collection that
covers a space of configurations). A *suite* is a named list of conditions with its held-out
seeds: `motionlm eval --suite NAME` scores a policy on each, `motionlm collect --suite NAME`
draws one condition (and its sampled keys) per scene and records it in the dataset's info.

File format (TOML; every key is checked, a typo is an error naming the file and key):

    [suite]
    name = "default"
    description = "..."
    seed = 910000          # first held-out seed: episode i of every condition uses seed + i
    episodes = 100         # episodes per condition (`--episodes` overrides)

    [[condition]]
    name = "lanes-3"
    env = "highway"        # highway | merge | roundabout
    mix = "none"           # none (stock IDM NPCs) | default (the labelled mix) | label=p,...
    weight = 1.0           # relative probability when a collection samples conditions
    description = "..."
    [condition.env_config] # highway-env config keys, as `--env-config`
    lanes_count = 3
    [condition.sample]     # keys drawn per seed: [lo, hi] ints -> integer, floats -> uniform
    vehicles_count = [20, 50]

Seeds. Sampled keys are drawn from `numpy.random.default_rng([SAMPLE_SALT, seed])`, so a seed
gives the same configuration in any process; the env's own randomness still comes from
`env.reset(seed=seed)`.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SUITES_DIR = Path(__file__).resolve().parent / "suites"
SAMPLE_SALT = 0x5C0DE  # separates the condition draw from every other use of a seed

_SUITE_KEYS = ("name", "description", "seed", "episodes")
_CONDITION_KEYS = ("name", "env", "mix", "weight", "description", "env_config", "sample")
_FIXED_KEYS = ("action", "simulation_frequency", "policy_frequency", "observation")


class SuiteError(ValueError):
    """A suite file or condition is malformed; the message names the file and the key."""


@dataclass(frozen=True)
class Condition:
    """One highway-env configuration to drive in.

    env: canonical highway-env name ("highway-v0"); env_config: fixed config keys;
    sample: key -> (lo, hi) drawn per seed (ints inclusive, floats uniform); mix: the NPC
    driver mix spec ("none", "default" or "label=p,..."); weight: sampling weight in a
    covering collection.
    """

    name: str
    env: str = "highway-v0"
    env_config: Mapping[str, Any] = field(default_factory=dict)
    sample: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    mix: str = "none"
    weight: float = 1.0
    description: str = ""

    def overrides(self, seed: int | None = None) -> dict[str, Any]:
        """The env config for `seed`: env_config plus the sampled keys (None: no sampling,
        which needs a condition without `sample`)."""
        ov = dict(self.env_config)
        if self.sample:
            if seed is None:
                raise SuiteError(f"condition {self.name!r} samples config keys: give a seed")
            rng = np.random.default_rng([SAMPLE_SALT, int(seed)])
            for key in sorted(self.sample):
                lo, hi = self.sample[key]
                if isinstance(lo, int) and isinstance(hi, int):
                    ov[key] = int(rng.integers(lo, hi + 1))
                else:
                    ov[key] = float(rng.uniform(float(lo), float(hi)))
        return ov

    def mix_dict(self) -> dict[str, float] | None:
        """The mix as `CollectConfig.mix` takes it: None for stock NPCs, else label -> p."""
        from motionlm.sim.drivers import parse_mix

        key = self.mix.strip().lower()
        if key in ("", "none"):
            return None
        return parse_mix(None if key == "default" else self.mix).to_dict()

    def make_env(self, seed: int | None = None) -> Any:
        """`motionlm.sim.make_env` for this condition (config drawn for `seed`); reset it
        with `env.reset(seed=seed)` before use."""
        from motionlm.sim.drivers import parse_mix
        from motionlm.sim.env import make_env

        mix = self.mix_dict()
        return make_env(self.env, self.overrides(seed), mix=None if mix is None else parse_mix(mix))

    def to_dict(self) -> dict[str, Any]:
        """The condition as its file's table (`suite_from_dict` reads it back)."""
        d: dict[str, Any] = {
            "name": self.name,
            "env": self.env,
            "mix": self.mix,
            "weight": self.weight,
            "description": self.description,
            "env_config": dict(self.env_config),
        }
        if self.sample:
            d["sample"] = {k: [v[0], v[1]] for k, v in self.sample.items()}
        return d


@dataclass(frozen=True)
class Suite:
    """A named list of conditions and its held-out seeds (seed .. seed + episodes - 1)."""

    name: str
    conditions: tuple[Condition, ...]
    seed: int
    episodes: int = 100
    description: str = ""
    source: str = ""  # the file it was read from

    def names(self) -> list[str]:
        return [c.name for c in self.conditions]

    def condition(self, name: str) -> Condition:
        for c in self.conditions:
            if c.name == name:
                return c
        raise SuiteError(f"suite {self.name!r} has no condition {name!r}; it has {self.names()}")

    def select(self, names: list[str] | None) -> Suite:
        """The suite restricted to `names` (in the suite's order); None: all."""
        if not names:
            return self
        wanted = [self.condition(n).name for n in names]  # raises on unknown names
        keep = tuple(c for c in self.conditions if c.name in wanted)
        return Suite(self.name, keep, self.seed, self.episodes, self.description, self.source)

    def draw(self, seed: int) -> Condition:
        """The condition of a covering collection's scene with reset seed `seed` (by weight,
        from a generator seeded by the seed alone: any process, any order)."""
        w = np.array([c.weight for c in self.conditions], np.float64)
        rng = np.random.default_rng([SAMPLE_SALT, 1, int(seed)])
        return self.conditions[int(rng.choice(len(w), p=w / w.sum()))]

    def to_dict(self) -> dict[str, Any]:
        """The suite as its file's content (`suite_from_dict` reads it back): stored in
        dataset info and results, so they hold the conditions, not a file name."""
        head = {"name": self.name, "description": self.description, "seed": self.seed}
        head["episodes"] = self.episodes
        return {"suite": head, "condition": [c.to_dict() for c in self.conditions]}


def builtin_suites() -> list[str]:
    """Names of the suites shipped in motionlm/sim/suites/."""
    return sorted(p.stem for p in SUITES_DIR.glob("*.toml"))


def suite_path(name_or_path: str | Path) -> Path:
    """A built-in suite name ("default") or a path to a .toml file -> the file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise SuiteError(f"suite file {p} does not exist")
        return p
    builtin = SUITES_DIR / f"{name_or_path}.toml"
    if builtin.is_file():
        return builtin
    raise SuiteError(
        f"unknown suite {str(name_or_path)!r}: not a file, and the built-in suites are "
        f"{', '.join(builtin_suites())}"
    )


def load_suite(name_or_path: str | Path) -> Suite:
    """Read and check a suite (built-in name or .toml path); errors name the file and key."""
    path = suite_path(name_or_path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SuiteError(f"{path}: not valid TOML: {e}") from e
    return suite_from_dict(data, str(path))


def suite_from_dict(data: Mapping[str, Any], source: str = "<dict>") -> Suite:
    """A suite from its parsed TOML ({"suite": {...}, "condition": [{...}, ...]})."""
    _strict(data, ("suite", "condition"), source, "")
    head = data.get("suite")
    if not isinstance(head, Mapping):
        raise SuiteError(f"{source}: missing table [suite]")
    _strict(head, _SUITE_KEYS, source, "suite.")
    for key in ("name", "seed"):
        if key not in head:
            raise SuiteError(f"{source}: missing key suite.{key}")
    seed, episodes = head["seed"], head.get("episodes", 100)
    if not isinstance(seed, int) or seed < 0:
        raise SuiteError(f"{source}: suite.seed must be an integer >= 0, got {seed!r}")
    if not isinstance(episodes, int) or episodes < 1:
        raise SuiteError(f"{source}: suite.episodes must be an integer >= 1, got {episodes!r}")
    raw = data.get("condition")
    if not isinstance(raw, list) or not raw:
        raise SuiteError(f"{source}: a suite needs at least one [[condition]]")
    conds = tuple(_condition(c, source, i) for i, c in enumerate(raw))
    names = [c.name for c in conds]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise SuiteError(f"{source}: condition name {dup[0]!r} appears more than once")
    return Suite(
        name=str(head["name"]),
        conditions=conds,
        seed=int(seed),
        episodes=int(episodes),
        description=str(head.get("description", "")),
        source=source,
    )


def _strict(d: Any, keys: tuple[str, ...], source: str, where: str) -> None:
    if not isinstance(d, Mapping):
        raise SuiteError(f"{source}: {where.rstrip('.') or 'the top level'} must be a table")
    unknown = sorted(set(d) - set(keys))
    if unknown:
        hint = difflib.get_close_matches(unknown[0], keys, n=1)
        extra = f" (did you mean {hint[0]!r}?)" if hint else ""
        raise SuiteError(
            f"{source}: unknown key {where}{unknown[0]}{extra}; known: {', '.join(keys)}"
        )


def _condition(c: Any, source: str, i: int) -> Condition:
    from motionlm.sim.drivers import DriverMixError, parse_mix
    from motionlm.sim.env import ENV_CLASSES, EnvConfigError, canonical_env_name

    where = f"condition[{i}]."
    _strict(c, _CONDITION_KEYS, source, where)
    if not isinstance(c.get("name"), str) or not c["name"].strip():
        raise SuiteError(f"{source}: {where}name must be a non-empty string")
    name = c["name"].strip()
    where = f"condition {name!r} "
    try:
        env = canonical_env_name(str(c.get("env", "highway")))
    except EnvConfigError as e:
        raise SuiteError(f"{source}: {where}env: {e}") from e
    known: dict[str, Any] = ENV_CLASSES[env].default_config()  # type: ignore[attr-defined]
    env_config = dict(c.get("env_config", {}))
    sample_raw = dict(c.get("sample", {}))
    for table, keys in (("env_config", env_config), ("sample", sample_raw)):
        for key in keys:
            if key in _FIXED_KEYS:
                raise SuiteError(
                    f"{source}: {where}{table}.{key} is fixed by motionlm.sim.make_env"
                )
            if key not in known:
                hint = difflib.get_close_matches(key, list(known), n=1)
                extra = f" (did you mean {hint[0]!r}?)" if hint else ""
                raise SuiteError(f"{source}: {where}{table}.{key}: not a {env} config key{extra}")
    both = sorted(set(env_config) & set(sample_raw))
    if both:
        raise SuiteError(f"{source}: {where}key {both[0]!r} is in both env_config and sample")
    sample: dict[str, tuple[float, float]] = {}
    for key, rng in sample_raw.items():
        ok = (
            isinstance(rng, list)
            and len(rng) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in rng)
            and all(math.isfinite(v) for v in rng)
            and rng[0] <= rng[1]
        )
        if not ok:
            raise SuiteError(f"{source}: {where}sample.{key} must be [lo, hi] numbers, lo <= hi")
        sample[key] = (rng[0], rng[1])
    duration = env_config.get("duration")
    if duration is not None and (not isinstance(duration, (int, float)) or duration <= 0):
        raise SuiteError(f"{source}: {where}env_config.duration must be > 0, got {duration!r}")
    mix = str(c.get("mix", "none"))
    if mix.strip().lower() not in ("", "none", "default"):
        try:
            parse_mix(mix)
        except DriverMixError as e:
            raise SuiteError(f"{source}: {where}mix: {e}") from e
    weight = c.get("weight", 1.0)
    if not isinstance(weight, (int, float)) or not weight > 0:
        raise SuiteError(f"{source}: {where}weight must be > 0, got {weight!r}")
    return Condition(
        name=name,
        env=env,
        env_config=env_config,
        sample=sample,
        mix=mix,
        weight=float(weight),
        description=str(c.get("description", "")),
    )
