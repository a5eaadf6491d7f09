"""k-disks tokenizer (Trajeglish / SMART), kind "kdisks".

The vocabulary is V actions (dx, dy, dheading) per token step, expressed in the agent's
*current* frame (its previous decoded pose). It is fitted on data with k-disks: repeatedly pick
a random not-yet-covered sample, call every sample within radius r of it covered, and make it a
token; r is searched (bisection) so that V tokens cover the data.

    samples = local_actions(...)                       # (S, 3) from ground-truth windows
    vocab, r = fit_kdisks(samples, size=2048, seed=0)  # (V, 3)
    tok = KDisksTokenizer(vocab)
    enc = tok.encode(future_xy, future_valid, start, future_heading=future_heading)

Greedy encode from the decoded state: each step picks the token minimising
|position error|^2 + (heading_weight * heading error)^2; without a target heading, the heading
target is the direction of motion (held below `heading_min_step`). Decoding applies the
vocabulary's heading change, so the decoded heading is exact up to the token.

`clipped` marks steps whose chosen token still misses the target by more than
`clip_distance` metres (the target is out of the vocabulary's reach).
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from motionlm.config import from_dict, to_dict
from motionlm.tokenizer.base import (
    MotionTokenizer,
    StartState,
    TokenizerError,
    TokenizerMismatchError,
    TokState,
    check_future,
    rotate,
    rotate_back,
    wrap_angle,
)

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class KDisksConfig:
    """k-disks settings (the vocabulary itself is a tensor, saved in tokenizer.safetensors)."""

    token_dt: float = 0.5  # seconds per token (SMART: 0.5 s segments)
    # V: SMART's size. On 20 collected highway scenes (held-out windows) 2048 tokens gave a
    # mean error of 3.8 cm up to 8 s, 1024 gave 5.9 cm (goal <= 5 cm).
    size: int = 2048
    # metres per radian in the fit metric and the encode cost: a heading error e rotates the
    # next step (5-20 m at highway speed) by e, so heading is worth metres; 5 m/rad kept the
    # 8 s error flat on synthetic highway data where 1 m/rad let it grow 50 %.
    heading_weight: float = 5.0
    clip_distance: float = 1.0  # metres: a chosen token farther than this marks `clipped`
    heading_min_step: float = 0.5  # metres: heading-from-motion is held below this step

    def __post_init__(self) -> None:
        if self.size < 1:
            raise TokenizerError(f"KDisksConfig: size={self.size} must be >= 1")
        if not self.token_dt > 0:
            raise TokenizerError(f"KDisksConfig: token_dt={self.token_dt} must be > 0")
        if self.heading_weight < 0:
            raise TokenizerError(f"KDisksConfig: heading_weight={self.heading_weight} must be >= 0")


def vocab_sha256(vocab: torch.Tensor) -> str:
    """Fingerprint of a (V, 3) vocabulary (float32 bytes): a model must match its vocabulary."""
    return hashlib.sha256(vocab.to(torch.float32).contiguous().numpy().tobytes()).hexdigest()


def motion_heading(
    xy: torch.Tensor, valid: torch.Tensor, start: StartState, min_step: float
) -> torch.Tensor:
    """(..., T) heading of each waypoint from its direction of motion; held below `min_step`."""
    prev = torch.cat([start.xy[..., None, :], xy[..., :-1, :]], -2)
    d = xy - prev  # (..., T, 2)
    moving = (torch.linalg.vector_norm(d, dim=-1) >= min_step) & valid
    h = torch.atan2(d[..., 1], d[..., 0])
    out, last = [], start.heading
    for k in range(xy.shape[-2]):
        last = torch.where(moving[..., k], h[..., k], last)
        out.append(last)
    return torch.stack(out, -1) if out else torch.zeros_like(xy[..., 0])


def _scaled(samples: torch.Tensor, heading_weight: float) -> torch.Tensor:
    return samples * samples.new_tensor([1.0, 1.0, heading_weight])


def _cover(pts: np.ndarray, radius: float, size: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """One k-disks pass: (chosen sample indices (<= size,), covering token per sample (S,),
    -1 where uncovered).

    Samples are visited in one random permutation; the first not-yet-covered one is a uniform
    draw among the uncovered, so each round only scans the shrinking uncovered set.
    """
    S = pts.shape[0]
    order = np.random.default_rng(seed).permutation(S)
    cols = [np.ascontiguousarray(pts[order, j]) for j in range(pts.shape[1])]
    owner = np.full(S, -1, dtype=np.int64)
    chosen: list[int] = []
    r2 = radius * radius
    for i in range(size):
        if order.size == 0:
            break
        d2 = (cols[0] - cols[0][0]) ** 2
        for col in cols[1:]:
            d2 += (col - col[0]) ** 2
        hit = d2 <= r2
        owner[order[hit]] = i
        chosen.append(int(order[0]))
        keep = ~hit
        order = order[keep]
        cols = [col[keep] for col in cols]
    return np.asarray(chosen, dtype=np.int64), owner


def fit_kdisks(
    samples: torch.Tensor,
    size: int,
    seed: int = 0,
    heading_weight: float = 5.0,
    coverage: float = 0.99,
    refine: bool = False,
    max_samples: int = 100_000,
    search_steps: int = 14,
) -> tuple[torch.Tensor, float]:
    """Fit a k-disks vocabulary. Returns (vocab (size, 3) float32, radius r in metres).

    samples: (S, 3) local actions (dx, dy, dheading) in the previous frame. The metric is
    Euclidean over (dx, dy, heading_weight * dheading). r is bisected to the smallest value
    for which `size` disks cover at least `coverage` of the samples (0.99: the last 1 % are
    the sparse tails, crashes and sharp manoeuvres, which would otherwise inflate r for all);
    tokens left over once the cover is done go to the samples farthest from the vocabulary. With `refine`, each
    token becomes the mean of the samples its disk covered (tightens dense regions; the cover
    guarantee within r then holds only approximately).
    """
    if samples.dim() != 2 or samples.shape[1] != 3:
        raise TokenizerError(f"fit_kdisks: samples must be (S, 3), got {tuple(samples.shape)}")
    if samples.shape[0] < 1 or size < 1:
        raise TokenizerError(f"fit_kdisks: need samples and size >= 1 (S={samples.shape[0]})")
    if not bool(torch.isfinite(samples).all()):
        raise TokenizerError("fit_kdisks: samples have non-finite values")
    if not heading_weight > 0:
        raise TokenizerError(f"fit_kdisks: heading_weight={heading_weight} must be > 0")
    gen = torch.Generator().manual_seed(seed)
    x = samples.to(torch.float64)
    if x.shape[0] > max_samples:
        x = x[torch.randperm(x.shape[0], generator=gen)[:max_samples]]
    pts = _scaled(x, heading_weight)
    S = pts.shape[0]
    need = max(1, round(coverage * S) if coverage < 1 else S)
    lo, hi = 0.0, float(torch.cdist(pts, pts.mean(0, keepdim=True)).max()) * 2 + 1e-6
    best = None
    pts_np = pts.numpy()
    for _ in range(search_steps):
        mid = 0.5 * (lo + hi)
        chosen, owner = _cover(pts_np, mid, size, seed)
        if int((owner >= 0).sum()) >= need:
            hi, best = mid, (chosen, owner)
        else:
            lo = mid
    if best is None:
        best = _cover(pts_np, hi, size, seed)
    chosen, owner = (torch.from_numpy(a) for a in best)
    centres = pts[chosen]
    if refine:
        sums = torch.zeros_like(centres).index_add_(
            0, owner.clamp_min(0), pts * (owner >= 0)[:, None]
        )
        cnt = torch.bincount(
            owner.clamp_min(0), weights=(owner >= 0).double(), minlength=len(chosen)
        )
        centres = torch.where(cnt[:, None] > 0, sums / cnt.clamp_min(1)[:, None], centres)
    # Fill the remaining tokens farthest-point first (outliers: crashes, sharp manoeuvres).
    extra: list[torch.Tensor] = []
    if len(chosen) < size:
        dmin = torch.cdist(pts, centres).min(1).values
        for _ in range(size - len(chosen)):
            j = int(dmin.argmax())
            extra.append(pts[j])
            dmin = torch.minimum(dmin, torch.linalg.vector_norm(pts - pts[j], dim=-1))
    if extra:
        centres = torch.cat([centres, torch.stack(extra)], 0)
    vocab = centres / centres.new_tensor([1.0, 1.0, heading_weight])
    logger.info("k-disks: %d tokens, radius %.4f, from %d samples", size, hi, S)
    return vocab.to(torch.float32), hi


class KDisksTokenizer(MotionTokenizer):
    """k-disks tokenizer over a fitted (V, 3) vocabulary. See the module docstring."""

    kind = "kdisks"

    def __init__(self, vocab: torch.Tensor, cfg: KDisksConfig | None = None) -> None:
        if not isinstance(vocab, torch.Tensor) or vocab.dim() != 2 or vocab.shape[1] != 3:
            got = tuple(vocab.shape) if isinstance(vocab, torch.Tensor) else type(vocab).__name__
            raise TokenizerError(f"kdisks: vocab must be a (V, 3) tensor, got {got}")
        if not bool(torch.isfinite(vocab).all()):
            raise TokenizerError("kdisks: vocab has non-finite values")
        self.cfg = cfg or KDisksConfig(size=vocab.shape[0])
        if self.cfg.size != vocab.shape[0]:
            raise TokenizerMismatchError(
                f"kdisks: config size={self.cfg.size} but the vocab has {vocab.shape[0]} tokens"
            )
        self.vocab = vocab.to(torch.float32)  # (V, 3) dx, dy, dheading in the current frame
        self._sha = vocab_sha256(self.vocab)

    @property
    def vocab_size(self) -> int:
        return int(self.vocab.shape[0])

    @property
    def token_dt(self) -> float:
        return self.cfg.token_dt

    def config_dict(self) -> dict[str, Any]:
        return {**to_dict(self.cfg), "vocab_sha256": self._sha}

    def tensors(self) -> dict[str, torch.Tensor]:
        """{'vocab': (V, 3) float32}."""
        return {"vocab": self.vocab.clone()}

    @classmethod
    def from_dict(
        cls, cfg: dict[str, Any], tensors: dict[str, torch.Tensor] | None = None
    ) -> KDisksTokenizer:
        if not tensors or "vocab" not in tensors:
            raise TokenizerError(
                "kdisks tokenizer needs tensors['vocab'] (V, 3): load tokenizer.safetensors or "
                "fit one with `motionlm tokenizer fit --kind kdisks`"
            )
        cfg = dict(cfg)
        sha = cfg.pop("vocab_sha256", None)
        tok = cls(tensors["vocab"], from_dict(KDisksConfig, cfg))
        if sha is not None and sha != tok._sha:
            raise TokenizerMismatchError(
                "kdisks tokenizer: tensor 'vocab' does not match the config's vocab_sha256"
            )
        return tok

    # ---- single-step API ------------------------------------------------------------------
    def init_state(self, start: StartState) -> TokState:
        start.check()
        c, s = torch.cos(start.heading), torch.sin(start.heading)
        return TokState(
            xy=start.xy,
            heading=wrap_angle(start.heading),
            delta=rotate_back(start.xy - start.prev_xy, c, s),
            local_xy=torch.zeros_like(start.xy),
            local_heading=torch.zeros_like(start.heading),
            delta_idx=torch.zeros(start.xy.shape, dtype=torch.int64, device=start.xy.device),
            origin_xy=start.xy,
            origin_cos=c,
            origin_sin=s,
        )

    def _local_candidates(self, state: TokState) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., V, 2) next local positions and (..., V) next local headings."""
        v = self.vocab.to(device=state.xy.device, dtype=state.xy.dtype)
        c = torch.cos(state.local_heading)[..., None]
        s = torch.sin(state.local_heading)[..., None]
        step = rotate(v[:, :2], c, s)  # (..., V, 2)
        return state.local_xy[..., None, :] + step, state.local_heading[..., None] + v[:, 2]

    def _apply(self, state: TokState, token: torch.Tensor) -> TokState:
        a = self.vocab.to(device=state.xy.device, dtype=state.xy.dtype)[token]  # (..., 3)
        step = rotate(a[..., :2], torch.cos(state.local_heading), torch.sin(state.local_heading))
        local = state.local_xy + step
        lh = state.local_heading + a[..., 2]
        h0 = torch.atan2(state.origin_sin, state.origin_cos)
        return state.replace(
            xy=state.origin_xy + rotate(local, state.origin_cos, state.origin_sin),
            heading=wrap_angle(h0 + lh),
            delta=step,
            local_xy=local,
            local_heading=lh,
        )

    def _best(
        self, state: TokState, target_xy: torch.Tensor, target_heading: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        # cost = |R(lh) v - e|^2 + hw^2 * 2 (1 - cos(lh + dh_v - target)), e = want - local.
        # Both terms expand into |v|^2 - 2 (R(-lh) e) . v and cos(a) cos(b) - sin(a) sin(b):
        # one (N, 4) @ (4, V) product instead of (N, V, 2) candidate tensors. The heading term
        # is the chord 2 sin(x / 2) of the heading error x (= x for small x). float64 keeps the
        # ordering of near-equal candidates.
        f = torch.float64
        v = self.vocab.to(device=state.xy.device, dtype=f)  # (V, 3)
        want = rotate_back(target_xy - state.origin_xy, state.origin_cos, state.origin_sin)
        lh = state.local_heading.to(f)
        e = rotate_back((want - state.local_xy).to(f), torch.cos(lh), torch.sin(lh))  # (..., 2)
        lead = e.shape[:-1]
        feats = [e[..., 0], e[..., 1]]
        rows = [v[:, 0], v[:, 1]]
        bias = (v[:, :2] ** 2).sum(-1)  # (V,)
        if target_heading is not None and self.cfg.heading_weight > 0:
            h0 = torch.atan2(state.origin_sin, state.origin_cos).to(f)
            a = lh - (target_heading.to(f) - h0)  # (...) heading error before the token
            w2 = self.cfg.heading_weight**2
            feats += [torch.cos(a), torch.sin(a)]
            rows += [torch.cos(v[:, 2]) * w2, -torch.sin(v[:, 2]) * w2]
            bias = bias + 2 * w2
            # -2 e.v from the position term; -2 w2 cos(a + b) from the heading term.
        # argmin of bias - 2 f.r == argmax of [f, 1] @ [2 r; -bias]: one product, one pass.
        left = torch.stack([*feats, torch.ones_like(feats[0])], -1).reshape(-1, len(feats) + 1)
        right = torch.cat([2 * torch.stack(rows, 0), -bias[None]], 0)  # (3 or 5, V)
        token = (left @ right).argmax(-1).reshape(lead)  # (N, V) scores -> (...)
        err = torch.linalg.vector_norm(v[token, :2] - e, dim=-1)  # rotation keeps the norm
        return token, err > self.cfg.clip_distance

    def candidates_xy(self, state: TokState) -> torch.Tensor:
        cand, _ = self._local_candidates(state)
        c, s = state.origin_cos[..., None], state.origin_sin[..., None]
        return state.origin_xy[..., None, :] + rotate(cand, c, s)

    def encode(
        self,
        future_xy: torch.Tensor,
        future_valid: torch.Tensor,
        start: StartState,
        future_heading: torch.Tensor | None = None,
    ):
        """Greedy tokens; the heading target defaults to the direction of motion."""
        if future_heading is None and self.cfg.heading_weight > 0:
            xy, valid = check_future(future_xy, future_valid, start)
            future_heading = motion_heading(xy, valid, start, self.cfg.heading_min_step)
        return super().encode(future_xy, future_valid, start, future_heading)
