"""Windows -> tokenizer tensors, k-disks training samples, and reconstruction statistics.

Everything takes a list of `motionlm.features.Window`, so tests need no dataset:

    windows = sample_windows(Dataset("data/highway"), FeatureConfig(), max_windows=2000)
    batch = windows_to_batch(windows)                  # futures + start states, (W, A, ...)
    samples = local_actions(windows)                   # (S, 3) for fit_kdisks
    report = reconstruction_stats(tok, windows)        # ADE / FDE / max at 1, 3, 5, 8 s, usage
    print(format_stats(report))                        # what `motionlm tokenizer stats` prints
    windows = dataset_windows("data/highway", tok.token_dt)   # from a dataset directory
    tok, radius, n = fit_kdisks_tokenizer(windows, 384)       # `motionlm tokenizer fit`

Per agent type (`motionlm.scene.AGENT_TYPES`): `sample_typed_windows` / `dataset_typed_windows`
also return the type of every modeled agent, `reconstruction_stats(..., agent_types=types)`
adds "by_type" (agent windows, clip rate, mean / max error at 1, 3, 5, 8 s, all and unclipped,
and the quantiles of the per-step deltas), `format_type_table` prints it as markdown, and
`suggest_verlet_range(report)` turns the quantiles into the smallest Verlet ranges that keep
each type's clipped steps under a target (`motionlm tokenizer stats --suggest`).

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
from motionlm.scene import AGENT_TYPES, VEHICLE_TYPES, Scene
from motionlm.tokenizer.base import (
    MotionTokenizer,
    StartState,
    TokenizerError,
    rotate_back,
    usage_stats,
)
from motionlm.tokenizer.kdisks import KDisksConfig, KDisksTokenizer, fit_kdisks
from motionlm.tokenizer.verlet import VerletConfig

logger = logging.getLogger(__name__)

HORIZONS_S: tuple[float, ...] = (1.0, 3.0, 5.0, 8.0)
# Quantile levels of the per-step delta statistics kept in a report ("by_type"), fine enough
# in the tail for `suggest_verlet_range` at clip targets down to 1e-4.
QUANTILE_LEVELS: tuple[float, ...] = (0.5, 0.9, 0.99, 0.995, 0.998, 0.999, 0.9995, 0.9999, 1.0)


def type_ids(types: Sequence[str] | None) -> np.ndarray | None:
    """AGENT_TYPES indices of type names (None: None); an unknown name raises TokenizerError."""
    if types is None:
        return None
    bad = [t for t in types if t not in AGENT_TYPES]
    if bad:
        raise TokenizerError(f"unknown agent type {bad[0]!r}; known: {', '.join(AGENT_TYPES)}")
    return np.array([AGENT_TYPES.index(t) for t in types], np.int64)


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


def local_actions(windows: Sequence[Window], keep: np.ndarray | None = None) -> torch.Tensor:
    """(S, 3) ground-truth per-step actions (dx, dy, dheading) in the previous pose's frame,
    over every consecutive pair of valid poses (t0 -> 1st token, then token to token).
    `keep` (W, A) bool: only those modeled agents (e.g. of some agent types)."""
    b = windows_to_batch(windows)
    xy = torch.cat([b.start.xy[..., None, :], b.future_xy], -2).double()  # (W, A, T+1, 2)
    h = torch.cat([b.start.heading[..., None], b.future_heading], -1).double()  # (W, A, T+1)
    ok = b.future_valid  # pair k-1 -> k is valid iff step k is (prefix and valid start)
    if keep is not None:
        ok = ok & torch.from_numpy(np.asarray(keep, bool))[..., None]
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
    agent_types: np.ndarray | None = None,
) -> dict[str, Any]:
    """Greedy encode + decode the windows' futures; errors per horizon and token usage.
    `agent_types` (W, A) AGENT_TYPES index per modeled agent (-1: none) adds "by_type"
    (`type_stats`)."""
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
    if agent_types is not None:
        out["by_type"] = type_stats(tok, b, agent_types, horizons_s, (enc.valid, enc.clipped, err))
    return out


def step_deltas(b: FutureBatch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per token step of every agent, in its own t0 frame (the Verlet tokenizer's frame):
    (W, A, T) max(|dx|, |dy|) of the step's delta, and |change| of the delta from the previous
    step along x and along y (the first step's previous delta is start.prev_xy -> start.xy)."""
    s = b.start
    c, sn = torch.cos(s.heading.double()), torch.sin(s.heading.double())
    rel = b.future_xy.double() - s.xy.double()[..., None, :]  # (W, A, T, 2)
    local = rotate_back(rel, c[..., None], sn[..., None])
    d0 = rotate_back(s.xy.double() - s.prev_xy.double(), c, sn)  # (W, A, 2)
    pos = torch.cat([torch.zeros_like(local[..., :1, :]), local], -2)  # (W, A, T+1, 2)
    d = pos[..., 1:, :] - pos[..., :-1, :]  # (W, A, T, 2)
    prev = torch.cat([d0[..., None, :], d[..., :-1, :]], -2)
    ch = (d - prev).abs()
    return d.abs().amax(-1).numpy(), ch[..., 0].numpy(), ch[..., 1].numpy()


def type_stats(
    tok: MotionTokenizer,
    b: FutureBatch,
    agent_types: np.ndarray,
    horizons_s: Sequence[float] = HORIZONS_S,
    encoded: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
) -> dict[str, dict[str, Any]]:
    """Reconstruction per agent type: {type: {agent_windows, tokens, clip_rate,
    share_agents_clipped, horizons: {"1s": {token, count, mean, max, count_unclipped,
    mean_unclipped, max_unclipped}}, delta_quantiles: {delta, change_x, change_y: {level: m}}}}.

    An agent window is a modeled agent of a window with at least one valid future token (the
    overall report's "agents"); the clip rate is the share of its valid token steps the
    tokenizer clipped. At horizon h the error is the decoded position's distance to the truth
    at token k = round(h / token_dt) (1 s = the 2nd token at 0.5 s, 8 s = the 16th), over the
    agents valid there; "unclipped" keeps those with no clipped step up to k. Types with no
    agent window are left out. `encoded`: (valid, clipped, err) of a `reconstruction_stats`
    run on the same batch, not recomputed."""
    if encoded is None:
        with torch.no_grad():
            enc = tok.encode(b.future_xy, b.future_valid, b.start, future_heading=b.future_heading)
            xy, _ = tok.decode(enc.tokens, b.start, enc.valid)
        err = torch.linalg.vector_norm(xy.double() - b.future_xy.double(), dim=-1)
        encoded = (enc.valid, enc.clipped, err)
    valid_t, clipped_t, err_t = encoded
    valid, clipped, err = valid_t.numpy(), clipped_t.numpy() & valid_t.numpy(), err_t.numpy()
    types = np.asarray(agent_types)
    if types.shape != valid.shape[:2]:
        raise TokenizerError(
            f"type_stats: agent_types has shape {types.shape}, the batch has {valid.shape[:2]}"
        )
    delta, chx, chy = step_deltas(b)
    T = valid.shape[-1]
    out: dict[str, dict[str, Any]] = {}
    for ti, name in enumerate(AGENT_TYPES):
        m = (types == ti) & valid[..., 0]  # (W, A) agent windows of this type
        if not m.any():
            continue
        v = valid & m[..., None]
        n_tok = int(v.sum())
        rep: dict[str, Any] = {
            "agent_windows": int(m.sum()),
            "tokens": n_tok,
            "clip_rate": float(clipped[v].sum()) / n_tok,
            "share_agents_clipped": float(clipped.any(-1)[m].mean()),
            "horizons": {},
        }
        for hs in horizons_s:
            k = round(hs / tok.token_dt)
            if k < 1 or k > T:
                continue
            at = v[..., k - 1]
            clean = at & ~clipped[..., :k].any(-1)
            e, ec = err[..., k - 1][at], err[..., k - 1][clean]
            rep["horizons"][f"{hs:g}s"] = {
                "token": k,
                "count": int(at.sum()),
                "mean": float(e.mean()) if e.size else math.nan,
                "max": float(e.max()) if e.size else math.nan,
                "count_unclipped": int(clean.sum()),
                "mean_unclipped": float(ec.mean()) if ec.size else math.nan,
                "max_unclipped": float(ec.max()) if ec.size else math.nan,
            }
        rep["delta_quantiles"] = {
            key: {
                f"{q:g}": float(x)
                for q, x in zip(QUANTILE_LEVELS, np.quantile(a[v], QUANTILE_LEVELS))
            }
            for key, a in (("delta", delta), ("change_x", chx), ("change_y", chy))
        }
        out[name] = rep
    return out


def suggest_verlet_range(
    report: dict[str, Any],
    clip_target: float = 0.005,
    types: Sequence[str] = VEHICLE_TYPES,
    base: VerletConfig | None = None,
) -> dict[str, Any]:
    """The smallest symmetric Verlet ranges (at `base`'s bin width, default VerletConfig())
    under which each type's observed steps clip at most `clip_target`, from a report's
    "by_type" delta quantiles; "config": the tokenizer config (the value of the training
    config's `tokenizer` key) that covers every type of `types` present.

    A step clips when its delta leaves the grid or its change leaves the Verlet bins
    (`motionlm.tokenizer.verlet`). Budget (union bound, so the target holds): half of it for
    the delta range, a quarter for each change axis; each quantile is read at the smallest
    stored level (QUANTILE_LEVELS) at or above the one needed, so the answer is conservative.
    Ranges: delta_max = the delta quantile rounded up to the grid; Verlet half-width h = the
    change quantile / w rounded up, plus one bin for the greedy re-quantisation (two
    residuals of w / 2). The suggestion reads sample quantiles: with few steps of a type its
    tail is noisy (each type reports its token count)."""
    base = base or VerletConfig()
    by_type = report.get("by_type", report)
    if not 0 < clip_target < 1:
        raise TokenizerError(f"clip_target={clip_target} must be in (0, 1)")
    w = base.bin_width

    def level(q: float) -> str:
        return f"{next((x for x in QUANTILE_LEVELS if x >= q - 1e-12), 1.0):g}"

    ld, lc = level(1 - clip_target / 2), level(1 - clip_target / 4)
    per_type: dict[str, Any] = {}
    for name, r in by_type.items():
        q = r["delta_quantiles"]
        n_delta = max(1, math.ceil(q["delta"][ld] / w - 1e-9))
        hx = max(1, math.ceil(q["change_x"][lc] / w - 1e-9) + 1)
        hy = max(1, math.ceil(q["change_y"][lc] / w - 1e-9) + 1)
        per_type[name] = {
            "delta_max": round(n_delta * w, 6),
            "delta_bins": 2 * n_delta + 1,
            "verlet_bins": 2 * hx + 1,
            "verlet_bins_lateral": 2 * hy + 1,
            "vocab_size": (2 * hx + 1) * (2 * hy + 1),
            "tokens": r["tokens"],
            "clip_rate_now": r["clip_rate"],
            "quantile_levels": {"delta": float(ld), "change": float(lc)},
        }
    chosen = [per_type[t] for t in types if t in per_type]
    config = None
    if chosen:
        n = max(round(c["delta_max"] / w) for c in chosen)
        bx = max(c["verlet_bins"] for c in chosen)
        by = max(c["verlet_bins_lateral"] for c in chosen)
        config = {
            "kind": "verlet",
            "token_dt": base.token_dt,
            "delta_min": -round(n * w, 6),
            "delta_max": round(n * w, 6),
            "delta_bins": 2 * n + 1,
            "verlet_bins": bx,
            "verlet_bins_lateral": by,
            "heading_min_step": base.heading_min_step,
        }
    return {
        "clip_target": clip_target,
        "bin_width": w,
        "types": [t for t in types if t in per_type],
        "per_type": per_type,
        "config": config,
    }


def sample_windows(
    source: SceneSource,
    cfg: FeatureConfig | None = None,
    max_windows: int = 2000,
    seed: int = 0,
    stride_steps: int = 10,
    types: Sequence[str] | None = None,
) -> list[Window]:
    """Windows for every agent valid at t0 (t0 every `stride_steps` scene steps, with one full
    token step of past and at least one token of future), subsampled at random to at most
    `max_windows`, spread evenly over the scenes. `types`: only centre agents of these
    AGENT_TYPES names. Any scene works: a logged scenario's current_step is not needed (every
    step with a token of past and of future is a t0) and agents may appear or leave."""
    return sample_typed_windows(source, cfg, max_windows, seed, stride_steps, types)[0]


def sample_typed_windows(
    source: SceneSource,
    cfg: FeatureConfig | None = None,
    max_windows: int = 2000,
    seed: int = 0,
    stride_steps: int = 10,
    types: Sequence[str] | None = None,
) -> tuple[list[Window], np.ndarray]:
    """`sample_windows` and (W, A) int8: the AGENT_TYPES index of each window's modeled
    agents (-1 where a slot is empty)."""
    cfg = cfg or FeatureConfig()
    want = type_ids(types)
    n = len(source)
    if n == 0:
        raise TokenizerError("sample_windows: the dataset has no scenes")
    rng = np.random.default_rng(seed)
    per_scene = max(1, math.ceil(max_windows / n))
    k = cfg.steps_per_token
    A = cfg.num_modeled
    out: list[Window] = []
    kinds: list[np.ndarray] = []
    for i in rng.permutation(n):
        scene = source[int(i)]
        tr = scene.tracks
        t0s = np.arange(k, tr.num_steps - k, stride_steps)
        if t0s.size == 0:
            continue
        ok = tr.valid[:, t0s]
        if want is not None:
            ok = ok & np.isin(tr.agent_type, want)[:, None]
        pairs = np.argwhere(ok)  # (n, 2): agent, t0 index
        if pairs.size == 0:
            continue
        pick = rng.choice(len(pairs), size=min(per_scene, len(pairs)), replace=False)
        for a, ti in pairs[np.sort(pick)]:
            w = make_window(scene, int(t0s[ti]), int(a), cfg)
            idx = w.agent_index[:A]
            kinds.append(np.where(idx >= 0, tr.agent_type[np.maximum(idx, 0)], -1).astype(np.int8))
            out.append(w)
        if len(out) >= max_windows:
            break
    logger.info("sampled %d windows from %d scenes", len(out[:max_windows]), n)
    types_arr = np.stack(kinds[:max_windows]) if kinds else np.zeros((0, A), np.int8)
    return out[:max_windows], types_arr


def dataset_windows(
    data: str | os.PathLike,
    token_dt: float,
    max_windows: int = 2000,
    seed: int = 0,
    types: Sequence[str] | None = None,
) -> list[Window]:
    """`sample_windows` of the dataset directory `data`, cut at the dataset's dt for a
    tokenizer of step `token_dt` (which must be a whole number of dataset steps)."""
    return dataset_typed_windows(data, token_dt, max_windows, seed, types)[0]


def dataset_typed_windows(
    data: str | os.PathLike,
    token_dt: float,
    max_windows: int = 2000,
    seed: int = 0,
    types: Sequence[str] | None = None,
) -> tuple[list[Window], np.ndarray]:
    """`dataset_windows` and the (W, A) agent types of their modeled agents."""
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
    windows, kinds = sample_typed_windows(
        ds, FeatureConfig(dt=dt, token_dt=token_dt), max_windows=max_windows, seed=seed, types=types
    )
    if not windows:
        what = f" with a centre agent of type {', '.join(types)}" if types else ""
        raise TokenizerError(f"dataset {data}: no windows{what} with a token of future")
    return windows, kinds


def fit_kdisks_tokenizer(
    windows: Sequence[Window],
    size: int,
    seed: int = 0,
    heading_weight: float = KDisksConfig.heading_weight,
    refine: bool = False,
    coverage: float = 0.99,
    token_dt: float = KDisksConfig.token_dt,
    keep: np.ndarray | None = None,
) -> tuple[KDisksTokenizer, float, int]:
    """A k-disks tokenizer of `size` tokens fitted on the windows' local actions (of the
    modeled agents in `keep` (W, A), default all).
    Returns (tokenizer, disk radius in metres, number of actions it was fitted on)."""
    samples = local_actions(windows, keep)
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


def format_type_table(by_type: dict[str, dict[str, Any]]) -> str:
    """Markdown tables of a report's "by_type": agent windows, clip rate and the position
    error (mean / max, metres) at each horizon, over all agents and over unclipped ones."""
    if not by_type:
        return "no agent windows"
    hs = list(next(iter(by_type.values()))["horizons"])
    head = "| type | agent windows | tokens | clipped % | " + " | ".join(
        f"{h} mean / max" for h in hs
    )
    rule = "|---" * (4 + len(hs)) + "|"
    out = []
    for title, m, x in (("all", "mean", "max"), ("unclipped", "mean_unclipped", "max_unclipped")):
        out += [f"round-trip position error (m), {title} agents:", "", head + " |", rule]
        for name, r in by_type.items():
            cells = [f"{r['horizons'][h][m]:.3f} / {r['horizons'][h][x]:.3f}" for h in hs]
            out.append(
                f"| {name} | {r['agent_windows']} | {r['tokens']} | "
                f"{100 * r['clip_rate']:.3f} | " + " | ".join(cells) + " |"
            )
        out.append("")
    return "\n".join(out).rstrip()


def format_suggestion(sug: dict[str, Any]) -> str:
    """Plain text of `suggest_verlet_range`: per type, then the config for the chosen types."""
    lines = [
        f"smallest Verlet ranges for <= {100 * sug['clip_target']:g} % clipped steps "
        f"(bin width {sug['bin_width']:g} m):",
        f"{'type':>10} {'delta_max m':>11} {'delta_bins':>10} {'verlet_bins':>11} "
        f"{'lateral':>7} {'vocab':>6} {'clipped now %':>13} {'tokens':>8}",
    ]
    for name, r in sug["per_type"].items():
        lines.append(
            f"{name:>10} {r['delta_max']:11.1f} {r['delta_bins']:10d} {r['verlet_bins']:11d} "
            f"{r['verlet_bins_lateral']:7d} {r['vocab_size']:6d} "
            f"{100 * r['clip_rate_now']:13.3f} {r['tokens']:8d}"
        )
    if sug["config"] is not None:
        import json

        lines.append(
            f"for {', '.join(sug['types'])}: tokenizer="
            + json.dumps(sug["config"], separators=(",", ":"))
        )
    return "\n".join(lines)
