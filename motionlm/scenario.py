"""Intervention scenarios as files: what to replay, not how (that is motionlm.eval.scenarios).

Every HG-DAgger intervention (and every learner crash or road departure in a DAgger rollout)
is a moment where the learner needed rescue. It is kept as a scenario: the env name and config,
the reset seed, the exact env actions applied before the moment (the *action prefix*), the step
at which the model under test takes over, and the expected outcome within ``horizon_s``:
"no_crash" (no ego crash), or "on_road" (no crash and the ego's centre stays on the drivable
area, `motionlm.sim.recorder.on_drivable_area`: a learner that left the road).
highway-env is deterministic given the seed and the actions, so no simulator snapshot is needed:
replaying the prefix reproduces the state bit for bit. DAgger writes them (RUN/scenarios/ grows
with every round); `motionlm eval --scenarios` replays them.

File format (RUN/scenarios/<name>.json, one scenario per file)::

    {"format": "motionlm-scenario", "version": 1, "name": "r001-s200017-t0142-ttc",
     "env": "highway-v0", "env_overrides": {...}, "seed": 200017,
     "start_step": 142,               # the model drives from this step on
     "actions": [[a, s], ...],        # env actions (normalised, as passed to env.step) 0..start-1
     "target_speed": [v, ...],        # the ego's target_speed before each of those steps
     "horizon_s": 5.0, "expected": "no_crash",
     "source": {"round": 1, "reason": "ttc", "event_step": 152, "time_s": 15.2,
                "ego": {"x": ..., "y": ..., "heading": ..., "speed": ...}}}

    sc = make_scenario(round_index=1, env="highway-v0", env_overrides={}, seed=200017,
                       actions=actions, event_step=152, reason="ttc", lead_s=1.0, dt=0.1,
                       horizon_s=5.0)
    write_scenario("runs/dagger/scenarios", sc)
    suite = load_scenarios("runs/dagger/scenarios")

Only numpy and the JSON helpers of motionlm.config here (no simulator).
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from motionlm.config import atomic_write_text, read_json

SCENARIO_FORMAT = "motionlm-scenario"
SCENARIO_VERSION = 1
EXPECTED_OUTCOMES: tuple[str, ...] = ("no_crash", "on_road")


class ScenarioError(ValueError):
    """A scenario file is missing, malformed or from another version (names the file/field)."""


@dataclass(frozen=True)
class Scenario:
    """One replayable situation. See the module docstring for the file format."""

    name: str
    env: str
    seed: int
    start_step: int
    actions: np.ndarray  # (start_step, 2) float64, env-normalised actions of the prefix
    horizon_s: float = 5.0
    expected: str = "no_crash"
    env_overrides: dict[str, Any] = field(default_factory=dict)
    # NPC driver mix (motionlm.sim.parse_mix); None: highway-env's stock NPCs.
    mix: dict[str, float] | None = None
    source: dict[str, Any] = field(default_factory=dict)
    # (start_step,) the ego's `target_speed` before each prefix step, or None. Model policies
    # set it at every replan and IDM/MOBIL followers read it, so without it a replay of the
    # same actions can diverge (seen once in 44 replays).
    target_speed: np.ndarray | None = None

    def __post_init__(self) -> None:
        a = np.asarray(self.actions, np.float64).reshape(-1, 2)
        object.__setattr__(self, "actions", a)
        if self.target_speed is not None:
            ts = np.asarray(self.target_speed, np.float64).reshape(-1)
            object.__setattr__(self, "target_speed", ts)
            if len(ts) != len(a):
                raise ScenarioError(
                    f"scenario {self.name!r}: field target_speed has {len(ts)} values for "
                    f"{len(a)} prefix actions"
                )
        if self.start_step != len(a):
            raise ScenarioError(
                f"scenario {self.name!r}: field start_step={self.start_step} but "
                f"{len(a)} prefix actions"
            )
        if self.expected not in EXPECTED_OUTCOMES:
            raise ScenarioError(
                f"scenario {self.name!r}: field expected={self.expected!r} not in {EXPECTED_OUTCOMES}"
            )
        if not self.horizon_s > 0:
            raise ScenarioError(f"scenario {self.name!r}: field horizon_s must be > 0")

    def to_json(self) -> dict[str, Any]:
        return {
            "format": SCENARIO_FORMAT,
            "version": SCENARIO_VERSION,
            "name": self.name,
            "env": self.env,
            "env_overrides": self.env_overrides,
            "mix": self.mix,
            "seed": int(self.seed),
            "start_step": int(self.start_step),
            # float() repr round-trips exactly through JSON, so the replay is bit-identical.
            "actions": [[float(a), float(s)] for a, s in self.actions],
            "target_speed": None
            if self.target_speed is None
            else [float(v) for v in self.target_speed],
            "horizon_s": float(self.horizon_s),
            "expected": self.expected,
            "source": self.source,
        }


def scenario_name(round_index: int, seed: int, event_step: int, reason: str) -> str:
    """Stable file stem, e.g. ``r001-s200017-t0142-ttc``."""
    reason = re.sub(r"[^a-z0-9]+", "_", reason.lower()).strip("_") or "event"
    return f"r{round_index:03d}-s{seed}-t{event_step:04d}-{reason}"


def make_scenario(
    *,
    round_index: int,
    env: str,
    env_overrides: dict[str, Any],
    seed: int,
    actions: np.ndarray,  # (S, 2) every env action of the episode so far
    event_step: int,
    reason: str,
    lead_s: float,
    dt: float,
    horizon_s: float,
    ego: dict[str, float] | None = None,
    mix: dict[str, float] | None = None,
    ego_at_start: dict[str, float] | None = None,
    target_speed: np.ndarray | None = None,  # (S,) ego target speed before each step
    expected: str = "no_crash",
) -> Scenario:
    """A scenario whose model takes over ``lead_s`` before the event (clamped at step 0)."""
    start = max(0, int(event_step) - round(lead_s / dt))
    return Scenario(
        name=scenario_name(round_index, seed, event_step, reason),
        env=env,
        seed=int(seed),
        start_step=start,
        actions=np.asarray(actions, np.float64)[:start],
        target_speed=None if target_speed is None else np.asarray(target_speed)[:start],
        horizon_s=float(horizon_s),
        expected=expected,
        env_overrides=dict(env_overrides),
        mix=None if mix is None else dict(mix),
        source={
            "round": int(round_index),
            "reason": reason,
            "event_step": int(event_step),
            "time_s": round(event_step * dt, 3),
            "ego": ego or {},
            "ego_at_start": ego_at_start or {},
        },
    )


def write_scenario(directory: str | Path, scenario: Scenario) -> Path:
    """Write ``DIR/<name>.json`` atomically; an existing file with the same name is kept."""
    path = Path(directory) / f"{scenario.name}.json"
    if path.exists():
        return path
    atomic_write_text(path, json.dumps(scenario.to_json(), indent=1) + "\n")
    return path


def load_scenario(path: str | Path) -> Scenario:
    p = Path(path)
    d = read_json(p, "scenario file", ScenarioError)
    if not isinstance(d, dict) or d.get("format") != SCENARIO_FORMAT:
        raise ScenarioError(f"scenario file {p}: field format is not {SCENARIO_FORMAT!r}")
    if d.get("version") != SCENARIO_VERSION:
        raise ScenarioError(
            f"scenario file {p}: field version={d.get('version')!r}, this code reads {SCENARIO_VERSION}"
        )
    try:
        return Scenario(
            name=str(d["name"]),
            env=str(d["env"]),
            seed=int(d["seed"]),
            start_step=int(d["start_step"]),
            actions=np.asarray(d["actions"], np.float64).reshape(-1, 2),
            horizon_s=float(d.get("horizon_s", 5.0)),
            expected=str(d.get("expected", "no_crash")),
            env_overrides=dict(d.get("env_overrides") or {}),
            mix=d.get("mix"),
            source=dict(d.get("source") or {}),
            target_speed=None if d.get("target_speed") is None else d["target_speed"],
        )
    except KeyError as e:
        raise ScenarioError(f"scenario file {p}: missing field {e.args[0]!r}") from None
    except ScenarioError as e:
        raise ScenarioError(f"scenario file {p}: {e}") from None
    except (TypeError, ValueError) as e:  # a field of the wrong type or shape
        raise ScenarioError(f"scenario file {p}: malformed field: {e}") from None


def load_scenarios(directory: str | Path) -> list[Scenario]:
    """All ``*.json`` scenarios of a directory, sorted by name. Empty or missing -> error."""
    d = Path(directory)
    if not d.exists():
        raise ScenarioError(f"scenario directory {d} does not exist")
    if not d.is_dir():
        raise ScenarioError(f"scenario directory {d} is not a directory")
    files = sorted(d.glob("*.json"))
    if not files:
        raise ScenarioError(f"scenario directory {d} has no *.json scenario files")
    return [load_scenario(f) for f in files]


def scenario_stems(directory: str | Path) -> Sequence[str]:
    d = Path(directory)
    return sorted(p.stem for p in d.glob("*.json")) if d.is_dir() else []
