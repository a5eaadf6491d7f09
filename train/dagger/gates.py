"""Intervention gates for HG-DAgger: when does the expert take the wheel, and when does it let go.

A gate watches two signals and returns whether the expert should be driving:

- ``ttc``: time-to-collision with the lead vehicle in the ego's lane, in seconds
  (``inf`` when nothing is ahead or the gap is opening). Fires below ``ttc_threshold``.
- ``discrepancy``: mean distance (m) between the learner's chosen plan and the expert's
  continuation over the same horizon. Fires above ``discrepancy_threshold``.

Hysteresis: once fired, the expert keeps driving until *every* enabled signal has been clear for
``release_s`` seconds in a row, where "clear" means ``ttc > ttc_threshold + ttc_margin`` and
``discrepancy < discrepancy_threshold * discrepancy_release``. Without it a gate that fires at
1.99 s and releases at 2.01 s would hand control back and forth every frame.

Usage::

    gate = InterventionGate(GateConfig(kinds=("ttc",)), dt=0.1)
    for step in range(T):
        active, reason = gate.update(step, ttc=lead_ttc(env), discrepancy=None)
        # reason is "ttc" / "discrepancy" on the step the gate fires, else ""

`plan_discrepancy` takes arrays so tests can build situations by hand; `lead_ttc(env)` reads a
live highway-env and computes the TTC with `motionlm.geometry.time_to_collision`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from motionlm import geometry, lanes

log = logging.getLogger(__name__)

GATE_KINDS: tuple[str, ...] = ("ttc", "discrepancy")


class GateError(ValueError):
    """A gate configuration is invalid (names the field)."""


@dataclass(frozen=True)
class GateConfig:
    """Which gates are on and their thresholds."""

    kinds: tuple[str, ...] = ()  # subset of GATE_KINDS; empty = plain DAgger (no gate)
    ttc_threshold: float = 2.0  # s: a typical "critical" TTC for highway following
    ttc_margin: float = 1.0  # s: release only once TTC > threshold + margin
    discrepancy_threshold: float = 2.0  # m: mean plan distance over the label horizon
    discrepancy_release: float = 0.5  # release when discrepancy < threshold * this
    release_s: float = 1.0  # s: signals must stay clear this long before the learner resumes
    # s: no firing before this much episode time: the learner has no history yet (features
    # use 1 s), and at spawn every car drives at its initial speed, so plans differ by speed
    # choice alone (observed: the discrepancy gate fired at step 0 of every episode).
    warmup_s: float = 1.0

    def __post_init__(self) -> None:
        bad = [k for k in self.kinds if k not in GATE_KINDS]
        if bad:
            raise GateError(f"gate kinds: unknown {bad[0]!r}; known: {', '.join(GATE_KINDS)}")
        if self.ttc_threshold <= 0 or min(self.ttc_margin, self.release_s, self.warmup_s) < 0:
            raise GateError(
                "gate ttc_threshold must be > 0, ttc_margin, release_s and warmup_s >= 0"
            )
        if self.discrepancy_threshold <= 0 or not 0 < self.discrepancy_release <= 1:
            raise GateError(
                "gate discrepancy_threshold must be > 0 and discrepancy_release in (0, 1]"
            )


def parse_gate_kinds(text: str | None) -> tuple[str, ...]:
    """``"ttc,discrepancy"`` -> ("ttc", "discrepancy"); None / "" -> () (no gate)."""
    if not text:
        return ()
    kinds = tuple(k.strip() for k in text.split(",") if k.strip())
    bad = [k for k in kinds if k not in GATE_KINDS]
    if bad:
        raise GateError(f"--gate: unknown gate {bad[0]!r}; known: {', '.join(GATE_KINDS)}")
    return kinds


def plan_discrepancy(
    plan_xy: np.ndarray, expert_xy: np.ndarray, valid: np.ndarray | None = None
) -> float:
    """Mean Euclidean distance (m) between two plans (T, 2) at the same times.

    The shorter one sets the horizon; ``valid`` (T,) masks steps. No valid step -> 0.
    """
    plan_xy, expert_xy = np.asarray(plan_xy, np.float64), np.asarray(expert_xy, np.float64)
    T = min(len(plan_xy), len(expert_xy))
    d = np.linalg.norm(plan_xy[:T] - expert_xy[:T], axis=-1)
    m = np.ones(T, bool) if valid is None else np.asarray(valid, bool)[:T]
    return float(d[m].mean()) if m.any() else 0.0


def lead_ttc(env: Any, recorder: Any = None) -> float:
    """TTC (s) of the controlled vehicle of a live highway-env to the vehicle ahead in its lane.

    With the rollout's `recorder` (a `motionlm.sim.recorder.SceneRecorder` that has logged the
    current frame) the lead, gap and closing speed are `motionlm.lanes`' on the recorded frame
    and its map: the definition the model and the metrics use. Without one (a bare env), the
    lead is highway-env's own lane neighbour (the road knows its lanes); the bumper gap
    (along the lane) and the TTC are `motionlm.geometry`'s, with both speeds along the lane.
    One rule of the gate's own: a lane neighbour whose rear overlaps the ego's front (gap <= 0)
    counts as touching, 0 s, even while it pulls away, so the expert takes over."""
    if recorder is not None:
        sc = recorder.recent_scene(0)
        t = sc.tracks.num_steps - 1
        lead = lanes.scene_lead(sc, sc.ego, np.array([t]))
        if not lead["present"][t]:
            return float("inf")
        if lead["gap"][t] <= 0:
            return 0.0
        return float(lead["ttc"][t])
    u = env.unwrapped
    ego = u.vehicle
    front, _ = u.road.neighbour_vehicles(ego, ego.lane_index)
    if front is None:
        return float("inf")
    gap = geometry.bumper_gap(
        ego.lane_distance_to(front),
        float(getattr(ego, "LENGTH", 5.0)),
        float(getattr(front, "LENGTH", 5.0)),
    )
    if gap <= 0:
        return 0.0
    return float(geometry.time_to_collision(gap, float(ego.speed) - float(front.speed)))


class InterventionGate:
    """Stateful HG-DAgger gate with hysteresis; see the module docstring.

    `update` is called every simulation step; `discrepancy=None` keeps the last known value
    (it is only measured at replan steps, where the expert continuation exists).
    """

    def __init__(self, cfg: GateConfig, dt: float) -> None:
        self.cfg = cfg
        self.dt = float(dt)
        self.reset()

    def reset(self) -> None:
        self.steps = 0
        self.active = False
        self.reason = ""
        self._clear_steps = 0
        self._disc = 0.0
        self._ttc = float("inf")

    @property
    def enabled(self) -> bool:
        return bool(self.cfg.kinds)

    def _fire_reason(self) -> str:
        c = self.cfg
        if "ttc" in c.kinds and self._ttc < c.ttc_threshold:
            return "ttc"
        if "discrepancy" in c.kinds and self._disc > c.discrepancy_threshold:
            return "discrepancy"
        return ""

    def _is_clear(self) -> bool:
        c = self.cfg
        ok = True
        if "ttc" in c.kinds:
            ok &= self._ttc > c.ttc_threshold + c.ttc_margin
        if "discrepancy" in c.kinds:
            ok &= self._disc < c.discrepancy_threshold * c.discrepancy_release
        return ok

    def update(
        self, ttc: float | None = None, discrepancy: float | None = None
    ) -> tuple[bool, str]:
        """Feed this step's signals. Returns (expert drives now, reason if it fired this step)."""
        if ttc is not None:
            self._ttc = float(ttc)
        if discrepancy is not None:
            self._disc = float(discrepancy)
        self.steps += 1
        if not self.enabled:
            return False, ""
        if not self.active:
            if (self.steps - 1) * self.dt < self.cfg.warmup_s - 1e-9:
                return False, ""
            reason = self._fire_reason()
            if reason:
                self.active, self.reason, self._clear_steps = True, reason, 0
                return True, reason
            return False, ""
        self._clear_steps = self._clear_steps + 1 if self._is_clear() else 0
        if self._clear_steps * self.dt >= self.cfg.release_s - 1e-9:
            self.active, self.reason, self._clear_steps = False, "", 0
        return self.active, ""
