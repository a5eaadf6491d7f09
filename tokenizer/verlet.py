"""Verlet-wrapped delta tokenizer (MotionLM), the default kind "verlet".

Each token step (token_dt) an agent moves by a delta (dx, dy) in its own t0 frame. Deltas live
on a uniform per-axis grid of `delta_bins` centres over [delta_min, delta_max] (bin width w).
A token does not name the delta itself but its *change* from the previous quantised delta:
`verlet_bins` changes along x (-h..h bins, h = (verlet_bins - 1) / 2) and `verlet_bins_lateral`
along y (default: as many as x), so the vocabulary is their product and the centre token (h, h)
repeats the last delta (constant velocity).

    tok = VerletTokenizer(VerletConfig())               # or VerletConfig.preset("motionlm")
    enc = tok.encode(future_xy, future_valid, start)    # (..., T) tokens
    xy, heading = tok.decode(enc.tokens, start, enc.valid)

Greedy targets from the decoded state: per axis the wanted delta is (target - decoded
position), rounded to the grid, so with no clipping every decoded waypoint is within w / 2 of
its target on each axis at every horizon (the error does not grow). The first previous delta
is start.prev_xy -> start.xy, quantised the same way.

Clipping (never wrapping): a wanted change beyond +-h bins is clipped to the nearest token, and a
wanted delta outside [delta_min, delta_max] is clipped to the grid; both set `clipped`.

Heading of decoded waypoints: the direction of the step in the common frame; held when the step
is shorter than `heading_min_step` (stopped or crawling agents), starting from start.heading.
A reversing agent therefore decodes facing backwards (rare on highways).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import torch

from motionlm.config import from_dict, to_dict
from motionlm.tokenizer.base import (
    MotionTokenizer,
    StartState,
    TokenizerError,
    TokenizerMismatchError,
    TokState,
    rotate,
    rotate_back,
    wrap_angle,
)

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class VerletConfig:
    """Verlet tokenizer settings (saved with every checkpoint).

    Defaults, chosen for highway-env data:
    - token_dt 0.5 s: MotionLM's 2 Hz, 16 tokens = 8 s.
    - delta range +-22 m per axis: highway-env caps speed at 40 m/s (20 m per step); symmetric
      and as wide laterally because in the t0 frame a turning agent (roundabout) moves sideways
      and even backwards.
    - delta_bins 221 -> w = 0.2 m (zero is a grid point): the reconstruction bound is w / 2 =
      0.1 m per axis, 0.141 m Euclidean, under the 0.15 m goal at every horizon.
    - verlet_bins 19 along x: highway-env clips accelerations to +-6 m/s^2, a change of
      a * token_dt^2 = 1.5 m per step; greedy re-quantisation adds up to w (two residuals of
      w / 2), so the change range must reach 1.5 + 0.2 = 1.7 m = 8.5 bins -> h = 9.
    - verlet_bins_lateral 31 along y (19 x 31 = 589 tokens): highway-env's lane changes are
      sharp; on 20 collected highway scenes the lateral second difference per 0.5 s step is
      <= 1.78 m for 99 % of steps and <= 2.72 m for 99.9 % (max 4.0 m), so +-3.0 m (h = 15)
      covers 99.9 % with the w of re-quantisation slack. 19 x 19 clipped 1 % of the steps.
    MotionLM's own numbers (arbitrary-size scenes in WOMD): `VerletConfig.preset("motionlm")`:
    [-18, 18] m with 128 bins (w = 0.283 m; here bins are grid centres including both ends)
    and 13 Verlet bins (169 tokens).
    """

    token_dt: float = 0.5  # seconds per token
    delta_min: float = -22.0  # metres, lowest grid centre per axis (agent t0 frame)
    delta_max: float = 22.0  # metres, highest grid centre per axis
    delta_bins: int = 221  # grid centres per axis (w = (max - min) / (bins - 1))
    verlet_bins: int = 19  # change bins along x (odd: centre = repeat last delta)
    verlet_bins_lateral: int | None = 31  # change bins along y (None: = verlet_bins)
    heading_min_step: float = 0.5  # metres: shorter steps hold the decoded heading

    def __post_init__(self) -> None:
        if not self.delta_min < self.delta_max:
            raise TokenizerError(
                f"VerletConfig: delta_min={self.delta_min} must be < delta_max={self.delta_max}"
            )
        if self.delta_bins < 2:
            raise TokenizerError(f"VerletConfig: delta_bins={self.delta_bins} must be >= 2")
        for name in ("verlet_bins", "verlet_bins_lateral"):
            n = getattr(self, name)
            if n is not None and (n < 3 or n % 2 == 0):
                raise TokenizerError(f"VerletConfig: {name}={n} must be odd and >= 3")
        if not self.token_dt > 0:
            raise TokenizerError(f"VerletConfig: token_dt={self.token_dt} must be > 0")

    @property
    def bin_width(self) -> float:
        return (self.delta_max - self.delta_min) / (self.delta_bins - 1)

    @classmethod
    def preset(cls, name: str) -> VerletConfig:
        """'default' (highway, w = 0.2 m, 361 tokens) or 'motionlm' (the paper: 169 tokens)."""
        presets = {
            "default": cls(),
            "motionlm": cls(
                delta_min=-18.0,
                delta_max=18.0,
                delta_bins=128,
                verlet_bins=13,
                verlet_bins_lateral=None,
            ),
        }
        if name not in presets:
            raise TokenizerError(f"unknown Verlet preset {name!r}; known: {sorted(presets)}")
        return presets[name]


class VerletTokenizer(MotionTokenizer):
    """MotionLM's Verlet-wrapped delta tokenizer. See the module docstring."""

    kind = "verlet"

    def __init__(self, cfg: VerletConfig | None = None) -> None:
        self.cfg = cfg or VerletConfig()
        c = self.cfg
        self.bins = (c.verlet_bins, c.verlet_bins_lateral or c.verlet_bins)  # per axis
        self.half_xy = torch.tensor([(n - 1) // 2 for n in self.bins])  # (2,) h per axis
        self.half = (c.verlet_bins - 1) // 2  # h along x
        self.w = c.bin_width
        self._centres = c.delta_min + self.w * torch.arange(c.delta_bins, dtype=torch.float64)
        hx, hy = (int(h) for h in self.half_xy)
        chx, chy = torch.arange(-hx, hx + 1), torch.arange(-hy, hy + 1)
        # (V, 2) integer change per axis of every token: token = (cx + hx) * bins_y + (cy + hy).
        self._changes = torch.stack(torch.meshgrid(chx, chy, indexing="ij"), -1).reshape(-1, 2)

    # ---- metadata -------------------------------------------------------------------------
    @property
    def vocab_size(self) -> int:
        return self.bins[0] * self.bins[1]

    @property
    def token_dt(self) -> float:
        return self.cfg.token_dt

    @property
    def changes(self) -> torch.Tensor:
        """(V, 2) int64: each token's change of the quantised delta in grid bins (x, y) of the
        agent's t0 frame; (0, 0) is `centre_token`."""
        return self._changes.clone()

    @property
    def centre_token(self) -> int:
        """The token that repeats the last delta."""
        return int(self.half_xy[0]) * self.bins[1] + int(self.half_xy[1])

    def config_dict(self) -> dict[str, Any]:
        return to_dict(self.cfg)

    def tensors(self) -> dict[str, torch.Tensor]:
        """{'delta_centres': (delta_bins,) float32}: the per-axis grid, for tokenizer.safetensors."""
        return {"delta_centres": self._centres.to(torch.float32)}

    @classmethod
    def from_dict(
        cls, cfg: dict[str, Any], tensors: dict[str, torch.Tensor] | None = None
    ) -> VerletTokenizer:
        tok = cls(from_dict(VerletConfig, cfg))
        if tensors is not None and "delta_centres" in tensors:
            got = tensors["delta_centres"].to(torch.float64)
            want = tok._centres
            if got.shape != want.shape or not torch.allclose(got, want, atol=1e-5):
                raise TokenizerMismatchError(
                    "verlet tokenizer: tensor 'delta_centres' does not match the config grid "
                    f"({tuple(got.shape)} vs {tuple(want.shape)} centres)"
                )
        return tok

    # ---- quantisation helpers ---------------------------------------------------------------
    def _grid(self, idx: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        return (self.cfg.delta_min + self.w * idx.to(torch.float64)).to(dtype)

    def _index(self, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest grid index per axis (clamped) and whether clamping was needed."""
        j = torch.round((d.to(torch.float64) - self.cfg.delta_min) / self.w).to(torch.int64)
        out = (j < 0) | (j > self.cfg.delta_bins - 1)
        return j.clamp(0, self.cfg.delta_bins - 1), out

    def _heading(self, delta_local: torch.Tensor, prev_local_heading: torch.Tensor) -> torch.Tensor:
        moving = torch.linalg.vector_norm(delta_local, dim=-1) >= self.cfg.heading_min_step
        h = torch.atan2(delta_local[..., 1], delta_local[..., 0])
        return torch.where(moving, h, prev_local_heading)

    # ---- single-step API ------------------------------------------------------------------
    def init_state(self, start: StartState) -> TokState:
        start.check()
        c, s = torch.cos(start.heading), torch.sin(start.heading)
        d0 = rotate_back(start.xy - start.prev_xy, c, s)  # (..., 2) agent t0 frame
        idx, out = self._index(d0)
        if bool(out.any()):
            logger.debug("verlet: %d initial deltas outside the grid, clipped", int(out.sum()))
        return TokState(
            xy=start.xy,
            heading=wrap_angle(start.heading),
            delta=self._grid(idx, start.xy.dtype),
            local_xy=torch.zeros_like(start.xy),
            local_heading=torch.zeros_like(start.heading),
            delta_idx=idx,
            origin_xy=start.xy,
            origin_cos=c,
            origin_sin=s,
        )

    def _apply(self, state: TokState, token: torch.Tensor) -> TokState:
        change = self._changes.to(token.device)[token]  # (..., 2)
        idx = (state.delta_idx + change).clamp(0, self.cfg.delta_bins - 1)
        delta = self._grid(idx, state.xy.dtype)
        local = state.local_xy + delta
        lh = self._heading(delta, state.local_heading)
        h0 = torch.atan2(state.origin_sin, state.origin_cos)
        return TokState(
            xy=state.origin_xy + rotate(local, state.origin_cos, state.origin_sin),
            heading=wrap_angle(h0 + lh),
            delta=delta,
            local_xy=local,
            local_heading=lh,
            delta_idx=idx,
            origin_xy=state.origin_xy,
            origin_cos=state.origin_cos,
            origin_sin=state.origin_sin,
        )

    def _best(
        self, state: TokState, target_xy: torch.Tensor, target_heading: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        # Per-axis nearest: the grid is separable, so this is the nearest of all V waypoints.
        want = rotate_back(target_xy - state.origin_xy, state.origin_cos, state.origin_sin)
        j, out_of_range = self._index(want - state.local_xy)
        change = j - state.delta_idx
        h = self.half_xy.to(change.device)
        too_far = (change.abs() > h).any(-1)
        change = torch.minimum(torch.maximum(change, -h), h) + h
        token = change[..., 0] * self.bins[1] + change[..., 1]
        return token, out_of_range.any(-1) | too_far

    def candidates_xy(self, state: TokState) -> torch.Tensor:
        ch = self._changes.to(state.delta_idx.device)  # (V, 2)
        idx = (state.delta_idx[..., None, :] + ch).clamp(0, self.cfg.delta_bins - 1)
        local = state.local_xy[..., None, :] + self._grid(idx, state.xy.dtype)  # (..., V, 2)
        c, s = state.origin_cos[..., None], state.origin_sin[..., None]
        return state.origin_xy[..., None, :] + rotate(local, c, s)
