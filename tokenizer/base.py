"""The shared tokenizer interface: start states, encoded tokens, the single-step state.

Every tokenizer turns an agent's future waypoints at the token rate into discrete tokens and
back. Motion is normalised to each agent's own pose at t0 (origin at its position, x along its
heading), whatever common frame the caller uses (the window frame of `motionlm.features`).

    tok = build_tokenizer({"kind": "verlet"})
    start = StartState(xy=w_xy, heading=w_heading, prev_xy=w_prev)  # (..., 2), (...), (..., 2)
    enc = tok.encode(future_xy, future_valid, start)                 # tokens (..., T)
    xy, heading = tok.decode(enc.tokens, start, valid=enc.valid)     # (..., T, 2), (..., T)

Single-step use (KV-cached sampling, CAT-K):

    state = tok.init_state(start)
    for k in range(T):
        cand = tok.candidates_xy(state)          # (..., V, 2): every token's next position
        token = tok.best_token(state, target)    # greedy nearest next waypoint
        state = tok.step(state, token)

Greedy encoding starts each step from the *decoded* previous state, so quantisation error
does not accumulate over the horizon. Encoding loops over the T steps (each step one tensor op
over the whole batch); there is no loop over agents or scenes.

Invalid steps (after an agent disappears, or masked by the caller) carry token 0 and
valid False; validity is made a prefix (cumulative AND over time). When a step is invalid the
decoded state continues at constant velocity (the last decoded delta in the agent's t0 frame)
and holds its heading.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Any

import torch

logger = logging.getLogger(__name__)

TOKENIZER_VERSION = 1


class TokenizerError(ValueError):
    """Bad tokenizer input or configuration. The message names the argument / key / field."""


class TokenizerMismatchError(TokenizerError):
    """Two tokenizer configurations (or a tokenizer and a dataset) are not compatible."""


@dataclass(frozen=True)
class StartState:
    """Each agent's pose at t0 and its position one token step before, in a common frame."""

    xy: torch.Tensor  # (..., 2) position at t0
    heading: torch.Tensor  # (...) heading at t0, radians
    prev_xy: torch.Tensor  # (..., 2) position one token step (token_dt) before t0

    @property
    def batch_shape(self) -> torch.Size:
        return self.heading.shape

    def check(self) -> None:
        """Raise TokenizerError on wrong shapes or non-finite values."""
        if self.xy.shape[-1:] != (2,) or self.prev_xy.shape != self.xy.shape:
            raise TokenizerError(
                f"StartState: xy {tuple(self.xy.shape)} and prev_xy {tuple(self.prev_xy.shape)} "
                "must both be (..., 2)"
            )
        if self.heading.shape != self.xy.shape[:-1]:
            raise TokenizerError(
                f"StartState: heading {tuple(self.heading.shape)} must be xy's leading shape "
                f"{tuple(self.xy.shape[:-1])}"
            )
        for name in ("xy", "heading", "prev_xy"):
            v = getattr(self, name)
            if not torch.is_floating_point(v):
                raise TokenizerError(f"StartState.{name}: expected a float tensor, got {v.dtype}")
            if not bool(torch.isfinite(v).all()):
                raise TokenizerError(f"StartState.{name} has non-finite values (NaN or inf)")

    @classmethod
    def from_numpy(cls, xy: Any, heading: Any, prev_xy: Any) -> StartState:
        """Build from numpy arrays (e.g. a Window's start_xy, start_heading, prev_xy)."""
        return cls(
            xy=torch.as_tensor(xy, dtype=torch.float32),
            heading=torch.as_tensor(heading, dtype=torch.float32),
            prev_xy=torch.as_tensor(prev_xy, dtype=torch.float32),
        )


@dataclass(frozen=True)
class Encoded:
    """Greedy encoding of a batch of futures."""

    tokens: torch.Tensor  # (..., T) int64; 0 where invalid
    valid: torch.Tensor  # (..., T) bool, a prefix along T
    clipped: torch.Tensor  # (..., T) bool: the target was out of the token range (clipped)


@dataclass(frozen=True)
class TokState:
    """Decoder state after some tokens. All tensors; leading shape (...) = the batch."""

    xy: torch.Tensor  # (..., 2) position in the common frame
    heading: torch.Tensor  # (...) heading in the common frame, wrapped to (-pi, pi]
    delta: torch.Tensor  # (..., 2) last decoded step in the agent's t0 frame
    local_xy: torch.Tensor  # (..., 2) position in the agent's t0 frame
    local_heading: torch.Tensor  # (...) heading relative to the t0 heading (unwrapped)
    delta_idx: torch.Tensor  # (..., 2) int64 quantised-delta bin per axis (Verlet; 0 otherwise)
    origin_xy: torch.Tensor  # (..., 2) the agent's t0 position in the common frame
    origin_cos: torch.Tensor  # (...) cos of the t0 heading
    origin_sin: torch.Tensor  # (...) sin of the t0 heading

    def replace(self, **changes: torch.Tensor) -> TokState:
        return dataclasses.replace(self, **changes)

    def select(self, keep: torch.Tensor, other: TokState) -> TokState:
        """Per element: this state where keep (...) is True, else `other`."""
        out = {}
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            k = keep.reshape(keep.shape + (1,) * (a.dim() - keep.dim()))
            out[f.name] = torch.where(k, a, b)
        return TokState(**out)


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Wrap to (-pi, pi]."""
    w = torch.remainder(a + torch.pi, 2 * torch.pi) - torch.pi
    return torch.where(w <= -torch.pi, w + 2 * torch.pi, w)


def rotate(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate (..., 2) vectors by the angle with the given cos / sin (...)."""
    return torch.stack([cos * v[..., 0] - sin * v[..., 1], sin * v[..., 0] + cos * v[..., 1]], -1)


def rotate_back(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate (..., 2) vectors by minus the angle with the given cos / sin (...)."""
    return torch.stack([cos * v[..., 0] + sin * v[..., 1], -sin * v[..., 0] + cos * v[..., 1]], -1)


def prefix_valid(valid: torch.Tensor) -> torch.Tensor:
    """(..., T) bool -> cumulative AND along T (no resurrection after a gap)."""
    return torch.cumprod(valid.to(torch.int64), dim=-1).bool()


def check_future(
    future_xy: torch.Tensor, future_valid: torch.Tensor, start: StartState
) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate encode inputs; returns (xy with invalid steps zeroed, prefix valid)."""
    if not isinstance(future_xy, torch.Tensor) or not isinstance(future_valid, torch.Tensor):
        raise TokenizerError("encode: future_xy and future_valid must be torch tensors")
    start.check()
    if future_xy.dim() < 2 or future_xy.shape[-1] != 2:
        raise TokenizerError(f"encode: future_xy must be (..., T, 2), got {tuple(future_xy.shape)}")
    if future_valid.shape != future_xy.shape[:-1]:
        raise TokenizerError(
            f"encode: future_valid {tuple(future_valid.shape)} must be future_xy's leading "
            f"shape {tuple(future_xy.shape[:-1])}"
        )
    if future_xy.shape[:-2] != start.batch_shape:
        raise TokenizerError(
            f"encode: future_xy batch shape {tuple(future_xy.shape[:-2])} does not match the "
            f"start state's {tuple(start.batch_shape)}"
        )
    valid = prefix_valid(future_valid.bool())
    bad = ~torch.isfinite(future_xy).all(-1) & valid
    if bool(bad.any()):
        where = torch.nonzero(bad)[0].tolist()
        raise TokenizerError(f"encode: future_xy has a non-finite value at valid index {where}")
    xy = torch.where(valid[..., None], future_xy, torch.zeros_like(future_xy))
    return xy.to(start.xy.dtype), valid


def usage_stats(tokens: torch.Tensor, valid: torch.Tensor, vocab_size: int) -> dict[str, float]:
    """Token usage over valid steps: entropy in bits, dead tokens (never used), used count."""
    t = tokens[valid].reshape(-1)
    counts = torch.bincount(t, minlength=vocab_size).to(torch.float64)
    total = counts.sum().clamp_min(1.0)
    p = counts / total
    nz = p[p > 0]
    entropy = float(-(nz * torch.log2(nz)).sum())
    return {
        "entropy_bits": entropy,
        "max_entropy_bits": float(torch.log2(torch.tensor(float(vocab_size)))),
        "dead_tokens": int((counts == 0).sum()),
        "used_tokens": int((counts > 0).sum()),
    }


class MotionTokenizer:
    """Base class: the greedy encode / decode loops over T on top of four per-kind methods.

    A subclass sets `kind`, implements `vocab_size`, `token_dt`, `init_state`, `_apply`
    (one token, no masking), `_best` (greedy token + clipped flag), `candidates_xy`,
    `config_dict` and `tensors`.
    """

    kind: str = ""

    # ---- per-kind API -------------------------------------------------------------------
    @property
    def vocab_size(self) -> int:
        raise NotImplementedError

    @property
    def token_dt(self) -> float:
        raise NotImplementedError

    def init_state(self, start: StartState) -> TokState:
        raise NotImplementedError

    def _apply(self, state: TokState, token: torch.Tensor) -> TokState:
        raise NotImplementedError

    def _best(
        self, state: TokState, target_xy: torch.Tensor, target_heading: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def candidates_xy(self, state: TokState) -> torch.Tensor:
        """(..., V, 2): the next position (common frame) of every token from `state`."""
        raise NotImplementedError

    def config_dict(self) -> dict[str, Any]:
        raise NotImplementedError

    def tensors(self) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    # ---- shared ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON config: kind, version, vocab_size and the kind's fields (rebuilds the tokenizer
        together with `tensors()`)."""
        return {
            "kind": self.kind,
            "version": TOKENIZER_VERSION,
            "vocab_size": self.vocab_size,
            **self.config_dict(),
        }

    def _check_token(self, token: torch.Tensor) -> torch.Tensor:
        if token.dtype not in (torch.int64, torch.int32, torch.int16, torch.uint8):
            raise TokenizerError(f"{self.kind}: tokens must be integers, got {token.dtype}")
        if token.numel() and (int(token.min()) < 0 or int(token.max()) >= self.vocab_size):
            raise TokenizerError(
                f"{self.kind}: token ids must be in 0..{self.vocab_size - 1}, got "
                f"{int(token.min())}..{int(token.max())}"
            )
        return token.to(torch.int64)

    def coast(self, state: TokState) -> TokState:
        """Constant velocity: repeat the last delta (agent t0 frame), hold the heading."""
        local = state.local_xy + state.delta
        xy = state.origin_xy + rotate(local, state.origin_cos, state.origin_sin)
        return state.replace(local_xy=local, xy=xy)

    def step(
        self, state: TokState, token: torch.Tensor, valid: torch.Tensor | None = None
    ) -> TokState:
        """Apply one token (...) to `state`. Where `valid` (...) is False: `coast`."""
        token = self._check_token(token)
        if token.shape != state.heading.shape:
            raise TokenizerError(
                f"{self.kind}.step: token shape {tuple(token.shape)} must be the state's "
                f"batch shape {tuple(state.heading.shape)}"
            )
        new = self._apply(state, token)
        if valid is not None:
            new = new.select(valid.bool(), self.coast(state))
        return new

    def best_token(
        self,
        state: TokState,
        target_xy: torch.Tensor,
        target_heading: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(...) int64: the token whose next position from `state` is nearest `target_xy`
        (..., 2), common frame (k-disks also weighs the heading error when given)."""
        if target_xy.shape != state.xy.shape:
            raise TokenizerError(
                f"{self.kind}.best_token: target_xy {tuple(target_xy.shape)} must be "
                f"{tuple(state.xy.shape)}"
            )
        return self._best(state, target_xy.to(state.xy.dtype), target_heading)[0]

    def encode(
        self,
        future_xy: torch.Tensor,
        future_valid: torch.Tensor,
        start: StartState,
        future_heading: torch.Tensor | None = None,
    ) -> Encoded:
        """Greedy tokens for futures (..., T, 2) at the token rate, in the start's frame.

        `future_heading` (..., T) is optional: k-disks uses it as a small secondary target
        (estimated from the direction of motion when absent); Verlet ignores it.
        """
        xy, valid = check_future(future_xy, future_valid, start)
        heading = future_heading
        if heading is not None:
            if heading.shape != valid.shape:
                raise TokenizerError(
                    f"encode: future_heading {tuple(heading.shape)} must be {tuple(valid.shape)}"
                )
            heading = torch.where(valid, heading.to(xy.dtype), torch.zeros_like(xy[..., 0]))
            if not bool(torch.isfinite(heading).all()):
                raise TokenizerError("encode: future_heading has non-finite values")
        state = self.init_state(start)
        tokens, clipped = [], []
        zero = torch.zeros(valid.shape[:-1], dtype=torch.int64, device=xy.device)
        for k in range(xy.shape[-2]):
            v = valid[..., k]
            th = None if heading is None else heading[..., k]
            tok, clip = self._best(state, xy[..., k, :], th)
            tok = torch.where(v, tok, zero)
            tokens.append(tok)
            clipped.append(clip & v)
            state = self.step(state, tok, v)
        if not tokens:
            empty = torch.zeros(valid.shape, dtype=torch.int64, device=xy.device)
            return Encoded(tokens=empty, valid=valid, clipped=valid.clone())
        return Encoded(
            tokens=torch.stack(tokens, -1), valid=valid, clipped=torch.stack(clipped, -1)
        )

    def decode(
        self, tokens: torch.Tensor, start: StartState, valid: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokens (..., T) -> (xy (..., T, 2), heading (..., T)) in the start's frame.

        Where `valid` (..., T) is False (made a prefix) the state coasts at constant velocity.
        """
        start.check()
        tokens = self._check_token(tokens)
        if tokens.dim() < 1 or tokens.shape[:-1] != start.batch_shape:
            raise TokenizerError(
                f"decode: tokens {tuple(tokens.shape)} must be (..., T) with batch shape "
                f"{tuple(start.batch_shape)}"
            )
        if valid is not None:
            if valid.shape != tokens.shape:
                raise TokenizerError(
                    f"decode: valid {tuple(valid.shape)} must be {tuple(tokens.shape)}"
                )
            valid = prefix_valid(valid.bool())
        state = self.init_state(start)
        xs, hs = [], []
        for k in range(tokens.shape[-1]):
            state = self.step(state, tokens[..., k], None if valid is None else valid[..., k])
            xs.append(state.xy)
            hs.append(state.heading)
        if not xs:
            return start.xy.new_zeros((*tokens.shape, 2)), start.xy.new_zeros(tokens.shape)
        return torch.stack(xs, -2), torch.stack(hs, -1)

    def check_compatible(self, other_cfg: dict[str, Any], dt: float | None = None) -> None:
        """Raise TokenizerMismatchError unless `other_cfg` (a `to_dict()`, e.g. from a
        checkpoint) describes this same tokenizer, and `token_dt` is a multiple of the
        dataset step `dt` (when given)."""
        mine = self.to_dict()
        if not isinstance(other_cfg, dict):
            raise TokenizerMismatchError(f"tokenizer config must be a mapping, got {other_cfg!r}")
        if other_cfg.get("kind") != mine["kind"]:
            raise TokenizerMismatchError(
                f"tokenizer kind differs: {other_cfg.get('kind')!r} vs {mine['kind']!r}"
            )
        first = ["vocab_size", "token_dt", "vocab_sha256"]
        for key in first + sorted((set(mine) | set(other_cfg)) - set(first)):
            a, b = other_cfg.get(key), mine.get(key)
            if isinstance(a, list | tuple) and isinstance(b, list | tuple):
                same = list(a) == list(b)
            elif isinstance(a, float | int) and isinstance(b, float | int):
                same = abs(float(a) - float(b)) <= 1e-9 * max(1.0, abs(float(b)))
            else:
                same = a == b
            if not same:
                what = {
                    "vocab_size": "vocabulary size",
                    "vocab_sha256": "vocabulary (k-disks token table)",
                    "token_dt": "token_dt (seconds per token)",
                }.get(key, f"field {key!r}")
                raise TokenizerMismatchError(
                    f"{self.kind} tokenizer {what} differs: {a!r} vs {b!r}"
                )
        if dt is not None:
            k = round(self.token_dt / dt) if dt > 0 else 0
            if k < 1 or abs(k * dt - self.token_dt) > 1e-6:
                raise TokenizerMismatchError(
                    f"tokenizer token_dt={self.token_dt} s is not a multiple of the dataset "
                    f"dt={dt} s"
                )
