"""Replay intervention scenarios against a policy and judge them: the regression suite.

A scenario (`motionlm.scenario`: file format, make / write / load) is a seed, the exact env
actions before a moment where the learner needed rescue, and the step at which the model under
test takes over. Replay against any model (`load_policy` spec: a checkpoint, an export dir,
"expert", ...)::

    motionlm eval --scenarios runs/dagger/scenarios --model runs/dagger/rounds/002/train --out /tmp/s
    results = evaluate_scenarios("expert", "runs/dagger/scenarios", out_dir=None)

During the prefix a SceneRecorder shared with the policy (`reset_policy(policy, env, seed,
rec)`) logs every frame, so a model has its full history when it takes over.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from motionlm.agent.policy import reset_policy
from motionlm.config import atomic_write_text, save_json
from motionlm.scenario import Scenario, load_scenarios

log = logging.getLogger(__name__)


def ego_crashed(env: Any) -> bool:
    return bool(getattr(env.unwrapped.vehicle, "crashed", False))


@dataclass(frozen=True)
class ScenarioResult:
    name: str
    passed: bool
    crashed: bool
    crash_time_s: float | None  # seconds after the model took over
    steps_driven: int
    prefix_matches: bool  # the ego pose at the start matches the recorded one (if recorded)
    # expected "on_road": seconds after the take-over at which the ego left the road
    offroad_time_s: float | None = None

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


def scenario_env(scenario: Scenario) -> Any:
    if str(scenario.env).strip().lower() == "replay":  # a DAgger round on real logs
        from motionlm.sim.replay import make_replay_env

        return make_replay_env(**dict(scenario.env_overrides or {}))
    from motionlm.sim import make_env, parse_mix  # lazy: highway-env only when replaying

    mix = parse_mix(scenario.mix) if scenario.mix else None
    return make_env(scenario.env, scenario.env_overrides or None, mix=mix)


def replay_scenario(
    scenario: Scenario, policy: Any, make_env: Callable[[Scenario], Any] | None = None
) -> ScenarioResult:
    """Re-run the seed with the recorded prefix, hand control to ``policy``, judge the outcome.

    The policy shares a SceneRecorder that logs every frame of the prefix, so a model has its
    full history at the hand-over; it is first called (and plans) at ``start_step``.
    """
    from motionlm.sim import env_action, make_recorder
    from motionlm.sim.recorder import on_drivable_area

    env = (make_env or scenario_env)(scenario)
    try:
        env.reset(seed=scenario.seed)
        rec = make_recorder(env, ego_label="learner")
        reset_policy(policy, env, scenario.seed, rec)
        dt = 1.0 / float(env.unwrapped.config.get("policy_frequency", 10))
        ego = env.unwrapped.vehicle
        for i, a in enumerate(scenario.actions):
            if scenario.target_speed is not None:
                ego.target_speed = float(scenario.target_speed[i])
            _, _, terminated, truncated, _ = env.step(a)
            rec.record()
            if terminated or truncated:
                break
        prefix_ok = True
        ego0 = scenario.source.get("ego_at_start")
        if ego0:
            pos = np.asarray(env.unwrapped.vehicle.position, np.float64)
            # 1 mm: the recorded pose is float32 (~1e-4 m at x = 1 km); a diverged replay is metres off.
            prefix_ok = bool(np.allclose(pos, [ego0["x"], ego0["y"]], atol=1e-3))
        if ego_crashed(env):
            return ScenarioResult(scenario.name, False, True, 0.0, 0, prefix_ok)
        steps = math.ceil(scenario.horizon_s / dt - 1e-9)
        on_road = scenario.expected == "on_road"
        for i in range(steps):
            control = policy.act(env)
            _, _, terminated, truncated, _ = env.step(env_action(env, control))
            rec.record()
            if ego_crashed(env):
                return ScenarioResult(scenario.name, False, True, (i + 1) * dt, i + 1, prefix_ok)
            if on_road and not on_drivable_area(env.unwrapped.vehicle):
                t = (i + 1) * dt
                return ScenarioResult(scenario.name, False, False, None, i + 1, prefix_ok, t)
            if terminated or truncated:
                return ScenarioResult(scenario.name, True, False, None, i + 1, prefix_ok)
        return ScenarioResult(scenario.name, True, False, None, steps, prefix_ok)
    finally:
        env.close()


def evaluate_scenarios(
    policy_spec: Any,
    scenarios_dir: str | Path,
    out_dir: str | Path | None = None,
    make_env: Callable[[Scenario], Any] | None = None,
    policy_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Replay every scenario of a directory against a policy; returns (and writes) a summary.

    ``policy_spec``: a `load_policy` spec (str / path) or an already built policy object.
    Writes OUT/scenarios.json (summary + per-scenario rows) and OUT/scenarios.md when
    ``out_dir`` is given.
    """
    scenarios = load_scenarios(scenarios_dir)
    if isinstance(policy_spec, str | Path):
        from motionlm.agent.policy import load_policy

        policy = load_policy(str(policy_spec), **(policy_kwargs or {}))
        spec_name = str(policy_spec)
    else:
        policy = policy_spec
        spec_name = str(getattr(policy, "name", type(policy).__name__))
    rows = [replay_scenario(s, policy, make_env=make_env) for s in scenarios]
    passed = sum(r.passed for r in rows)
    summary: dict[str, Any] = {
        "policy": spec_name,
        "scenarios_dir": str(scenarios_dir),
        "num_scenarios": len(rows),
        "passed": passed,
        "failed": len(rows) - passed,
        "pass_rate": passed / len(rows),
        "results": [r.to_json() for r in rows],
    }
    log.info("scenarios: %d/%d passed (%s)", passed, len(rows), spec_name)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        save_json(summary, out / "scenarios.json")
        atomic_write_text(out / "scenarios.md", scenarios_markdown(summary))
    return summary


def scenarios_markdown(summary: dict[str, Any]) -> str:
    lines = [
        f"# Scenario suite: {summary['passed']}/{summary['num_scenarios']} passed",
        "",
        f"Policy `{summary['policy']}` on `{summary['scenarios_dir']}`.",
        "",
        "| scenario | result | crash after (s) | off the road after (s) |",
        "|---|---|---|---|",
    ]
    for r in summary["results"]:
        t = "" if r["crash_time_s"] is None else f"{r['crash_time_s']:.1f}"
        o = "" if r.get("offroad_time_s") is None else f"{r['offroad_time_s']:.1f}"
        lines.append(f"| {r['name']} | {'pass' if r['passed'] else 'FAIL'} | {t} | {o} |")
    return "\n".join(lines) + "\n"
