"""Tokenizer decode (tokens -> waypoints) in numpy, mirroring motionlm.tokenizer's float32
arithmetic on the export's vocabulary tensors.

It is not exported as a third graph: the tokenizer's torch `decode` validates its inputs with
data-dependent checks (finite values, token range) that torch.export cannot trace, and its
arithmetic is tiny (an index walk on a grid, or a rotation walk over a (V, 3) table, T steps
over the whole batch at once), so numpy is both simpler and faster than an ONNX call.
`motionlm export` refuses to write an export whose numpy decode differs from
`tokenizer.decode` (tests/test_export.py checks both kinds).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from motionlm.runtime.spec import ExportError, ExportSpec


def _wrap32(a: np.ndarray) -> np.ndarray:
    """Wrap float32 angles to (-pi, pi] exactly as the torch tokenizer does."""
    w = np.remainder(a + np.float32(np.pi), np.float32(2 * np.pi)) - np.float32(np.pi)
    return np.where(w <= -np.float32(np.pi), w + np.float32(2 * np.pi), w)


def _rotate(v: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def _rotate_back(v: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)


@dataclass(frozen=True)
class VerletDecoder:
    """Verlet-wrapped delta tokens -> waypoints (see motionlm.tokenizer.verlet).

    A token (cx + hx) * bins_y + (cy + hy) moves the delta index by (cx, cy) on the grid
    `centres` (bins_x = verlet_bins along x, bins_y = verlet_bins_lateral or verlet_bins along
    y, h = (bins - 1) / 2); the position walks by the delta in the agent's t0 frame; the heading
    is the step's direction, held for steps shorter than heading_min_step.

    The initial delta index rounds (start.xy - start.prev_xy) to the grid; on an exact half-bin
    tie (a grid without a zero bin, like the "motionlm" preset, and exactly zero lateral motion)
    torch and numpy may round to adjacent bins because their sin / cos differ in the last bit.
    The default grid has a zero bin, so this never happens there.
    """

    centres: np.ndarray  # (delta_bins,) float32 grid of per-axis deltas (agent t0 frame)
    delta_min: float
    bin_width: float
    bins_x: int  # change bins along x (verlet_bins)
    bins_y: int  # change bins along y (verlet_bins_lateral, default verlet_bins)
    heading_min_step: float

    @staticmethod
    def from_config(cfg: Mapping[str, Any], tensors: Mapping[str, np.ndarray]) -> VerletDecoder:
        try:
            lo, hi, n = float(cfg["delta_min"]), float(cfg["delta_max"]), int(cfg["delta_bins"])
            bx, hmin = int(cfg["verlet_bins"]), float(cfg["heading_min_step"])
            by = int(cfg.get("verlet_bins_lateral") or bx)
        except KeyError as e:
            raise ExportError(f"tokenizer config (verlet) has no key {e}") from None
        if "delta_centres" not in tensors:
            raise ExportError("tokenizer tensors (verlet) have no 'delta_centres'")
        centres = np.asarray(tensors["delta_centres"], np.float32)
        if centres.shape != (n,):
            raise ExportError(
                f"tokenizer tensor 'delta_centres' has shape {centres.shape}, config says ({n},)"
            )
        return VerletDecoder(centres, lo, (hi - lo) / (n - 1), bx, by, hmin)

    @property
    def vocab_size(self) -> int:
        return self.bins_x * self.bins_y

    def decode(
        self,
        tokens: np.ndarray,
        start_xy: np.ndarray,
        start_heading: np.ndarray,
        prev_xy: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """tokens (..., T) -> xy (..., T, 2), heading (..., T); start state (..., 2) / (...)."""
        xy0 = start_xy.astype(np.float32)
        h0 = start_heading.astype(np.float32)
        c, s = np.cos(h0), np.sin(h0)
        n, hx, hy = len(self.centres), (self.bins_x - 1) // 2, (self.bins_y - 1) // 2
        d0 = _rotate_back(xy0 - prev_xy.astype(np.float32), c, s)  # (..., 2) agent t0 frame
        idx = np.clip(np.round((d0.astype(np.float64) - self.delta_min) / self.bin_width), 0, n - 1)
        idx = idx.astype(np.int64)
        change = np.stack([tokens // self.bins_y - hx, tokens % self.bins_y - hy], -1)
        yaw0 = np.arctan2(s, c)
        T = tokens.shape[-1]
        # The walk of the delta index is clamped to the grid at every step. When the unclamped
        # walk never leaves the grid (almost always) it is the clamped one; otherwise the
        # clamps are applied step by step (integers, T tiny steps). The rest is vectorised
        # over T with the loop's float32 arithmetic (cumsum adds in order).
        walk = idx[..., None, :] + np.cumsum(change, axis=-2)  # (..., T, 2)
        if walk.size and (walk.min() < 0 or walk.max() > n - 1):
            for k in range(T):
                idx = np.clip(idx + change[..., k, :], 0, n - 1)
                walk[..., k, :] = idx
        delta = self.centres[walk]  # (..., T, 2)
        local = np.cumsum(delta, axis=-2, dtype=np.float32)
        moving = np.sqrt((delta * delta).sum(-1)) >= np.float32(self.heading_min_step)
        # Heading of the last moving step so far (0 before the first): a forward fill.
        last = np.maximum.accumulate(np.where(moving, np.arange(T), -1), axis=-1)  # (..., T)
        ang = np.arctan2(delta[..., 1], delta[..., 0])  # (..., T)
        lh = np.where(last >= 0, np.take_along_axis(ang, np.maximum(last, 0), -1), 0)
        lh = lh.astype(np.float32)
        xy = xy0[..., None, :] + _rotate(local, c[..., None], s[..., None])
        heading = _wrap32(yaw0[..., None] + lh)
        return xy, heading


@dataclass(frozen=True)
class KDisksDecoder:
    """k-disks tokens -> waypoints: each token is (dx, dy, dheading) in the current frame."""

    vocab: np.ndarray  # (V, 3) float32

    @staticmethod
    def from_config(cfg: Mapping[str, Any], tensors: Mapping[str, np.ndarray]) -> KDisksDecoder:
        if "vocab" not in tensors:
            raise ExportError("tokenizer tensors (kdisks) have no 'vocab'")
        vocab = np.ascontiguousarray(tensors["vocab"], np.float32)
        if vocab.ndim != 2 or vocab.shape[1] != 3:
            raise ExportError(f"tokenizer tensor 'vocab' must be (V, 3), got {vocab.shape}")
        want = cfg.get("vocab_sha256")
        if want is not None and hashlib.sha256(vocab.tobytes()).hexdigest() != want:
            raise ExportError("tokenizer tensor 'vocab' does not match the config's vocab_sha256")
        return KDisksDecoder(vocab)

    @property
    def vocab_size(self) -> int:
        return int(self.vocab.shape[0])

    def decode(
        self,
        tokens: np.ndarray,
        start_xy: np.ndarray,
        start_heading: np.ndarray,
        prev_xy: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """tokens (..., T) -> xy (..., T, 2), heading (..., T); prev_xy is not needed."""
        xy0 = start_xy.astype(np.float32)
        h0 = start_heading.astype(np.float32)
        c, s = np.cos(h0), np.sin(h0)
        yaw0 = np.arctan2(s, c)
        a = self.vocab[tokens]  # (..., T, 3)
        local = np.zeros_like(xy0)
        lh = np.zeros_like(h0)
        xy = np.empty((*tokens.shape, 2), np.float32)
        heading = np.empty(tokens.shape, np.float32)
        for k in range(tokens.shape[-1]):
            local = local + _rotate(a[..., k, :2], np.cos(lh), np.sin(lh))
            lh = lh + a[..., k, 2]
            xy[..., k, :] = xy0 + _rotate(local, c, s)
            heading[..., k] = _wrap32(yaw0 + lh)
        return xy, heading


TOKEN_DECODERS: dict[str, Any] = {"verlet": VerletDecoder, "kdisks": KDisksDecoder}


def make_token_decoder(
    cfg: Mapping[str, Any], tensors: Mapping[str, np.ndarray]
) -> VerletDecoder | KDisksDecoder:
    """The numpy decoder for a tokenizer `to_dict()` config and its tensors (numpy arrays)."""
    kind = cfg.get("kind")
    if kind not in TOKEN_DECODERS:
        raise ExportError(
            f"tokenizer config key 'kind': {kind!r} has no numpy decoder (known: "
            f"{sorted(TOKEN_DECODERS)})"
        )
    dec = TOKEN_DECODERS[kind].from_config(cfg, tensors)
    if "vocab_size" in cfg and int(cfg["vocab_size"]) != dec.vocab_size:
        raise ExportError(
            f"tokenizer config says vocab_size={cfg['vocab_size']}, its tensors give "
            f"{dec.vocab_size}"
        )
    return dec


def load_tokenizer_tensors(spec: ExportSpec, export_dir: str | Path) -> dict[str, np.ndarray]:
    """The tokenizer vocabulary tensors saved with the export (.npy files -> numpy arrays)."""
    d = Path(export_dir)
    return {n: np.load(d / f, allow_pickle=False) for n, f in spec.tokenizer_tensors.items()}


def token_decoder_for(spec: ExportSpec, export_dir: str | Path) -> VerletDecoder | KDisksDecoder:
    """The numpy tokenizer decoder of an export."""
    return make_token_decoder(spec.tokenizer_config, load_tokenizer_tensors(spec, export_dir))
