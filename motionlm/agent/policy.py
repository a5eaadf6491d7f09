"""Driving policies for closed-loop evaluation: the expert, a constant-velocity baseline and
the model (eager checkpoint or exported runtime), all behind one small protocol.

    policy = load_policy("runs/ft", num_rollouts=16, plan_choice="mode")   # or "expert", ...
    env = make_env("highway"); env.reset(seed=100000)
    policy.reset(env, seed=100000)
    while not done:
        acc, steer = policy.act(env)               # physical units, (2,)
        env.step(env_action(env, [acc, steer]))
        policy.last_plan                           # futures / modes / chosen plan (viz)

Model policies replan every `replan_every_s` (0.5 s, the token rate): the recent history
(`SceneRecorder.recent_scene(H)`) becomes one window centred on the ego (`make_window`), the
model samples R joint rollouts (`plan_fn(batch) -> (xy (R, A, T, 2), tokens)` in the window
frame), `aggregate_modes` clusters them, the ego's plan (slot 0) is chosen — the most likely
mode ("mode"), the first sampled rollout ("sample"), or one greedy rollout ("greedy") —
moved to the world frame and tracked by the inverse-bicycle controller
(`motionlm.agent.controller`) at every 0.1 s step until the next replan.

Smoothing across replans (all off by default; `motionlm eval` flags of the same names):
the tracker's `ControllerConfig` can drive the speed by an acceleration profile fitted to each
plan instead of tracking its positions (longitudinal="profile": the acceleration is continuous
across replans and a sampled plan's noise is averaged; the option that meets the smoothness
goal, see docs/results.md), resample plans with the C2 spline and start it at the
discrete bicycle's velocity (interpolation="c2", start_velocity="discrete": a smooth plan is
then tracked at its own jerk) and rate-limit the acceleration command (max_jerk, braking at
or below jerk_bypass_acc passes at once); a PlanFollower can blend a new plan's path from
the previous one (plan_blend_steps); a ModelPolicy can keep the mode closest to the plan it
follows unless the most likely mode is much more likely (mode_hysteresis).

The recorder: only one `SceneRecorder` may log an env (they tag vehicles with track ids).
`reset(env, seed, recorder=rec)` shares the caller's recorder (the caller records after each
env.step); without it the policy makes and feeds its own.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from motionlm.agent.controller import (
    ACC_RANGE,
    ControllerConfig,
    VehicleState,
    acceleration_profile,
    ego_state,
    interpolate_plan,
    start_velocity,
    track,
)

log = logging.getLogger(__name__)

PlanFn = Callable[[Mapping[str, np.ndarray]], tuple[np.ndarray, np.ndarray]]
PlanChoice = Literal["mode", "greedy", "sample", "checked"]
# checked: the most likely mode of the rollouts whose ego future does not run into another
# car or leave the lanes within 3 s (motionlm.agent.plan_check): a planner on the model's
# proposals.
PLAN_CHOICES: tuple[str, ...] = ("mode", "greedy", "sample", "checked")
# Where a plan's tokens start (the tokenizer start delta of each modeled agent, which only the
# decoding of tokens to waypoints reads): "trained" = as the checkpoint's windows say
# (features.start_delta: the position one token step before now, MotionLM's Verlet start, or
# the current velocity); "velocity" = now minus the current velocity times token_dt for any
# checkpoint (motionlm.features.with_velocity_start).
PlanStart = Literal["trained", "velocity"]
# Nucleus masses (top-p) of the sampled rollouts, one per use:
# closed loop (`motionlm eval`): the tail of the token distribution, sampled at every replan,
# is what drives cars off the road. On 50 held-out seeds (mode of 16 rollouts) 0.95 -> 0.5
# cut the crash-or-off-road rate of a fine-tuned model from 0.88 to 0.36 and of two DAgger
# models from 0.42 / 0.60 to 0.30 / 0.44; at 0.3, near greedy decoding, some models get worse.
CLOSED_LOOP_TOP_P = 0.5
# Open loop (`motionlm eval --open-loop`): minADE / minFDE over 6 modes reward diverse rollouts.
OPEN_LOOP_TOP_P = 0.95
# DAgger's learner rollouts and round evaluations: a wider nucleus explores more states for
# the expert to label, and DaggerConfig.top_p must keep its value for runs to resume.
DAGGER_ROLLOUT_TOP_P = 0.95
PLAN_STARTS: tuple[str, ...] = ("trained", "velocity")
BUILTIN_POLICIES: dict[str, str] = {
    "expert": "expert",
    "constant-velocity": "constant-velocity",
    "constant_velocity": "constant-velocity",
    "cv": "constant-velocity",
    # Diagnostics: the expert's own 8-s continuation (simulated on a copy of the env at
    # every replan) followed through the plan interface, raw or through the Verlet tokenizer.
    # They bound what any model can reach with this replan rate, tokenizer and controller.
    "expert-plan": "expert-plan",
    "expert-tokens": "expert-tokens",
    # The expert with correlated acceleration noise (a DAgger rollout policy, DART-style).
    "perturbed-expert": "perturbed-expert",
    # The expert with heading lapses (a DAgger rollout policy, DART for lateral drift).
    "drifting-expert": "drifting-expert",
    # The expert with random stops to a standstill (a DAgger rollout policy: the restart).
    "stopping-expert": "stopping-expert",
    # Log replay baselines (`motionlm.agent.baselines`): the logged ego continuation through
    # the plan interface, and IDM speed along the lane graph.
    "logged": "logged",
    "idm": "idm",
}


class PolicyError(ValueError):
    """A policy spec does not name a policy, or a policy is used before reset()."""


@runtime_checkable
class Policy(Protocol):
    """What closed-loop evaluation drives. `act` returns [acceleration m/s^2, steering rad]."""

    name: str
    last_plan: dict[str, Any] | None

    def reset(self, env: Any, seed: int) -> None: ...

    def act(self, env: Any) -> np.ndarray: ...


# ------------------------------------------------------------------------------- expert


def make_expert(env: Any) -> Any:
    """The expert of an env: its own (`env.unwrapped.make_expert()`: the log replay's
    ReplayExpert) or highway-env's IDM + MOBIL `motionlm.sim.Expert`. Both give
    `act(vehicle)` and `continuation(env, S)`."""
    own = getattr(env.unwrapped, "make_expert", None)
    if own is not None:
        return own()
    from motionlm.sim.expert import Expert

    return Expert(env)


class ExpertPolicy:
    """The IDM + MOBIL shadow expert (`motionlm.sim.Expert`) driving the ego directly."""

    ego_label = "expert"

    def __init__(self, name: str = "expert") -> None:
        self.name = name
        self.last_plan: dict[str, Any] | None = None
        self.replanned = True  # every call is a fresh decision
        self._expert: Any = None

    def reset(self, env: Any, seed: int, recorder: Any = None) -> None:
        self._expert = make_expert(env)
        self.last_plan = None

    def act(self, env: Any) -> np.ndarray:
        if self._expert is None:
            raise PolicyError(f"{self.name}: act() before reset()")
        return np.asarray(self._expert.act(env.unwrapped.vehicle), np.float64)


class PerturbedExpertPolicy(ExpertPolicy):
    """The expert with temporally correlated noise on its acceleration (DART, Laskey et al.
    2017): it drives near the expert's states but now and then closer to the car ahead than
    the expert would, with an ordinary driving history before those states. As a DAgger
    `rollout_policy` the clean expert labels every replan. The noise is an Ornstein-Uhlenbeck
    process (stationary std `sigma` m/s^2, time constant `tau_s`), seeded by the episode seed.

    Meant to avoid the constant-velocity driver's tell-tale history (exactly constant speed
    before its braking labels). Measured on 100 held-out seeds (docs/experiments.md): its
    labels gave the best DAgger row of the label sources tried but, like all of them, do not
    make the model react to the gap to the car ahead.
    """

    ego_label = "learner"  # not good driving: never a fine-tuning centre agent

    def __init__(
        self, name: str = "perturbed-expert", sigma: float = 2.0, tau_s: float = 2.0
    ) -> None:
        super().__init__(name)
        if not sigma >= 0 or not tau_s > 0:
            raise PolicyError(f"{name}: sigma >= 0 and tau_s > 0 required")
        self.sigma, self.tau_s = float(sigma), float(tau_s)
        self._rng = np.random.default_rng(0)
        self._noise = 0.0

    def reset(self, env: Any, seed: int, recorder: Any = None) -> None:
        super().reset(env, seed, recorder)
        self._rng = np.random.default_rng([int(seed), 17])
        self._noise = float(self._rng.normal(0.0, self.sigma))

    def act(self, env: Any) -> np.ndarray:
        control = super().act(env)
        dt = 1.0 / float(env.unwrapped.config.get("policy_frequency", 10))
        rho = math.exp(-dt / self.tau_s)
        self._noise = rho * self._noise + self.sigma * math.sqrt(1 - rho * rho) * float(
            self._rng.normal()
        )
        lo, hi = ACC_RANGE
        control[0] = float(np.clip(control[0] + self._noise, lo, hi))
        return control


def _event_starts(rng: np.random.Generator, rate_per_s: float, dt: float) -> bool:
    """Whether a Poisson process of `rate_per_s` fires within one frame of `dt` seconds
    (one uniform draw from `rng`): the lapses and stops of the DART rollout policies."""
    return bool(rng.random() < 1.0 - math.exp(-rate_per_s * dt))


LAPSE_MAX_STEER = 0.05  # rad: a lapse turns gently (the bicycle's 0.25 rad/s at 25 m/s)


class DriftingExpertPolicy(ExpertPolicy):
    """The expert with heading lapses: DART (Laskey et al. 2017) for the lateral drift.

    Now and then (a Poisson process of rate `lapse_rate_per_s`) it turns to a small heading
    error off its lane's direction (|error| uniform in `heading_rad`, either side) and holds
    it for a time uniform in `lapse_s`, its speed still the expert's; then the expert drives
    again. A learner that holds a heading error drifts across the lanes this way (a 0.023 rad
    error held for 28 s, docs/results.md), and logged drivers never do, so nothing in the data
    shows the way back. As a DAgger `rollout_policy` the clean expert labels every replan,
    lapses included: the labels are the recovery from those states. A lapse ends early when
    the vehicle leaves the road. Seeded by the episode seed.
    """

    ego_label = "learner"  # not good driving: never a fine-tuning centre agent

    def __init__(
        self,
        name: str = "drifting-expert",
        lapse_rate_per_s: float = 1.0 / 6.0,
        heading_rad: tuple[float, float] = (0.01, 0.04),
        lapse_s: tuple[float, float] = (1.5, 5.0),
        turn_time_constant_s: float = 0.3,
    ) -> None:
        super().__init__(name)
        lo, hi = heading_rad
        a, b = lapse_s
        if not (lapse_rate_per_s >= 0 and 0 <= lo <= hi and 0 < a <= b):
            raise PolicyError(
                f"{name}: lapse_rate_per_s >= 0, 0 <= heading_rad[0] <= heading_rad[1] and "
                f"0 < lapse_s[0] <= lapse_s[1] required, got {lapse_rate_per_s}, "
                f"{heading_rad}, {lapse_s}"
            )
        if not turn_time_constant_s > 0:
            raise PolicyError(f"{name}: turn_time_constant_s > 0 required")
        self.rate, self.heading_rad, self.lapse_s = float(lapse_rate_per_s), (lo, hi), (a, b)
        self.tau = float(turn_time_constant_s)
        self._rng = np.random.default_rng(0)
        self._left = 0.0  # seconds of the current lapse left (0: the expert drives)
        self._target = 0.0  # the lapse's heading error, rad (+ = left of the lane)
        self.lapse_steps = 0  # frames driven in a lapse this episode

    def reset(self, env: Any, seed: int, recorder: Any = None) -> None:
        super().reset(env, seed, recorder)
        self._rng = np.random.default_rng([int(seed), 23])
        self._left, self._target, self.lapse_steps = 0.0, 0.0, 0

    def act(self, env: Any) -> np.ndarray:
        control = super().act(env)
        dt = 1.0 / float(env.unwrapped.config.get("policy_frequency", 10))
        veh = env.unwrapped.vehicle
        if self._left <= 0.0 and _event_starts(self._rng, self.rate, dt):
            self._left = float(self._rng.uniform(*self.lapse_s))
            size = float(self._rng.uniform(*self.heading_rad))
            self._target = size if self._rng.random() < 0.5 else -size
        if self._left <= 0.0:
            return control
        if not veh.on_road:
            self._left = 0.0
            return control
        self._left -= dt
        self.lapse_steps += 1
        lane = veh.lane
        lane_heading = float(lane.heading_at(lane.local_coordinates(veh.position)[0]))
        err = math.atan2(math.sin(veh.heading - lane_heading), math.cos(veh.heading - lane_heading))
        # The bicycle turns at about speed * steer / length rad/s: reach the target heading
        # error with time constant tau, then hold it (steer 0 on a straight lane).
        speed = max(float(veh.speed), 1.0)
        steer = (self._target - err) * float(veh.LENGTH) / (speed * self.tau)
        control[1] = float(np.clip(steer, -LAPSE_MAX_STEER, LAPSE_MAX_STEER))
        return control


class StoppingExpertPolicy(ExpertPolicy):
    """The expert with random stops: DART (Laskey et al. 2017) for standing still.

    Now and then (a Poisson process of rate `stop_rate_per_s`) it brakes at a deceleration
    uniform in `decel` (m/s^2) down to a standstill, steering as the expert does, and stands
    for a time uniform in `hold_s`; then the expert drives again. Logged drivers on a highway
    never stand still, so a learner that has braked to a stop behind a car blocking its lane
    (an NPC crash of the reckless mix) finds nothing in the data about pulling away: measured
    on seeds 910013 and 910022 (docs/results.md), it stands for the rest of the episode, the
    road ahead or the next lane free. As a DAgger `rollout_policy` the clean expert labels
    every replan, the stops included: the labels are the restart. Seeded by the episode seed.

    Measured (docs/results.md): one round of its labels on reckless traffic did not unstick
    the learner behind a blocked lane. Its own stops are on an open lane, so its labels pull
    straight away; the learner stands behind a stopped car, where the expert changes lanes.
    """

    ego_label = "learner"  # not good driving: never a fine-tuning centre agent

    def __init__(
        self,
        name: str = "stopping-expert",
        stop_rate_per_s: float = 1.0 / 12.0,
        decel: tuple[float, float] = (3.0, 6.0),
        hold_s: tuple[float, float] = (1.0, 5.0),
    ) -> None:
        super().__init__(name)
        d0, d1 = decel
        h0, h1 = hold_s
        if not (stop_rate_per_s >= 0 and 0 < d0 <= d1 <= -ACC_RANGE[0] and 0 <= h0 <= h1):
            raise PolicyError(
                f"{name}: stop_rate_per_s >= 0, 0 < decel[0] <= decel[1] <= {-ACC_RANGE[0]} "
                f"and 0 <= hold_s[0] <= hold_s[1] required, got {stop_rate_per_s}, {decel}, "
                f"{hold_s}"
            )
        self.rate, self.decel, self.hold_s = float(stop_rate_per_s), (d0, d1), (h0, h1)
        self._rng = np.random.default_rng(0)
        self._braking = 0.0  # the current stop's deceleration (0: no stop under way)
        self._hold = 0.0  # seconds left standing once stopped
        self.stop_steps = 0  # frames braking or standing in a stop this episode
        self.stand_steps = 0  # of those, frames at a standstill

    def reset(self, env: Any, seed: int, recorder: Any = None) -> None:
        super().reset(env, seed, recorder)
        self._rng = np.random.default_rng([int(seed), 29])
        self._braking, self._hold = 0.0, 0.0
        self.stop_steps, self.stand_steps = 0, 0

    def act(self, env: Any) -> np.ndarray:
        control = super().act(env)
        dt = 1.0 / float(env.unwrapped.config.get("policy_frequency", 10))
        speed = float(env.unwrapped.vehicle.speed)
        if self._braking <= 0.0 and _event_starts(self._rng, self.rate, dt):
            self._braking = float(self._rng.uniform(*self.decel))
            self._hold = float(self._rng.uniform(*self.hold_s))
        if self._braking <= 0.0:
            return control
        self.stop_steps += 1
        if speed > 0.05:  # braking: never past zero speed (no reverse)
            control[0] = -min(self._braking, speed / dt)
            return control
        self.stand_steps += 1
        control[0] = -speed / dt
        self._hold -= dt
        if self._hold <= 0.0:
            self._braking = 0.0
        return control


# ------------------------------------------------------------------------ plan followers


class PlanFollower:
    """Base of plan-based policies: replans every `replan_every_s`, tracks in between."""

    ego_label = "learner"
    needs_history = False  # True: keeps a SceneRecorder of recent frames (model inputs)

    def __init__(
        self,
        name: str,
        replan_every_s: float = 0.5,
        token_dt: float = 0.5,
        controller: ControllerConfig | None = None,
        update_target_speed: bool = True,
        plan_blend_steps: int = 0,
    ) -> None:
        self.name = name
        self.controller = controller or ControllerConfig()
        self.replan_steps = round(replan_every_s / self.controller.dt)
        if (
            self.replan_steps < 1
            or abs(self.replan_steps * self.controller.dt - replan_every_s) > 1e-6
        ):
            raise PolicyError(
                f"{name}: replan_every_s={replan_every_s} must be a positive multiple of "
                f"dt={self.controller.dt}"
            )
        self.token_dt = token_dt
        self.update_target_speed = update_target_speed
        # Frames over which a new plan's path is blended from the previous plan's (0: off):
        # see `blend_plans`.
        if int(plan_blend_steps) < 0:
            raise PolicyError(f"{name}: plan_blend_steps={plan_blend_steps} must be >= 0")
        self.plan_blend_steps = int(plan_blend_steps)
        self.last_plan: dict[str, Any] | None = None
        self.replanned = False
        self._dense: np.ndarray | None = None
        self._since = 0
        self._prev_acc: float | None = None  # the last acceleration command (jerk limit)
        self._profile: np.ndarray | None = None  # "profile" control: this plan's commands
        self.recorder: Any = None
        self._own_recorder = False

    def reset(self, env: Any, seed: int, recorder: Any = None) -> None:
        self.last_plan, self._dense, self._since, self.replanned = None, None, 0, False
        self._prev_acc, self._profile = None, None
        self.seed = int(seed)
        if recorder is None and self.needs_history:
            from motionlm.sim import make_recorder

            recorder = make_recorder(env, ego_label=self.ego_label)
            self._own_recorder = True
        else:
            self._own_recorder = False
        self.recorder = recorder

    def observe(self, env: Any) -> None:
        """See the current frame without driving (history during a scenario's prefix)."""
        if self._own_recorder and self.recorder.num_steps <= env.unwrapped.step_count:
            self.recorder.record()
        self._dense = None  # the next act() replans from the state it is handed
        self._prev_acc = None  # and the jerk limit starts from whatever it is doing
        self._profile = None

    def make_plan(self, env: Any, state: VehicleState) -> dict[str, Any]:
        """{"chosen": (T, 2) world waypoints at token_dt, ...viz extras}. Subclasses."""
        raise NotImplementedError

    def act(self, env: Any) -> np.ndarray:
        state = ego_state(env)
        if self._own_recorder and self.recorder.num_steps <= env.unwrapped.step_count:
            self.recorder.record()  # our own recorder: log the frame the env stepped to
        self.replanned = self._dense is None or self._since >= self.replan_steps
        if self.replanned:
            plan = self.make_plan(env, state)
            vel = start_velocity(state, self._prev_acc, self.controller)
            dense = interpolate_plan(
                plan["chosen"],
                state.xy,
                vel,
                token_dt=self.token_dt,
                dt=self.controller.dt,
                method=self.controller.interpolation,
            )
            if self.plan_blend_steps and self._dense is not None:
                dense = blend_plans(self._dense, self._since, dense, self.plan_blend_steps)
            self._dense = dense
            self._since = 0
            self.last_plan = plan
            if self.controller.longitudinal == "profile":
                self._profile = acceleration_profile(
                    dense, state.speed, self._prev_acc, self.controller
                )
            if self.update_target_speed:
                # IDM followers read the ego's target speed as its desired speed.
                d = np.diff(self._dense[: round(2.0 / self.controller.dt) + 1], axis=0)
                v_plan = float(np.linalg.norm(d, axis=-1).mean() / self.controller.dt)
                env.unwrapped.vehicle.target_speed = float(np.clip(v_plan, 0.0, 40.0))
        target = None  # set only under "profile" control (the profile exists only then)
        if self._profile is not None:
            target = float(self._profile[min(self._since, len(self._profile) - 1)])
        acc, steer = track(
            state, self._dense, self._since, self.controller, self._prev_acc, acc_target=target
        )
        self._prev_acc = acc
        self._since += 1
        return np.array([acc, steer])


def blend_plans(old: np.ndarray, since: int, new: np.ndarray, steps: int) -> np.ndarray:
    """`new` (S, 2) dense plan whose first `steps` frames move like the previous plan `old`
    (dense, `since` frames after its own replan) and hand over to `new` linearly.

    Displacements from the replan point are blended: frame j of the result is new[0] +
    w_j (old[since + j] - old[since]) + (1 - w_j) (new[j] - new[0]), w_j = 1 - j / (steps + 1)
    for j <= steps, 0 after (the old plan extrapolated linearly past its end). The start
    stays at the vehicle (new[0]) and a replan no longer switches the path in one frame.
    """
    old = np.asarray(old, np.float64)
    new = np.asarray(new, np.float64)
    n = min(int(steps), len(new) - 1)
    if n < 1 or len(old) < 2:
        return new
    idx = since + np.arange(n + 1)
    over = np.maximum(idx - (len(old) - 1), 0)[:, None]
    o = old[np.minimum(idx, len(old) - 1)] + over * (old[-1] - old[-2])  # (n+1, 2)
    w = (1.0 - np.arange(n + 1) / (n + 1))[:, None]
    out = new.copy()
    out[: n + 1] = new[0] + w * (o - o[0]) + (1 - w) * (new[: n + 1] - new[0])
    return out


def hysteresis_choice(
    modes: np.ndarray, prob: np.ndarray, previous: np.ndarray, ratio: float
) -> int:
    """Index of the mode to follow: of the modes at least 1 / `ratio` times as likely as the
    most likely one, the one closest to the previous plan's remaining path (so a mode much
    less likely than the best is never kept, and the best wins when nothing else is close).

    modes: (K, T, 2) candidate waypoints; prob: (K,) their probabilities; previous: (T, 2) the
    previous plan at the same times (NaN rows where it has no waypoint). Closeness is the mean
    distance over the rows the previous plan covers. ratio <= 1 or no previous row: the most
    likely mode (argmax prob, first on ties).
    """
    prob = np.asarray(prob, np.float64)
    best = int(np.argmax(prob))
    prev = np.asarray(previous, np.float64)
    ok = np.all(np.isfinite(prev), axis=-1)
    if ratio <= 1.0 or not ok.any() or len(prob) < 2:
        return best
    dist = np.linalg.norm(np.asarray(modes, np.float64)[:, ok] - prev[ok], axis=-1).mean(-1)
    dist[prob * ratio < prob[best]] = np.inf
    return int(np.argmin(dist))


class ConstantVelocityPolicy(PlanFollower):
    """Baseline: keep the current speed and heading (a straight plan), via the controller."""

    ego_label = "learner"

    def __init__(
        self, name: str = "constant-velocity", horizon_tokens: int = 16, **kw: Any
    ) -> None:
        super().__init__(name, update_target_speed=False, **kw)
        self.horizon_tokens = horizon_tokens

    def make_plan(self, env: Any, state: VehicleState) -> dict[str, Any]:
        k = np.arange(1, self.horizon_tokens + 1) * self.token_dt * max(state.speed, 0.0)
        d = np.array([math.cos(state.heading), math.sin(state.heading)])
        return {"chosen": state.xy + k[:, None] * d}


class ExpertPlanPolicy(PlanFollower):
    """Diagnostic: the expert's plan, followed like a model's (the pipeline's ceiling).

    At every replan the IDM + MOBIL expert drives a copy of the env for `horizon_tokens`
    token steps (`Expert.continuation`, the same label DAgger uses); its positions at the
    token rate are the plan. With `tokenize=True` the plan first goes through `tokenizer`
    (default: the default Verlet tokenizer) from the ego's start state, exactly as a model's
    tokens would be decoded. The gap to `expert` is the cost of replanning every
    `replan_every_s` and tracking; the gap between the two is the tokenizer's.
    """

    ego_label = "learner"

    def __init__(
        self,
        name: str = "expert-plan",
        horizon_tokens: int = 16,
        tokenize: bool = False,
        tokenizer: Any = None,
        **kw: Any,
    ) -> None:
        super().__init__(name, **kw)
        self.horizon_tokens = int(horizon_tokens)
        self.tokenize = bool(tokenize)
        self._tokenizer = tokenizer
        self._expert: Any = None
        self._hist: list[np.ndarray] = []

    def reset(self, env: Any, seed: int, recorder: Any = None) -> None:
        super().reset(env, seed, recorder)
        self._expert = make_expert(env)
        self._hist = []
        if self.tokenize and self._tokenizer is None:
            from motionlm.tokenizer import build_tokenizer

            self._tokenizer = build_tokenizer()

    def act(self, env: Any) -> np.ndarray:
        self._hist.append(np.array(env.unwrapped.vehicle.position, np.float64))
        return super().act(env)

    def make_plan(self, env: Any, state: VehicleState) -> dict[str, Any]:
        if self._expert is None:
            raise PolicyError(f"{self.name}: act() before reset()")
        k = round(self.token_dt / self.controller.dt)
        xy, _, _ = self._expert.continuation(env, self.horizon_tokens * k)
        plan = xy[k - 1 :: k]  # (T, 2) world frame at the token rate
        if not self.tokenize:
            return {"chosen": plan}
        import torch

        from motionlm.tokenizer import StartState

        if len(self._hist) > k:
            prev = self._hist[-1 - k]
        else:  # less than one token of history: extrapolate back at the current velocity
            d = np.array([math.cos(state.heading), math.sin(state.heading)])
            prev = state.xy - state.speed * self.token_dt * d
        o = state.xy  # tokenise around the ego (float32 keeps centimetres)
        start = StartState.from_numpy((state.xy - o)[None], [state.heading], (prev - o)[None])
        fut = torch.as_tensor(plan - o, dtype=torch.float32)[None]  # (1, T, 2)
        enc = self._tokenizer.encode(fut, torch.ones(1, len(plan), dtype=torch.bool), start)
        dec, _ = self._tokenizer.decode(enc.tokens, start)
        return {
            "chosen": dec[0].double().numpy() + o,
            "expert_plan": plan,
            "tokens": enc.tokens[0].numpy(),
            "clipped": int(enc.clipped.sum()),
        }


class ModelPolicy(PlanFollower):
    """A motion model in the loop (eager checkpoint by default; see module docstring).

    `plan_fn_factory(seed) -> plan_fn` and `features` replace the checkpoint: that is how
    tests plug in another runtime. `planner` (a `motionlm.agent.batching.BatchPlanner`:
    `generator(seed)`, `plan(batches, generators)`) does too, and can plan several episodes'
    windows in one call: eager checkpoints (`EagerPlanner`) and `ExportedPolicy`
    (`ExportedPlanner`) plan through one. A policy with a planner plans a window as a batch
    of one, or, attached to a `PlanBatcher` (`attach_batcher`), batched with the other
    lockstep episodes' windows: the same function, so the tokens are the same.
    """

    needs_history = True

    def __init__(
        self,
        checkpoint_path: str | Path | None = None,
        num_rollouts: int = 16,
        replan_every_s: float = 0.5,
        plan_choice: PlanChoice = "mode",
        temperature: float = 1.0,
        top_p: float = CLOSED_LOOP_TOP_P,
        seed: int = 0,
        num_modes: int = 6,
        name: str | None = None,
        plan_fn_factory: Callable[[int], PlanFn] | None = None,
        features: Any = None,
        device: str = "cpu",
        plan_tokens: int | None = None,
        plan_start: PlanStart = "trained",
        planner: Any = None,
        controller: ControllerConfig | None = None,
        mode_hysteresis: float = 1.0,
        hysteresis_tokens: int = 6,
        plan_blend_steps: int = 0,
        check_brake: float | None = None,
        check_braking_others: bool = False,
    ) -> None:
        if plan_choice not in PLAN_CHOICES:
            raise PolicyError(f"plan_choice={plan_choice!r}: expected one of {PLAN_CHOICES}")
        if plan_start not in PLAN_STARTS:
            raise PolicyError(f"plan_start={plan_start!r}: expected one of {PLAN_STARTS}")
        self.plan_start = plan_start
        if num_rollouts < 1:
            raise PolicyError(f"num_rollouts={num_rollouts}: must be >= 1")
        self.plan_choice = plan_choice
        self.num_rollouts = 1 if plan_choice == "greedy" else int(num_rollouts)
        self.temperature = 0.0 if plan_choice == "greedy" else float(temperature)
        if not 0.0 < float(top_p) <= 1.0:
            raise PolicyError(f"top_p={top_p}: must be in (0, 1]")
        self.top_p = float(top_p)
        self.base_seed = int(seed)
        self.num_modes = int(num_modes)
        # Mode choice with hysteresis ("mode" / "checked"): keep following the mode closest
        # to the previous plan's remaining first `hysteresis_tokens` waypoints unless the most
        # likely mode is more than `mode_hysteresis` times as likely (1.0: off, always the most
        # likely mode). See `hysteresis_choice`.
        if not float(mode_hysteresis) >= 1.0 or int(hysteresis_tokens) < 1:
            raise PolicyError(
                f"mode_hysteresis={mode_hysteresis} must be >= 1 and hysteresis_tokens="
                f"{hysteresis_tokens} >= 1"
            )
        self.mode_hysteresis = float(mode_hysteresis)
        self.hysteresis_tokens = int(hysteresis_tokens)
        # "checked" only: where every proposal overlaps another car, brake at check_brake
        # m/s^2 along the lane (own lane or either neighbour) if that overlaps later, and where
        # every free proposal leaves the road, keep the lane at their pace (None: off; see
        # plan_check); on a road with a route (`reset`), these plans follow the route.
        if check_brake is not None and (plan_choice != "checked" or not 0 < check_brake <= 6.0):
            raise PolicyError(
                f"check_brake={check_brake}: needs plan_choice='checked' (got {plan_choice!r}) "
                "and a deceleration in (0, 6] m/s^2 (the controller's range)"
            )
        self.check_brake = None if check_brake is None else float(check_brake)
        # "checked" only: also check the plans against the other cars braking on as their
        # history shows (CheckConfig.braking_others).
        if check_braking_others and plan_choice != "checked":
            raise PolicyError(
                f"check_braking_others needs plan_choice='checked' (got {plan_choice!r})"
            )
        self.check_braking_others = bool(check_braking_others)
        self.route: np.ndarray | None = None  # (P, 2) world; set at reset (see reset)
        self.pretrained: Any = None  # set for eager checkpoints
        # Tokens sampled per replan (None: the model's full horizon, 16 = 8 s). Fewer tokens
        # cost proportionally less; the ego only follows the first replan_every_s of a plan.
        self.plan_tokens = None if plan_tokens is None else int(plan_tokens)
        if self.plan_tokens is not None and (plan_fn_factory or planner) is not None:
            raise PolicyError("plan_tokens needs the eager checkpoint runtime (not a plan_fn)")
        if plan_fn_factory is None and planner is None:
            if checkpoint_path is None:
                raise PolicyError("ModelPolicy: give checkpoint_path, planner or plan_fn_factory")
            planner, features = self._eager(checkpoint_path, device)
        if features is None:
            raise PolicyError(
                "ModelPolicy: a plan_fn or planner needs the FeatureConfig (features=)"
            )
        self.features = features
        self.planner = planner
        self._factory = plan_fn_factory
        self._plan_fn: PlanFn | None = None
        self._gen: Any = None  # the episode's sampling generator (planner policies)
        self.batcher: Any = None  # a PlanBatcher (lockstep episodes), or None
        self.batch_slot = 0
        super().__init__(
            name or (Path(checkpoint_path).name if checkpoint_path else "model"),
            replan_every_s=replan_every_s,
            token_dt=features.token_dt,
            controller=controller,
            plan_blend_steps=plan_blend_steps,
        )

    def _eager(self, path: str | Path, device: str) -> tuple[EagerPlanner, Any]:
        from motionlm.checkpoint import load_pretrained

        pre = load_pretrained(path, device=device)
        self.pretrained = pre  # model, tokenizer, features (e.g. for DAgger fine-tuning)
        log.info("loaded %s (%s tokenizer)", path, pre.tokenizer.kind)
        planner = EagerPlanner(
            pre, self.num_rollouts, self.temperature, self.top_p, self.plan_tokens
        )
        return planner, pre.features

    def reset(self, env: Any, seed: int, recorder: Any = None) -> None:
        super().reset(env, seed, recorder)
        # The ego's way to its destination, where the road gives one (the roundabout's
        # navigation route, `ego_route()`: world (P, 2)): the checked planner's fallback
        # follows it at forks. The model never sees it.
        route_fn = getattr(env.unwrapped, "ego_route", None)
        self.route = None if route_fn is None else route_fn()
        # One generator per episode: the same seed gives the same rollouts.
        gen_seed = self.base_seed * 1_000_003 + int(seed)
        if self.planner is not None:
            self._gen = self.planner.generator(gen_seed)
            self._plan_fn = self._plan_window
        else:
            self._plan_fn = self._factory(gen_seed)

    def _plan_window(self, batch: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """A one-window batch through the planner: alone, or batched by the PlanBatcher."""
        if self.batcher is not None:
            return self.batcher.plan(self.batch_slot, self.planner, batch, self._gen)
        return self.planner.plan([batch], [self._gen])[0]

    def attach_batcher(self, batcher: Any, slot: int) -> None:
        """Plan through `batcher` (a PlanBatcher) as lockstep episode `slot`; None detaches.
        Policies without a planner (a plan_fn_factory) keep planning on their own."""
        self.batcher = batcher if self.planner is not None else None
        self.batch_slot = int(slot)

    def replica(self) -> ModelPolicy:
        """Another policy of the same configuration sharing the loaded model and planner (one
        per lockstep episode; each has its own episode state and generator after reset)."""
        import copy

        rep = copy.copy(self)
        rep.last_plan, rep._dense, rep._since, rep.replanned = None, None, 0, False
        rep._prev_acc = None
        rep.recorder, rep._own_recorder = None, False
        rep._plan_fn, rep._gen, rep.batcher, rep.batch_slot = None, None, None, 0
        return rep

    def make_plan(self, env: Any, state: VehicleState) -> dict[str, Any]:
        from motionlm.aggregate import aggregate_modes
        from motionlm.features import (
            from_frame,
            make_window,
            stack_windows,
            to_frame,
            with_velocity_start,
        )

        if self._plan_fn is None:
            raise PolicyError(f"{self.name}: act() before reset()")
        f = self.features
        scene = self.recorder.recent_scene(f.history_steps)
        w = make_window(scene, scene.tracks.num_steps - 1, scene.ego, f)
        if self.plan_start == "velocity":
            w = with_velocity_start(w, f.token_dt)
        xy, _tokens = self._plan_fn(stack_windows([w]))  # (R, A, T, 2) window frame
        xy = np.asarray(xy, np.float64)
        keep = np.ones(len(xy), bool)
        free = len(xy)  # proposals without an overlap ("checked"; all of them otherwise)
        on_road = len(xy)  # proposals that stay on the road ("checked"; all otherwise)
        brake: np.ndarray | None = None  # the fallback's (T, 2) world plan, if taken
        if self.plan_choice == "checked":
            from motionlm.agent.plan_check import (
                CheckConfig,
                checked_steps,
                first_overlap_step,
                forecast_others,
                lane_centre_segments,
                leaves_road,
                safe_rollouts,
            )

            check = CheckConfig(braking_others=self.check_braking_others)
            hist_dt = self.token_dt / f.steps_per_token
            seg_a, seg_b = lane_centre_segments(scene.road, w.origin)
            Tc = checked_steps(xy.shape[2], self.token_dt, check)
            # The ego's farthest reach within the check: its proposals' or holding its speed.
            ego_last = w.agent_feat[0, -1].astype(np.float64)
            reach = max(
                float(np.linalg.norm(xy[:, 0, :Tc] - ego_last[:2], axis=-1).max(initial=0.0)),
                float(np.hypot(ego_last[4], ego_last[5])) * Tc * self.token_dt,
            )
            forecast = forecast_others(
                w.agent_feat,
                w.agent_valid,
                xy.shape[1],
                Tc,
                self.token_dt,
                check,
                hist_dt,
                lanes=(seg_a, seg_b),
                reach_m=reach,
            )
            args = (w.agent_feat, w.agent_valid, self.token_dt, check, hist_dt, forecast)
            first = first_overlap_step(xy, *args)
            off = leaves_road(xy[:, 0], seg_a, seg_b, self.token_dt, check)
            keep = safe_rollouts(first, Tc, off)
            free = int((first >= Tc).sum())
            on_road = int((~off).sum())
            stays = bool(((first >= Tc) & ~off).any())
            if self.check_brake is not None and (free == 0 or not stays):
                from motionlm.agent.plan_check import (
                    BRAKE_SHIFT_S,
                    brake_first_overlap,
                    brake_plans,
                    followers,
                    free_pace,
                    lane_plans,
                )

                ego, T = w.agent_feat[0, -1], xy.shape[2]
                route = None if self.route is None else to_frame(self.route, w.origin)
                lanes = (seg_a, seg_b)
                dt = self.token_dt
                cands = brake_plans(ego, T, dt, self.check_brake, *lanes, route=route)
                if free:  # free proposals, all leaving the road: keep their pace, in lane
                    hold = brake_plans(ego, T, dt, 0.0, *lanes, lanes=(0,), route=route)
                    pace = lane_plans(
                        ego, free_pace(xy[first >= Tc, 0], ego), dt, *lanes, (0,), route
                    )
                    cands = [*pace, *hold, *cands]
                # Overlapping everywhere: the latest overlap; else the first free one.
                best, best_first = None, int(first.max()) if free == 0 else Tc - 1
                # A candidate counts as on the road once its move into a lane centre is done
                # (BRAKE_SHIFT_S): from just off the road, the way back is one.
                k0 = max(round(BRAKE_SHIFT_S / self.token_dt) - 1, 0)
                # A follower is left to react to the fallback (highway-env's drivers brake for
                # the car ahead): checked as the rollouts or the forecasts have it drive on, it
                # rear-ends every braking plan, and the fallback never yields.
                behind = followers(w.agent_feat, w.agent_valid)
                for i, b in enumerate(cands):  # own lane first: it wins ties
                    if (i or free) and leaves_road(
                        b[None, k0:], seg_a, seg_b, self.token_dt, check
                    )[0]:
                        continue
                    fb = brake_first_overlap(xy, b, *args, ignore=behind)
                    if fb > best_first:
                        best, best_first = b, fb
                        if free:
                            break
                if best is not None:
                    brake = from_frame(best, w.origin)
        K = min(self.num_modes, int(keep.sum()))
        # The ego's plan is the most likely mode of the ego's own futures (its marginal), not
        # of the joint futures: with 16 rollouts of 4 agents almost no two rollouts agree on
        # *every* agent, so the top joint mode is close to a random rollout (choosing it
        # crashed more often in closed loop than choosing the ego's own mode).
        kept = xy[keep]
        ego_modes = aggregate_modes(kept[:, :1].astype(np.float32), w.start_valid[:1], num_modes=K)
        ego_world = from_frame(xy[:, 0], w.origin)  # (R, T, 2)
        modes_world = from_frame(ego_modes.xy[:, 0].astype(np.float64), w.origin)  # (K, T, 2)
        chosen_mode = 0
        if self.plan_choice in ("mode", "checked") and self.mode_hysteresis > 1.0:
            chosen_mode = hysteresis_choice(
                modes_world[:, : self.hysteresis_tokens],
                ego_modes.prob,
                self._previous_path(modes_world.shape[1])[: self.hysteresis_tokens],
                self.mode_hysteresis,
            )
        chosen = (
            modes_world[chosen_mode] if self.plan_choice in ("mode", "checked") else ego_world[0]
        )
        if brake is not None:
            chosen = brake
        assignment = np.full(len(xy), -1, np.int64)  # -1: dropped by the check
        assignment[keep] = np.asarray(ego_modes.assignment, np.int64)
        return {
            "futures": ego_world.astype(np.float32),
            "assignment": assignment,
            "kept": keep,
            "mode_prob": np.asarray(ego_modes.prob, np.float32),
            "modes": modes_world.astype(np.float32),
            "chosen_mode": chosen_mode,
            "chosen": chosen,
            "free": free,
            "on_road": on_road,
            "fallback": brake is not None,
        }

    def _previous_path(self, T: int) -> np.ndarray:
        """(T, 2) the plan being followed at this replan's token times token_dt * (1..T)
        from now (NaN rows past its end, all NaN without one): what hysteresis compares."""
        out = np.full((T, 2), np.nan)
        if self._dense is None:
            return out
        k = round(self.token_dt / self.controller.dt)
        idx = self._since + k * np.arange(1, T + 1)
        ok = idx < len(self._dense)
        out[ok] = self._dense[idx[ok]]
        return out


class EagerPlanner:
    """A checkpoint's plans: B one-window batches sampled in ONE `motionlm.rollout.predict`
    call, scene b from generator b (`MotionLM.sample` with one generator per scene), so a
    batched call gives each window the plan a batch-of-one call gives it."""

    def __init__(
        self,
        pre: Any,
        num_rollouts: int,
        temperature: float,
        top_p: float,
        plan_tokens: int | None = None,
    ) -> None:
        self.pre = pre
        self.num_rollouts, self.temperature, self.top_p = num_rollouts, temperature, top_p
        self.plan_tokens = plan_tokens  # tokens per replan (None: the model's horizon)

    def generator(self, seed: int) -> Any:
        import torch

        return torch.Generator(device=self.pre.model.device).manual_seed(int(seed))

    def plan(
        self, batches: list[Mapping[str, np.ndarray]], generators: list[Any]
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        from motionlm.agent.batching import concat_batches, rows_exact
        from motionlm.rollout import predict

        if len(batches) > 1 and not rows_exact(self.pre.model.cfg.num_modeled, self.num_rollouts):
            return [self.plan([b], [g])[0] for b, g in zip(batches, generators)]
        pred = predict(
            self.pre.model,
            self.pre.tokenizer,
            concat_batches(batches),
            self.num_rollouts,
            list(generators),
            temperature=self.temperature,
            top_p=self.top_p,
            num_steps=self.plan_tokens,
        )
        return [(pred.xy[b], pred.tokens[b]) for b in range(len(batches))]


class ExportedPlanner:
    """An export's plans (onnxruntime): B windows in one `ExportedModel.predict` call, scene b
    drawn from its own np.random.Generator (what `plan_fn_for` does for one window)."""

    def __init__(
        self,
        model: Any,
        num_rollouts: int,
        temperature: float,
        top_p: float,
        greedy: bool,
        num_steps: int | None,
    ) -> None:
        self.model = model
        self.num_rollouts, self.temperature, self.top_p = num_rollouts, temperature, top_p
        self.greedy, self.num_steps = greedy, num_steps

    def generator(self, seed: int) -> np.random.Generator:
        return np.random.default_rng(int(seed))

    def plan(
        self, batches: list[Mapping[str, np.ndarray]], generators: list[Any]
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        from motionlm.agent.batching import concat_batches, rows_exact

        A = self.model.decoding.num_modeled
        if len(batches) > 1 and not rows_exact(A, self.num_rollouts):
            return [self.plan([b], [g])[0] for b, g in zip(batches, generators)]
        pred = self.model.predict(
            concat_batches(batches),
            self.num_rollouts,
            list(generators),
            self.temperature,
            0,
            self.top_p,
            self.greedy,
            self.num_steps,
        )
        return [(pred.xy[b], pred.tokens[b]) for b in range(len(batches))]


class ExportedPolicy(ModelPolicy):
    """ModelPolicy running an export directory through `motionlm.runtime` (onnxruntime)."""

    def __init__(self, export_dir: str | Path, threads: int = 1, **kw: Any) -> None:
        from motionlm.runtime import load_exported

        model = load_exported(export_dir, threads=threads)
        choice = kw.get("plan_choice", "mode")
        R = 1 if choice == "greedy" else int(kw.get("num_rollouts", 16))
        plan_tokens = kw.pop("plan_tokens", None)  # the runtime's num_steps
        planner = ExportedPlanner(
            model,
            num_rollouts=R,
            temperature=kw.get("temperature", 1.0),
            top_p=kw.get("top_p", CLOSED_LOOP_TOP_P),
            greedy=choice == "greedy",
            num_steps=plan_tokens,
        )
        kw.pop("device", None)
        super().__init__(
            None,
            planner=planner,
            features=model.feature_config,
            name=kw.pop("name", None) or Path(export_dir).name,
            **kw,
        )


def policy_kind(spec: str | Path) -> str:
    """What a spec names, without loading it: "expert", "constant-velocity", "checkpoint" or
    "export". Raises PolicyError "not a model: ..." otherwise (checked before spawning)."""
    key = str(spec).strip()
    if key.lower() in BUILTIN_POLICIES:
        return BUILTIN_POLICIES[key.lower()]
    p = Path(key)
    if (p / "export.json").exists():  # read_spec names the file if it is not a good one
        return "export"
    if p.is_dir() and (any(p.glob("*.onnx")) or any(p.glob("*.pt2"))):
        raise PolicyError(
            f"not a model: {p / 'export.json'} is missing (an export dir without its spec)"
        )
    if (
        (p / "checkpoints").is_dir()
        or (p / "pretrained_model").is_dir()
        or ((p / "config.json").is_file() and (p / "model.safetensors").is_file())
    ):
        return "checkpoint"
    raise PolicyError(
        f"not a model: {key} (expected 'expert', 'constant-velocity', a run dir with "
        "checkpoints/, a step dir with pretrained_model/, a pretrained_model dir with "
        "config.json + model.safetensors, or an export dir with export.json)"
    )


def reset_policy(policy: Any, env: Any, seed: int, recorder: Any) -> None:
    """`policy.reset` sharing the caller's SceneRecorder (one recorder per env)."""
    try:
        policy.reset(env, int(seed), recorder=recorder)
    except TypeError:  # a policy without the recorder keyword
        policy.reset(env, int(seed))


# The load_policy keyword arguments that build the plan follower's ControllerConfig.
CONTROLLER_KEYS: tuple[str, ...] = (
    "max_jerk",
    "jerk_bypass_acc",
    "interpolation",
    "start_velocity",
    "speed_time_constant_s",
    "longitudinal",
    "profile_horizon_s",
    "profile_time_constant_s",
)
# Kinds loaded from files (`policy_kwargs` of `motionlm eval` apply to them).
MODEL_SPEC_KINDS: tuple[str, ...] = ("checkpoint", "export")
# Kinds that follow plans through the controller (so their ControllerConfig decides behaviour;
# the first four take its keywords, the others always use the default).
PLAN_FOLLOWER_KINDS: tuple[str, ...] = (
    "checkpoint",
    "export",
    "expert-plan",
    "expert-tokens",
    "constant-velocity",
    "logged",
    "idm",
)
_DEFAULT_CONTROLLER_KINDS: tuple[str, ...] = ("constant-velocity", "logged", "idm")


def _model_files(spec: str | Path, kind: str) -> list[Path]:
    """The files a checkpoint / export spec resolves to now (a run dir: its newest step)."""
    if kind == "checkpoint":
        from motionlm.checkpoint import pretrained_dir

        root = pretrained_dir(str(spec).strip())
    else:
        root = Path(str(spec).strip())
    return sorted(f for f in root.rglob("*") if f.is_file())


def policy_fingerprint(spec: str | Path, **kwargs: Any) -> dict[str, Any]:
    """What decides a policy's behaviour beyond its spec string, for evaluations that are
    reused by configuration (`motionlm eval --suite`):

    - "policy_digest": the sha256 (first 16 hex digits) of the model files a checkpoint or
      export spec resolves to *now* (a run dir follows checkpoints/last, so a run trained
      further under the same path gets a new digest); None for the built-in policies;
    - "controller": the ControllerConfig (as a dict) that plan-following policies drive
      with, defaults included, so a changed default is a changed configuration (constant
      velocity and the log-replay baselines take no controller keywords: theirs is the
      default); None for the expert and its perturbations, which drive directly.
    """
    import dataclasses
    import hashlib

    kind = policy_kind(spec)
    digest = None
    if kind in MODEL_SPEC_KINDS:
        h = hashlib.sha256()
        for f in _model_files(spec, kind):  # a few MB: read whole
            h.update(f.name.encode() + b"\0" + f.read_bytes())
        digest = h.hexdigest()[:16]
    controller = None
    if kind in PLAN_FOLLOWER_KINDS:
        given = kwargs.get("controller")
        if kind in _DEFAULT_CONTROLLER_KINDS:
            cfg = ControllerConfig()
        elif isinstance(given, ControllerConfig):
            cfg = given
        else:
            cfg = ControllerConfig(**{k: kwargs[k] for k in CONTROLLER_KEYS if k in kwargs})
        controller = dataclasses.asdict(cfg)
    return {"policy_digest": digest, "controller": controller}


def load_policy(spec: str | Path, **kwargs: Any) -> Any:
    """Resolve a policy spec: "expert", "constant-velocity", a run / checkpoint /
    pretrained_model dir (ModelPolicy) or an export dir with export.json (ExportedPolicy).
    `kwargs` go to model policies (num_rollouts, plan_choice, temperature, top_p, seed,
    mode_hysteresis, plan_blend_steps, ...); `max_jerk`, `jerk_bypass_acc`, `interpolation`,
    `start_velocity`, `speed_time_constant_s`, `longitudinal`, `profile_horizon_s` and
    `profile_time_constant_s` set the tracking ControllerConfig of model and expert-plan
    policies."""
    kind = policy_kind(spec)
    limit = {k: kwargs.pop(k) for k in CONTROLLER_KEYS if k in kwargs}
    if limit:
        kwargs["controller"] = ControllerConfig(**limit)
    if kind == "expert":
        return ExpertPolicy()
    if kind == "constant-velocity":
        return ConstantVelocityPolicy()
    if kind == "perturbed-expert":
        return PerturbedExpertPolicy()
    if kind == "drifting-expert":
        return DriftingExpertPolicy()
    if kind == "stopping-expert":
        return StoppingExpertPolicy()
    if kind in ("logged", "idm"):
        from motionlm.agent.baselines import LaneIDMPolicy, LoggedPolicy

        every = kwargs.get("replan_every_s", 0.5)
        cls = LoggedPolicy if kind == "logged" else LaneIDMPolicy
        return cls(replan_every_s=every)
    if kind in ("expert-plan", "expert-tokens"):
        every = kwargs.get("replan_every_s", 0.5)
        return ExpertPlanPolicy(
            kind,
            tokenize=kind == "expert-tokens",
            replan_every_s=every,
            controller=kwargs.get("controller"),
            plan_blend_steps=kwargs.get("plan_blend_steps", 0),
        )
    if kind == "export":
        return ExportedPolicy(Path(str(spec).strip()), **kwargs)
    return ModelPolicy(Path(str(spec).strip()), **kwargs)
