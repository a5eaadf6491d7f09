"""Baseline policies for the log replay (`motionlm.sim.replay`), behind the plan interface.

    policy = load_policy("logged")   # or "idm", "constant-velocity"
    policy.reset(env, seed); acc, steer = policy.act(env)

- `LoggedPolicy` ("logged"): the replay expert's re-aligned logged continuation
  (`ReplayExpert.continuation`) as the plan, replanned every 0.5 s and tracked by the
  controller like a model's plan. Its collisions and off-road steps come only from replanning
  and tracking (the log itself scores none on the fixtures): the floor of what the plan
  interface costs on real scenes.
- `LaneIDMPolicy` ("idm"): follows the lane centre it is matched to (`motionlm.lanes`) and its
  straightest successors, at IDM speed (highway-env's parameters,
  `motionlm.sim.replay.idm_acceleration`) behind the lead `motionlm.lanes.scene_lead` finds
  (assumed to keep its speed over the plan) and, where traffic signals exist, in front of a
  stop point of its path that is red now (a standing lead). Desired speed: the lane's speed
  limit, IDM_DEFAULT_V0 where the map has none. Off every lane it drives straight on.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from motionlm.agent.controller import VehicleState
from motionlm.agent.policy import PlanFollower, PolicyError, make_expert
from motionlm.scene import MAP_KINDS

IDM_DEFAULT_V0 = 13.4  # m/s (30 mph, an urban limit) where the lane has no speed limit
PLAN_TOKENS = 16  # 8 s plans at the 0.5 s token rate
SUCCESSOR_POLYLINES = 12  # polylines a lane path follows at most


class LoggedPolicy(PlanFollower):
    """The logged ego continuation through the plan interface (module docstring)."""

    ego_label = "learner"

    def __init__(self, name: str = "logged", horizon_tokens: int = PLAN_TOKENS, **kw: Any):
        super().__init__(name, **kw)
        self.horizon_tokens = int(horizon_tokens)
        self._expert: Any = None

    def reset(self, env: Any, seed: int, recorder: Any = None) -> None:
        if getattr(env.unwrapped, "make_expert", None) is None:
            raise PolicyError(f"{self.name}: needs a log replay env (--env replay)")
        super().reset(env, seed, recorder)
        self._expert = make_expert(env)

    def make_plan(self, env: Any, state: VehicleState) -> dict[str, Any]:
        if self._expert is None:
            raise PolicyError(f"{self.name}: act() before reset()")
        k = round(self.token_dt / self.controller.dt)
        xy, _, _ = self._expert.continuation(env, self.horizon_tokens * k)
        return {"chosen": xy[k - 1 :: k]}


class LaneIDMPolicy(PlanFollower):
    """IDM speed along the lane graph (module docstring)."""

    ego_label = "learner"
    needs_history = True  # the recorder's recent scene gives the map, lead and signals

    def __init__(self, name: str = "idm", horizon_tokens: int = PLAN_TOKENS, **kw: Any):
        super().__init__(name, **kw)
        self.horizon_tokens = int(horizon_tokens)
        self._road: Any = None

    def reset(self, env: Any, seed: int, recorder: Any = None) -> None:
        super().reset(env, seed, recorder)
        self._road = None

    def _lanes(self, road: Any) -> dict[str, Any]:
        """Per lane-centre polyline: points, first / last direction (cached per map)."""
        if self._road is not None and self._road[0] is road:
            return self._road[1]
        rows = np.flatnonzero(road.kind == MAP_KINDS.index("centre"))
        pts = [road.points[i][road.valid[i]].astype(np.float64) for i in rows]
        keep = [j for j, p in enumerate(pts) if len(p) >= 2]
        rows, pts = rows[keep], [pts[j] for j in keep]

        def unit(v: np.ndarray) -> np.ndarray:
            return v / max(float(np.hypot(*v)), 1e-9)

        info = {
            "rows": rows,
            "pts": pts,
            "first": np.array([p[0] for p in pts]).reshape(-1, 2),
            "last": np.array([p[-1] for p in pts]).reshape(-1, 2),
            "u_first": np.array([unit(p[1] - p[0]) for p in pts]).reshape(-1, 2),
            "u_last": np.array([unit(p[-1] - p[-2]) for p in pts]).reshape(-1, 2),
        }
        self._road = (road, info)
        return info

    def _path(self, scene: Any, state: VehicleState) -> tuple[Any, list[int]] | None:
        """The lane path from the ego's lane (a Path2D) and its polylines, or None."""
        import torch

        from motionlm import lanes
        from motionlm.sim.replay import Path2D

        road = scene.road
        info = self._lanes(road)
        if len(info["rows"]) == 0:
            return None
        m = lanes.match_lanes(
            torch.tensor(state.xy, dtype=torch.float64)[None, None],
            torch.tensor([[state.heading]], dtype=torch.float64),
            torch.ones(1, 1, dtype=torch.bool),
            torch.from_numpy(road.points[info["rows"]].astype(np.float64))[None],
            torch.from_numpy(road.valid[info["rows"]])[None],
            torch.ones(1, len(info["rows"]), dtype=torch.bool),
        )
        if not bool(m.on_lane[0, 0]):
            return None
        j = int(m.poly[0, 0])
        chain = [j]
        pts = [info["pts"][j]]
        cos_turn = math.cos(lanes.SUCCESSOR_MAX_TURN)
        while len(chain) < SUCCESSOR_POLYLINES:
            near = (
                np.linalg.norm(info["first"] - info["last"][j], axis=1) < lanes.SUCCESSOR_TOLERANCE
            )
            turn = info["u_first"] @ info["u_last"][j]
            cand = np.flatnonzero(near & (turn > cos_turn))
            cand = cand[~np.isin(cand, chain)]
            if cand.size == 0:
                break
            j = int(cand[np.argmax(turn[cand])])  # the straightest successor (first of ties)
            chain.append(j)
            pts.append(info["pts"][j][1:])
        return Path2D(np.concatenate(pts)), [int(info["rows"][c]) for c in chain]

    def make_plan(self, env: Any, state: VehicleState) -> dict[str, Any]:
        from motionlm import lanes
        from motionlm.scene import SIGNAL_STATES
        from motionlm.sim.replay import idm_acceleration

        scene = self.recorder.recent_scene(0)
        t = scene.tracks.num_steps - 1
        dt = self.controller.dt
        k = round(self.token_dt / dt)
        n = self.horizon_tokens * k
        found = self._path(scene, state)
        v = max(float(state.speed), 0.0)
        if found is None:  # off every lane: straight on at the current speed
            d = np.array([math.cos(state.heading), math.sin(state.heading)])
            s = np.arange(1, self.horizon_tokens + 1) * self.token_dt * v
            return {"chosen": state.xy + s[:, None] * d, "on_lane": False}
        path, polys = found
        s0, _ = path.project(state.xy)
        limit = float(scene.road.speed_limit[polys[0]])
        v0 = limit if limit > 0 else IDM_DEFAULT_V0
        lead = lanes.scene_lead(scene, scene.ego, np.array([t]))
        gap = float(lead["gap"][t]) if bool(lead["present"][t]) else math.inf
        v_lead = v - float(lead["closing"][t]) if math.isfinite(gap) else 0.0
        stop_gap = self._red_stop(scene, path, polys, s0, t, SIGNAL_STATES)
        s, out = s0, []
        for _ in range(n):
            a = idm_acceleration(v, v0, gap, v - v_lead)
            if math.isfinite(stop_gap):
                a = min(a, idm_acceleration(v, v0, stop_gap, v))
            v1 = max(v + a * dt, 0.0)
            ds = 0.5 * (v + v1) * dt
            s += ds
            gap += v_lead * dt - ds
            stop_gap -= ds
            v = v1
            out.append(s)
        xy, _ = path.at(np.array(out)[k - 1 :: k])
        return {"chosen": xy, "on_lane": True, "lead_gap": float(lead["gap"][t])}

    def _red_stop(self, scene, path, polys, s0: float, t: int, states) -> float:
        """Bumper gap (m) to the nearest stop point on the path that is red now (inf: none)."""
        sig = scene.signals
        if sig is None or sig.num_signals == 0:
            return math.inf
        stop = {states.index("arrow_stop"), states.index("stop")}
        fids = scene.road.feature_id[polys]
        best = math.inf
        half = 0.5 * float(scene.tracks.length[scene.ego])
        for q in np.flatnonzero(np.isin(sig.lane_id, fids)):
            if int(sig.state[q, t]) not in stop:
                continue
            s_q, lat = path.project(sig.stop_xy[q].astype(np.float64))
            if abs(lat) < 3.0 and s_q > s0:  # my centre has not crossed it yet
                best = min(best, max(s_q - s0 - half, 0.1))
        return best
