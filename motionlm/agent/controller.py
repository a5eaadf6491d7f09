"""Track a planned trajectory with the exact inverse of highway-env's kinematic bicycle.

highway-env's `Vehicle.step(dt)` (highway_env/vehicle/kinematics.py) integrates, per frame:

    beta     = atan(tan(delta) / 2)                      # slip angle at the centre
    position += v * [cos(h + beta), sin(h + beta)] * dt  # uses the speed *before* the update
    heading  += v * sin(beta) / (L / 2) * dt
    speed    += a * dt

So the direction of motion over the next frame is chosen *now* by the steering (through beta),
while the acceleration only changes the distance covered one frame later. The controller
inverts both:

- steering: the direction of motion is set to the plan's own chord direction for the next
  frame (exact feed-forward: on the plan it lands on the plan), corrected by the lateral
  error, which decays with the time constant `lookahead_s` (0.4 s: a deadbeat correction
  makes the heading oscillate, a long one drifts on curves);
- acceleration: the speed of the next frame is chosen so the frame after lands on the plan
  along the track (exact inverse of `speed += a dt`), with along-track errors corrected over
  `speed_time_constant_s`.

Plans come at the token rate (0.5 s apart) in the world frame; `interpolate_plan` resamples
them to the 10 Hz simulation rate with a cubic Hermite spline that starts at the vehicle's
current position and velocity (so the speed implied by the plan is continuous).

    cfg = ControllerConfig()
    dense = interpolate_plan(plan_xy, start_xy, start_velocity, token_dt=0.5, dt=cfg.dt)
    acc, steer = track(state, dense, step=i, cfg=cfg)       # i frames since the replan
    env.step(to_env_action(acc, steer))

Only numpy here (no highway-env import): the same functions drive the exported runtime.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

INTERPOLATIONS: tuple[str, ...] = ("hermite", "c2")  # interpolate_plan's methods
START_VELOCITIES: tuple[str, ...] = ("speed", "discrete")  # ControllerConfig.start_velocity
LONGITUDINALS: tuple[str, ...] = ("track", "profile")  # ControllerConfig.longitudinal
PROFILE_BRAKE_HORIZON_S = 1.0  # s: a plan braking this soon is not averaged (acceleration_profile)
ACC_RANGE: tuple[float, float] = (-6.0, 6.0)  # m/s^2, as motionlm.sim.make_env sets it
STEER_RANGE: tuple[float, float] = (-math.pi / 3, math.pi / 3)  # rad, as make_env sets it


@dataclass(frozen=True)
class ControllerConfig:
    """Tracking parameters. Defaults match highway-env's cars and motionlm.sim.make_env."""

    dt: float = 0.1  # seconds per simulation frame (make_env runs 10 Hz)
    vehicle_length: float = 5.0  # metres: highway-env Vehicle.LENGTH (the bicycle's wheelbase)
    lookahead_s: float = 0.4  # lateral error time constant (0.3-0.5 s avoids oscillation)
    speed_time_constant_s: float = 0.3  # along-track error time constant
    acc_range: tuple[float, float] = ACC_RANGE
    steer_range: tuple[float, float] = STEER_RANGE
    min_plan_speed: float = 0.3  # m/s: below it the plan is "stop" and steering is held at 0
    # Jerk limit (None: off, the deadbeat tracker): the acceleration command moves at most
    # max_jerk * dt from the previous frame's command (`limit_jerk`), so a replan's new
    # start acceleration is reached over several frames instead of one. Braking is never
    # delayed where it is needed: a command at or below jerk_bypass_acc (m/s^2) is passed at
    # once whatever the previous one (0.0: any increase of braking passes).
    max_jerk: float | None = None  # m/s^3
    # How plans are resampled to dt (`interpolate_plan` method): "hermite" or "c2".
    interpolation: str = "hermite"
    # The spline's start velocity at a replan: "speed" (the vehicle's speed along its
    # heading) or "discrete" (speed - a_prev * dt / 2, a_prev the last acceleration command).
    # The bicycle moves a frame at the speed *before* the update, so its positions follow the
    # speeds of the frame midpoints; "discrete" makes the new spline's first frame cover
    # speed * dt, as the vehicle will, instead of leaving an a_prev dt^2 / 2 along-track
    # error the tracker corrects at once (with "c2": a smooth plan's own jerk, not a saw).
    start_velocity: str = "speed"
    jerk_bypass_acc: float = -3.0  # m/s^2
    # Longitudinal control: "track" (the deadbeat position tracker above) or "profile": at a
    # replan, fit the plan's acceleration over its first `profile_horizon_s` and approach it
    # from the current command with time constant `profile_time_constant_s`
    # (`acceleration_profile`), open loop until the next replan. The acceleration is then
    # continuous across replans, a sampled plan's noise is averaged over the horizon, and a
    # position error is forgotten at the next replan instead of corrected within one frame.
    # A plan braking at or below jerk_bypass_acc within its first second is followed at once.
    # Steering follows the path from the vehicle's nearest point (not the plan's clock).
    longitudinal: str = "track"
    profile_horizon_s: float = 2.0  # seconds of the plan the acceleration is fitted on
    profile_time_constant_s: float = 0.5  # seconds to approach a new plan's acceleration

    def __post_init__(self) -> None:
        if self.dt <= 0 or self.vehicle_length <= 0:
            raise ValueError("ControllerConfig: dt and vehicle_length must be positive")
        if self.lookahead_s < self.dt or self.speed_time_constant_s < self.dt:
            raise ValueError(
                f"ControllerConfig: lookahead_s={self.lookahead_s} and speed_time_constant_s="
                f"{self.speed_time_constant_s} must be >= dt={self.dt}"
            )
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(
                f"ControllerConfig: interpolation={self.interpolation!r}, expected one of "
                f"{INTERPOLATIONS}"
            )
        if self.start_velocity not in START_VELOCITIES:
            raise ValueError(
                f"ControllerConfig: start_velocity={self.start_velocity!r}, expected one of "
                f"{START_VELOCITIES}"
            )
        if self.longitudinal not in LONGITUDINALS:
            raise ValueError(
                f"ControllerConfig: longitudinal={self.longitudinal!r}, expected one of "
                f"{LONGITUDINALS}"
            )
        if not self.profile_horizon_s >= 2 * self.dt or not self.profile_time_constant_s > 0:
            raise ValueError(
                f"ControllerConfig: profile_horizon_s={self.profile_horizon_s} must be >= 2 dt "
                f"and profile_time_constant_s={self.profile_time_constant_s} > 0"
            )
        if self.max_jerk is not None and not self.max_jerk > 0:
            raise ValueError(f"ControllerConfig: max_jerk={self.max_jerk} must be > 0 or None")
        if not self.jerk_bypass_acc <= 0:
            raise ValueError(
                f"ControllerConfig: jerk_bypass_acc={self.jerk_bypass_acc} must be <= 0 (a "
                "braking command)"
            )


@dataclass(frozen=True)
class VehicleState:
    """A bicycle state in the world frame."""

    xy: np.ndarray  # (2,) float64, metres
    heading: float  # radians
    speed: float  # m/s

    @classmethod
    def of(cls, vehicle: Any) -> VehicleState:
        """A copy of a highway-env vehicle's state (anything with position, heading, speed)."""
        return cls(
            np.array(vehicle.position, np.float64), float(vehicle.heading), float(vehicle.speed)
        )

    def to_dict(self) -> dict[str, float]:
        """{"x", "y", "heading", "speed"} as floats, for JSON records."""
        return {
            "x": float(self.xy[0]),
            "y": float(self.xy[1]),
            "heading": float(self.heading),
            "speed": float(self.speed),
        }


def ego_state(env: Any) -> VehicleState:
    """The state of a live highway-env's controlled vehicle (`env.unwrapped.vehicle`)."""
    return VehicleState.of(env.unwrapped.vehicle)


def bicycle_step(
    state: VehicleState, acc: float, steer: float, dt: float = 0.1, length: float = 5.0
) -> VehicleState:
    """One frame of highway-env's `Vehicle.step` (without clipping or crashes)."""
    beta = math.atan(0.5 * math.tan(steer))
    h = state.heading
    xy = np.asarray(state.xy, np.float64) + state.speed * dt * np.array(
        [math.cos(h + beta), math.sin(h + beta)]
    )
    heading = h + state.speed * math.sin(beta) / (length / 2) * dt
    return VehicleState(xy=xy, heading=heading, speed=state.speed + acc * dt)


def interpolate_plan(
    plan_xy: np.ndarray,
    start_xy: np.ndarray,
    start_velocity: np.ndarray | None = None,
    token_dt: float = 0.5,
    dt: float = 0.1,
    method: str = "hermite",
) -> np.ndarray:
    """Resample a plan to the simulation rate with a cubic Hermite (Catmull-Rom) spline.

    plan_xy: (T, 2) waypoints at times token_dt * (1..T) after the start, world frame.
    start_xy: (2,) the position at time 0; start_velocity: (2,) the velocity there (m/s),
    used as the spline's first tangent (None: a finite difference).
    Returns (T * k + 1, 2) positions at times 0, dt, 2 dt, ... with k = token_dt / dt.

    method: "hermite" (Catmull-Rom tangents: central differences, local, C1) or "c2" (the
    cubic spline with continuous acceleration: tangents solved from all waypoints, the start
    clamped to start_velocity, a natural end). Catmull-Rom's tangents are off by jerk *
    token_dt^2 / 6, so on a plan whose acceleration changes the acceleration inside the
    first segment, the only one a 0.5 s replan follows, saws by about jerk * token_dt and
    jumps at every replan; the C2 spline follows a smooth plan's acceleration.
    """
    if method not in INTERPOLATIONS:
        raise ValueError(f"interpolate_plan: method={method!r}, expected one of {INTERPOLATIONS}")
    plan_xy = np.asarray(plan_xy, np.float64)
    if plan_xy.ndim != 2 or plan_xy.shape[1] != 2 or len(plan_xy) < 1:
        raise ValueError(f"interpolate_plan: plan_xy must be (T, 2), got {plan_xy.shape}")
    k = round(token_dt / dt)
    if k < 1 or abs(k * dt - token_dt) > 1e-6:
        raise ValueError(f"interpolate_plan: token_dt={token_dt} must be a multiple of dt={dt}")
    pts = np.concatenate([np.asarray(start_xy, np.float64)[None], plan_xy])  # (T+1, 2)
    # Tangents in metres per token step: central differences, one-sided at the ends.
    tan = np.empty_like(pts)
    if len(pts) > 2:
        tan[1:-1] = 0.5 * (pts[2:] - pts[:-2])
    tan[-1] = pts[-1] - pts[-2]
    tan[0] = (
        np.asarray(start_velocity, np.float64) * token_dt
        if start_velocity is not None
        else pts[1] - pts[0]
    )
    if method == "c2" and len(pts) > 2:
        tan = _c2_tangents(pts, tan[0])
    s = np.arange(1, k + 1) / k  # (k,) fractions of a segment, the segment end included
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    p0, p1, m0, m1 = pts[:-1, None], pts[1:, None], tan[:-1, None], tan[1:, None]  # (T, 1, 2)
    seg = h00[:, None] * p0 + h10[:, None] * m0 + h01[:, None] * p1 + h11[:, None] * m1
    return np.concatenate([pts[:1], seg.reshape(-1, 2)])  # (T * k + 1, 2)


def _c2_tangents(pts: np.ndarray, m0: np.ndarray) -> np.ndarray:
    """(N, 2) tangents (per knot step) of the C2 cubic spline through uniform knots `pts`
    (N, 2) with the first tangent m0 and zero second derivative at the last knot."""
    n = len(pts) - 1
    a = np.zeros((n, n))
    b = np.zeros((n, 2))
    for r, i in enumerate(range(1, n + 1)):  # unknown tangents m_1 .. m_n
        if i < n:  # continuous second derivative at knot i
            a[r, r] = 4.0
            if r > 0:
                a[r, r - 1] = 1.0
            a[r, r + 1] = 1.0
            b[r] = 3.0 * (pts[i + 1] - pts[i - 1]) - (m0 if i == 1 else 0.0)
        else:  # natural end: m_{n-1} + 2 m_n = 3 (p_n - p_{n-1})
            a[r, r] = 2.0
            if r > 0:
                a[r, r - 1] = 1.0
            b[r] = 3.0 * (pts[n] - pts[n - 1]) - (m0 if n == 1 else 0.0)
    return np.concatenate([np.asarray(m0, np.float64)[None], np.linalg.solve(a, b)])


def start_velocity(
    state: VehicleState, prev_acc: float | None, cfg: ControllerConfig
) -> np.ndarray:
    """(2,) the velocity a replan's spline starts with (cfg.start_velocity): the speed along
    the heading, less prev_acc * dt / 2 with "discrete" and a previous command."""
    v = float(state.speed)
    if cfg.start_velocity == "discrete" and prev_acc is not None:
        v -= float(prev_acc) * cfg.dt / 2
    return v * np.array([math.cos(state.heading), math.sin(state.heading)])


def acceleration_profile(
    dense_plan: np.ndarray,
    speed: float,
    prev_acc: float | None,
    cfg: ControllerConfig,
) -> np.ndarray:
    """(S - 1,) acceleration commands for frames 0, 1, ... of `dense_plan` (S, 2), the plan
    resampled to dt with index 0 at the vehicle (`interpolate_plan`), for "profile" control.

    The plan's target acceleration a_p is the least-squares fit of its distance travelled
    (arc length along the dense path) over the first cfg.profile_horizon_s by
    s(t) = v t + a_p t^2 / 2, v = `speed`: one number from every frame of the horizon, so a
    sampled plan's waypoint noise averages out, and a plan faster or slower than the vehicle
    asks for the acceleration that makes up the difference. The commands approach it from the
    acceleration the vehicle is under, a(t) = a_p + (prev_acc - a_p) exp(-t / tau) with tau =
    cfg.profile_time_constant_s, at the end of each frame t = (f + 1) dt (prev_acc None: a_p
    at once). The acceleration is continuous across replans: the jerk at a replan is
    (a_p - prev_acc) / tau, not a step of the tracker's one-frame correction. A plan whose
    first second alone fits a brake at or below cfg.jerk_bypass_acc is a brake the profile
    passes at once: the commands are then the harder of the two fits from the first frame.
    Clipped to cfg.acc_range.
    """
    q_plan = np.asarray(dense_plan, np.float64)
    if q_plan.ndim != 2 or q_plan.shape[1] != 2 or len(q_plan) < 3:
        raise ValueError(
            f"acceleration_profile: dense_plan must be (S >= 3, 2), got {q_plan.shape}"
        )
    dt = cfg.dt
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q_plan, axis=0), axis=-1))])
    n = min(len(dist) - 1, max(round(cfg.profile_horizon_s / dt), 2))
    t = dt * np.arange(1, n + 1)  # (n,) the fitted frames
    x, r = t**2 / 2, dist[1 : n + 1] - float(speed) * t
    a_p = float(x @ r / (x @ x))
    m = min(n, max(round(PROFILE_BRAKE_HORIZON_S / dt), 2))  # the plan's first second alone
    a_brake = float(x[:m] @ r[:m] / (x[:m] @ x[:m]))
    tf = dt * np.arange(1, len(q_plan))  # (S - 1,) the end of each frame
    if a_brake <= cfg.jerk_bypass_acc:  # the plan brakes hard now: at once, no averaging
        return np.full(len(tf), max(min(a_brake, a_p), cfg.acc_range[0]))
    a0 = a_p if prev_acc is None else float(prev_acc)
    acc = a_p + (a0 - a_p) * np.exp(-tf / cfg.profile_time_constant_s)
    return np.clip(acc, cfg.acc_range[0], cfg.acc_range[1])


def limit_jerk(acc: float, prev_acc: float | None, cfg: ControllerConfig) -> float:
    """The acceleration command `acc` rate-limited to |acc - prev_acc| <= cfg.max_jerk * dt.

    Unchanged when the limit is off (cfg.max_jerk None) or there is no previous command
    (prev_acc None: the first frame, or after a stretch the policy did not drive). Braking
    harder than the previous command is passed at once when `acc` <= cfg.jerk_bypass_acc:
    the limit smooths plan switches but never holds back a brake the plan needs.
    """
    if cfg.max_jerk is None or prev_acc is None:
        return float(acc)
    step = cfg.max_jerk * cfg.dt
    if acc > prev_acc + step:
        return float(prev_acc + step)
    if acc < prev_acc - step and acc > cfg.jerk_bypass_acc:
        return float(prev_acc - step)
    return float(acc)


def track(
    state: VehicleState,
    dense_plan: np.ndarray,
    step: int,
    cfg: ControllerConfig | None = None,
    prev_acc: float | None = None,
    acc_target: float | None = None,
) -> tuple[float, float]:
    """(acceleration m/s^2, steering rad) that keep the vehicle on `dense_plan`.

    dense_plan: (S, 2) positions at the simulation rate, index 0 = the replan time (from
    `interpolate_plan`); step: frames elapsed since the replan (the vehicle should now be
    near dense_plan[step]). Past the plan's end the last segment is extrapolated.
    Outputs are clipped to cfg.acc_range / cfg.steer_range. prev_acc: the previous frame's
    acceleration command, read only with cfg.max_jerk set (`limit_jerk`).
    acc_target: with cfg.longitudinal "profile", this frame's profile command
    (`acceleration_profile`), which is then the acceleration command; steering then follows
    the path from the plan point nearest the vehicle.
    """
    cfg = cfg or ControllerConfig()
    q = np.asarray(dense_plan, np.float64)
    if q.ndim != 2 or q.shape[1] != 2 or len(q) < 2:
        raise ValueError(f"track: dense_plan must be (S >= 2, 2), got {q.shape}")
    # Extrapolate linearly past the end so late steps still have targets.
    i = int(step)
    need = i + 3 - len(q)
    if need > 0:
        q = np.concatenate([q, q[-1] + (q[-1] - q[-2]) * np.arange(1, need + 1)[:, None]])
    dt = cfg.dt
    p, h, v = np.asarray(state.xy, np.float64), float(state.heading), float(state.speed)

    profile_acc = acc_target if cfg.longitudinal == "profile" else None
    # Steering follows the plan from frame il: the plan's clock (il = i), or with a profile,
    # which lets the vehicle run ahead of or behind that clock, the dense point nearest it.
    il = (
        int(np.argmin(np.sum((q[: len(q) - 2] - p) ** 2, axis=-1)))
        if profile_acc is not None
        else i
    )
    chord = q[il + 1] - q[il]  # plan displacement over the next frame
    n1 = float(np.hypot(*chord))
    beta_max = math.atan(0.5 * math.tan(cfg.steer_range[1]))
    if n1 < cfg.min_plan_speed * dt or v <= 0:
        beta = 0.0
        u = np.array([math.cos(h), math.sin(h)])
    else:
        u = chord / n1
        e = p - q[il]
        e_perp = e - (e @ u) * u
        d = chord - (dt / cfg.lookahead_s) * e_perp
        beta = _wrap(math.atan2(d[1], d[0]) - h)
        beta = min(max(beta, -beta_max), beta_max)
    steer = math.atan(2.0 * math.tan(beta))

    if profile_acc is not None:  # the profile's command, never reversing
        acc = max(float(profile_acc), -max(v, 0.0) / dt)  # (highway-env's cars can reverse)
    else:
        # Where the vehicle will be after this frame (speed is fixed for it), then the speed
        # that reaches the plan one frame later along the track.
        p1 = p + v * dt * np.array([math.cos(h + beta), math.sin(h + beta)])
        chord2 = q[i + 2] - q[i + 1]  # the plan's displacement over the frame after this one
        n2 = float(np.hypot(*chord2))
        u2 = chord2 / n2 if n2 > 1e-9 else u
        along_err = float((p1 - q[i + 1]) @ u2)  # > 0: ahead of the plan
        v1 = max(n2 / dt - along_err / cfg.speed_time_constant_s, 0.0)  # plans never reverse
        acc = (v1 - v) / dt
    acc = min(max(acc, cfg.acc_range[0]), cfg.acc_range[1])
    acc = limit_jerk(acc, prev_acc, cfg)
    steer = min(max(steer, cfg.steer_range[0]), cfg.steer_range[1])
    return float(acc), float(steer)


def to_env_action(
    acc: float,
    steer: float,
    acc_range: tuple[float, float] = ACC_RANGE,
    steer_range: tuple[float, float] = STEER_RANGE,
) -> np.ndarray:
    """(2,) float32 action in [-1, 1] for highway-env's ContinuousAction (inverse of its lmap)."""
    a = 2.0 * (acc - acc_range[0]) / (acc_range[1] - acc_range[0]) - 1.0
    s = 2.0 * (steer - steer_range[0]) / (steer_range[1] - steer_range[0]) - 1.0
    return np.clip(np.array([a, s], np.float32), -1.0, 1.0)


def from_env_action(
    action: np.ndarray,
    acc_range: tuple[float, float] = ACC_RANGE,
    steer_range: tuple[float, float] = STEER_RANGE,
) -> np.ndarray:
    """(2,) [acc m/s^2, steer rad] from a normalised ContinuousAction (highway-env's lmap)."""
    a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
    return np.array(
        [
            acc_range[0] + (a[0] + 1.0) * (acc_range[1] - acc_range[0]) / 2.0,
            steer_range[0] + (a[1] + 1.0) * (steer_range[1] - steer_range[0]) / 2.0,
        ]
    )


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
