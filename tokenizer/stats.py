"""Windows -> tokenizer tensors, k-disks training samples, and reconstruction statistics.

Everything takes a list of `motionlm.features.Window`, so tests need no dataset:

    windows = sample_windows(Dataset("data/highway"), FeatureConfig(), max_windows=2000)
    batch = windows_to_batch(windows)                  # futures + start states, (W, A, ...)
    samples = local_actions(windows)                   # (S, 3) for fit_kdisks
    report = reconstruction_stats(tok, windows)        # ADE / FDE / max at 1, 3, 5, 8 s, usage
    print(format_stats(report))                        # what `motionlm tokenizer stats` prints
    windows = dataset_windows("data/highway", tok.token_dt)   # from a dataset directory
    tok, radius, n = fit_kdisks_tokenizer(windows, 384)       # `motionlm tokenizer fit`

Reconstruction errors are measured on the modeled agents' valid future waypoints (the greedy
encoding's decoded positions vs the ground truth, in metres). At horizon h (seconds) the step is
k = round(h / token_dt): ADE@h averages over all valid (agent, step <= k), FDE@h over agents valid
at step k, max@h is the largest error over steps <= k, and max_unclipped@h the same over agents
with no clipped step up to k (clipping is where a tokenizer's bound stops holding: in highway-env
a crash stops a car at `speed` m/s^2, beyond any token's reach).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from motionlm.features import FeatureConfig, Window, make_window
from motionlm.scene import Scene
from motionlm.tokenizer.base import MotionTokenizer, StartState, TokenizerError, usage_stats
from motionlm.tokenizer.kdisks import KDisksConfig, KDisksTokenizer, fit_kdisks

logger = logging.getLogger(__name__)

HORIZONS_S: tuple[float, ...] = (1.0, 3.0, 5.0, 8.0)


class SceneSource(Protocol):
    """What `sample_windows` needs from `motionlm.dataset.Dataset`."""

    def __len__(self) -> int: ...
    def __getitem__(self, i: int) -> Scene: ...


@dataclass(frozen=True)
class FutureBatch:
    """The modeled agents' futures and start states of W windows."""

    future_xy: torch.Tensor  # (W, A, T, 2) window frame
    future_heading: torch.Tensor  # (W, A, T)
    future_valid: torch.Tensor  # (W, A, T) bool, prefix, False for padding agents
    start: StartState  # xy (W, A, 2), heading (W, A), prev_xy (W, A, 2)


def windows_to_batch(windows: Sequence[Window]) -> FutureBatch:
    """Stack the modeled agents (the first A of each window) into tokenizer inputs."""
    if not windows:
        raise TokenizerError("windows_to_batch: no windows")
    A = windows[0].future_xy.shape[0]

    def stack(name: str, n: int | None = None) -> np.ndarray:
        arrs = [getattr(w, name) if n is None else getattr(w, name)[:n] for w in windows]
        shapes = {a.shape for a in arrs}
        if len(shapes) != 1:
            raise TokenizerError(f"windows_to_batch: field {name} has mixed shapes {shapes}")
        return np.stack(arrs)

    start_valid = stack("start_valid", A)  # (W, A)
    fv = stack("future_valid") & start_valid[..., None]
    return FutureBatch(
        future_xy=torch.from_numpy(stack("future_xy").astype(np.float32)),
        future_heading=torch.from_numpy(stack("future_heading").astype(np.float32)),
        future_valid=torch.from_numpy(fv),
        start=StartState.from_numpy(
            stack("start_xy", A), stack("start_heading", A), stack("prev_xy", A)
        ),
    )


def local_actions(windows: Sequence[Window]) -> torch.Tensor:
    """(S, 3) ground-truth per-step actions (dx, dy, dheading) in the previous pose's frame,
    over every consecutive pair of valid poses (t0 -> 1st token, then token to token)."""
    b = windows_to_batch(windows)
    xy = torch.cat([b.start.xy[..., None, :], b.future_xy], -2).double()  # (W, A, T+1, 2)
    h = torch.cat([b.start.heading[..., None], b.future_heading], -1).double()  # (W, A, T+1)
    ok = b.future_valid  # pair k-1 -> k is valid iff step k is (prefix and valid start)
    d = xy[..., 1:, :] - xy[..., :-1, :]
    c, s = torch.cos(h[..., :-1]), torch.sin(h[..., :-1])
    dx = c * d[..., 0] + s * d[..., 1]
    dy = -s * d[..., 0] + c * d[..., 1]
    dh = torch.remainder(h[..., 1:] - h[..., :-1] + math.pi, 2 * math.pi) - math.pi
    return torch.stack([dx, dy, dh], -1)[ok].to(torch.float32)


def reconstruction_stats(
    tok: MotionTokenizer,
    windows: Sequence[Window] | FutureBatch,
    horizons_s: Sequence[float] = HORIZONS_S,
) -> dict[str, Any]:
    """Greedy encode + decode the windows' futures; errors per horizon and token usage."""
    b = windows if isinstance(windows, FutureBatch) else windows_to_batch(windows)
    with torch.no_grad():
        enc = tok.encode(b.future_xy, b.future_valid, b.start, future_heading=b.future_heading)
        xy, heading = tok.decode(enc.tokens, b.start, enc.valid)
    err = torch.linalg.vector_norm(xy.double() - b.future_xy.double(), dim=-1)  # (W, A, T)
    herr = torch.remainder(heading.double() - b.future_heading + math.pi, 2 * math.pi) - math.pi
    v = enc.valid
    T = v.shape[-1]
    out: dict[str, Any] = {
        "kind": tok.kind,
        "vocab_size": tok.vocab_size,
        "windows": int(v.shape[0]),
        "agents": int(v[..., 0].sum()),
        "tokens": int(v.sum()),
        "share_clipped": float(enc.clipped.sum()) / max(1, int(v.sum())),
        "share_agents_clipped": float(enc.clipped.any(-1).sum()) / max(1, int(v[..., 0].sum())),
        "heading_mae_deg": math.degrees(float(herr.abs()[v].mean())) if v.any() else math.nan,
        "horizons": {},
    }
    for hs in horizons_s:
        k = round(hs / tok.token_dt)
        if k < 1 or k > T:
            continue
        upto = v[..., :k]
        e_upto = err[..., :k][upto]
        at = v[..., k - 1]
        clean = upto & ~enc.clipped[..., :k].any(-1, keepdim=True)  # agents never clipped so far
        e_clean = err[..., :k][clean]
        out["horizons"][f"{hs:g}s"] = {
            "max_unclipped": float(e_clean.max()) if e_clean.numel() else math.nan,
            "ade": float(e_upto.mean()) if e_upto.numel() else math.nan,
            "fde": float(err[..., k - 1][at].mean()) if at.any() else math.nan,
            "max": float(e_upto.max()) if e_upto.numel() else math.nan,
            "count": int(at.sum()),
        }
    out["usage"] = usage_stats(enc.tokens, v, tok.vocab_size)
    return out


def sample_windows(
    source: SceneSource,
    cfg: FeatureConfig | None = None,
    max_windows: int = 2000,
    seed: int = 0,
    stride_steps: int = 10,
) -> list[Window]:
    """Windows for every agent valid at t0 (t0 every `stride_steps` scene steps, with one full
    token step of past and at least one token of future), subsampled at random to at most
    `max_windows`, spread evenly over the scenes."""
    cfg = cfg or FeatureConfig()
    n = len(source)
    if n == 0:
        raise TokenizerError("sample_windows: the dataset has no scenes")
    rng = np.random.default_rng(seed)
    per_scene = max(1, math.ceil(max_windows / n))
    k = cfg.steps_per_token
    out: list[Window] = []
    for i in rng.permutation(n):
        scene = source[int(i)]
        tr = scene.tracks
        t0s = np.arange(k, tr.num_steps - k, stride_steps)
        if t0s.size == 0:
            continue
        pairs = np.argwhere(tr.valid[:, t0s])  # (n, 2): agent, t0 index
        if pairs.size == 0:
            continue
        pick = rng.choice(len(pairs), size=min(per_scene, len(pairs)), replace=False)
        for a, ti in pairs[np.sort(pick)]:
            out.append(make_window(scene, int(t0s[ti]), int(a), cfg))
        if len(out) >= max_windows:
            break
    logger.info("sampled %d windows from %d scenes", len(out[:max_windows]), n)
    return out[:max_windows]


def dataset_windows(
    data: str | os.PathLike, token_dt: float, max_windows: int = 2000, seed: int = 0
) -> list[Window]:
    """`sample_windows` of the dataset directory `data`, cut at the dataset's dt for a
    tokenizer of step `token_dt` (which must be a whole number of dataset steps)."""
    from motionlm.dataset import Dataset

    ds = Dataset(data)
    if len(ds) == 0:
        raise TokenizerError(f"dataset {data} has no scenes")
    dt = float(ds[0].dt)
    k = round(token_dt / dt)
    if k < 1 or abs(k * dt - token_dt) > 1e-6:
        raise TokenizerError(
            f"tokenizer token_dt={token_dt} is not a multiple of dataset {data} dt={dt}"
        )
    windows = sample_windows(
        ds, FeatureConfig(dt=dt, token_dt=token_dt), max_windows=max_windows, seed=seed
    )
    if not windows:
        raise TokenizerError(f"dataset {data}: no windows with a token of future")
    return windows


def fit_kdisks_tokenizer(
    windows: Sequence[Window],
    size: int,
    seed: int = 0,
    heading_weight: float = KDisksConfig.heading_weight,
    refine: bool = False,
    coverage: float = 0.99,
    token_dt: float = KDisksConfig.token_dt,
) -> tuple[KDisksTokenizer, float, int]:
    """A k-disks tokenizer of `size` tokens fitted on the windows' local actions.
    Returns (tokenizer, disk radius in metres, number of actions it was fitted on)."""
    samples = local_actions(windows)
    if samples.shape[0] < size:
        raise TokenizerError(
            f"{samples.shape[0]} actions for a vocabulary of {size}: sample more windows or "
            "fit fewer tokens"
        )
    vocab, radius = fit_kdisks(
        samples, size, seed=seed, heading_weight=heading_weight, refine=refine, coverage=coverage
    )
    cfg = KDisksConfig(token_dt=token_dt, size=size, heading_weight=heading_weight)
    return KDisksTokenizer(vocab, cfg), radius, int(samples.shape[0])


def format_stats(report: dict[str, Any]) -> str:
    """A small plain-text table of a `reconstruction_stats` report."""
    u = report["usage"]
    lines = [
        f"{report['kind']} tokenizer, V={report['vocab_size']}: {report['windows']} windows, "
        f"{report['agents']} agents, {report['tokens']} tokens",
        f"{'horizon':>8} {'ADE m':>9} {'FDE m':>9} {'max m':>9} {'max unclipped':>14} {'agents':>7}",
    ]
    for h, r in report["horizons"].items():
        lines.append(
            f"{h:>8} {r['ade']:9.4f} {r['fde']:9.4f} {r['max']:9.4f} "
            f"{r['max_unclipped']:14.4f} {r['count']:7d}"
        )
    lines += [
        f"token entropy {u['entropy_bits']:.2f} bits (max {u['max_entropy_bits']:.2f}), "
        f"dead tokens {u['dead_tokens']}/{report['vocab_size']}, "
        f"clipped {100 * report['share_clipped']:.3f} % of steps "
        f"({100 * report['share_agents_clipped']:.2f} % of agents), "
        f"heading MAE {report['heading_mae_deg']:.3f} deg",
    ]
    return "\n".join(lines)
