"""Training windows: which (scene, t0, centre agent) triples exist, and batches of them.

    index = WindowIndex.build([Source(Dataset("data/highway"))], feat, window_stride=10)
    train_idx, val_idx = index.split(val_fraction=0.1, seed=0)
    data = WindowData(train_idx, feat, tokenizer)
    sampler = StepBatchSampler(len(data), batch_size=32, seed=0, start_step=0)
    loader = make_loader(data, sampler, num_workers=1)
    for batch in loader:           # dict of tensors: stack_windows fields + tokens, token_valid
        ...

Windows start at t0 = history_steps and repeat every `window_stride` scene steps while at
least `min_future_tokens` future tokens fit in the scene. Centre agents are all agents valid
at t0 (and at the `min_future_tokens`-th token) that pass the source's filter: "all"
(pre-training: every actor, sub-optimal drivers included), "good" (fine-tuning: the source's
`good_driving` selector, `motionlm.selection.select_good`; without one, or in its "label" mode,
the driver label is good and the agent never crashes or leaves the road in the scene, see
`motionlm.scene.good_agents`) or "ego" (closed-loop aggregate datasets label only the ego).

Order is deterministic and resumable: the sample stream is the concatenation of one seeded
permutation per epoch (`torch.randperm` with seed + epoch), step k takes samples
[k * B, (k + 1) * B) of that stream, and rank r of W takes its contiguous share of each global
batch. Resuming at step k therefore continues at the exact sample, for any worker count.

A loader item is a whole batch: the worker groups the batch's windows by scene (each scene
read once, with a small per-worker LRU cache), cuts the windows, stacks them and, by default,
tokenises the futures of the modeled agents in one vectorised call.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from motionlm.features import FeatureConfig, Window, make_window, stack_windows
from motionlm.scene import DRIVER_LABELS, GOOD_DRIVERS, Scene, good_agents, wrap_angle
from motionlm.selection import GoodDrivingConfig, select_good, selects_by_label

log = logging.getLogger(__name__)

# (scene_index, valid (A, T), good (A,)) -> (A,) bool: which agents may be centre agents.
CentreFilter = Callable[[int, np.ndarray, np.ndarray], np.ndarray]


class WindowError(ValueError):
    """No usable windows (empty selection, bad dataset). The message names the directory."""


@dataclass(frozen=True)
class Source:
    """One dataset and which of its agents become centre agents.

    `centre`: "all" | "good" | "ego" or a CentreFilter callable. `good_labels` are the driver
    labels counted as good for "good" (default: motionlm.scene.GOOD_DRIVERS). `window_t0`
    set: the only window start of every scene, whatever the index's stride and first start
    (DAgger label scenes: the labelled state; a window 1 s earlier would teach the learner's
    own driving as the first tokens). `good_driving`: how "good" agents are chosen
    (`motionlm.selection`); None = by label (`motionlm.scene.good_agents`).
    """

    dataset: Any  # motionlm.dataset.Dataset (len, ds[i] -> Scene, ds.info, ds.index)
    centre: str | CentreFilter = "all"
    good_labels: tuple[str, ...] = GOOD_DRIVERS
    name: str = ""
    window_t0: int | None = None
    good_driving: GoodDrivingConfig | None = None

    @property
    def label(self) -> str:
        return self.name or str(getattr(self.dataset, "root", getattr(self.dataset, "path", "")))


def _dataset_dir(ds: Any) -> str:
    for attr in ("root", "path", "dir", "directory"):
        v = getattr(ds, attr, None)
        if v is not None:
            return str(v)
    return type(ds).__name__


def scene_masks(
    ds: Any,
    i: int,
    good_labels: tuple[str, ...],
    good_driving: GoodDrivingConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(valid (A, T), good (A,)) of scene i, from the dataset's cheap accessors when it has
    them. `good_driving` other than by label (mode "rules", or "auto" on a dataset with
    "logged" drivers) reads the whole scene: the rules need the trajectories and the map."""
    if good_driving is not None and not _by_label(ds, good_driving):
        scene: Scene = ds[i]
        return scene.tracks.valid, select_good(scene, good_driving, good_labels)
    masks = getattr(ds, "scene_masks", None)
    if callable(masks):  # optional fast path: the validity arrays only
        valid, good = masks(i, good_labels)
        return np.asarray(valid, bool), np.asarray(good, bool)
    scene = ds[i]
    return scene.tracks.valid, good_agents(scene, good_labels)


def _by_label(ds: Any, cfg: GoodDrivingConfig) -> bool:
    """Whether every scene of `ds` selects by label under `cfg` (`selects_by_label` of the
    dataset's info.json driver counts)."""
    info = getattr(ds, "info", None)
    return selects_by_label(cfg, info.get("drivers") if isinstance(info, dict) else None)


@dataclass(frozen=True)
class WindowIndex:
    """All windows of some sources: parallel arrays, one row per (source, scene, t0, centre)."""

    sources: tuple[Source, ...]
    source: np.ndarray  # (W,) int32 index into sources
    scene: np.ndarray  # (W,) int32 scene index within its source's dataset
    t0: np.ndarray  # (W,) int32 current step
    centre: np.ndarray  # (W,) int32 centre agent index in the scene's tracks

    def __len__(self) -> int:
        return int(self.scene.shape[0])

    @classmethod
    def build(
        cls,
        sources: Sequence[Source],
        features: FeatureConfig,
        window_stride: int = 10,
        min_future_tokens: int = 8,
        first_t0: int | None = None,
    ) -> WindowIndex:
        """Enumerate windows; raises WindowError if a "good" source yields none.

        `first_t0` (default `features.history_steps`): the first window start in each scene.
        Smaller values add windows with a partial history (masked), which is what a policy
        sees in closed loop during an episode's first second."""
        if window_stride < 1:
            raise WindowError(f"window_stride must be >= 1, got {window_stride}")
        start = features.history_steps if first_t0 is None else int(first_t0)
        if start < 0:
            raise WindowError(f"first_t0 must be >= 0, got {first_t0}")
        if not 1 <= min_future_tokens <= features.future_tokens:
            raise WindowError(
                f"min_future_tokens={min_future_tokens} must be in 1..{features.future_tokens}"
            )
        rows: list[np.ndarray] = []
        k = features.steps_per_token
        need = min_future_tokens * k
        for si, src in enumerate(sources):
            ds = src.dataset
            where = _dataset_dir(ds)
            _check_dt(ds, features, where)
            n_before = sum(len(r) for r in rows)
            crashed = candidates = 0
            for i in range(len(ds)):
                valid, good = scene_masks(
                    ds, i, src.good_labels, src.good_driving if src.centre == "good" else None
                )
                A, T = valid.shape
                if src.window_t0 is None:
                    t0s = np.arange(start, T - need, window_stride)
                else:
                    t0s = np.arange(src.window_t0, min(src.window_t0 + 1, T - need))
                if t0s.size == 0 or A == 0:
                    continue
                ok = valid[:, t0s] & valid[:, t0s + need]  # (A, W0)
                allowed = _centre_mask(src, i, valid, good, ds)
                candidates += int(ok.any(axis=1).sum())
                crashed += int((ok.any(axis=1) & ~allowed).sum())
                ok &= allowed[:, None]
                a_idx, w_idx = np.nonzero(ok.T)[::-1]  # t0-major, then agent
                if a_idx.size:
                    rows.append(
                        np.stack(
                            [
                                np.full(a_idx.size, si),
                                np.full(a_idx.size, i),
                                t0s[w_idx],
                                a_idx,
                            ],
                            axis=1,
                        ).astype(np.int32)
                    )
            n_src = sum(len(r) for r in rows) - n_before
            if n_src == 0 and src.centre == "good":
                mode = "label" if src.good_driving is None else src.good_driving.mode
                raise WindowError(
                    f"no good-driving windows in {where} (good_driving.mode {mode!r}, labels "
                    f"{list(src.good_labels)}; {crashed} of {candidates} candidate agents are "
                    "not good: wrong label, crashed or left the road, or failed a rule of "
                    "motionlm.selection; `motionlm data info` counts them per rule)"
                )
            log.info("%s: %d windows (centre=%s)", where, n_src, src.centre)
        table = np.concatenate(rows) if rows else np.zeros((0, 4), np.int32)
        if len(table) == 0:
            names = ", ".join(_dataset_dir(s.dataset) for s in sources)
            raise WindowError(
                f"no training windows in {names}: scenes need more than "
                f"{features.history_steps + need} steps"
            )
        return cls(tuple(sources), table[:, 0], table[:, 1], table[:, 2], table[:, 3])

    def subset(self, mask: np.ndarray) -> WindowIndex:
        """The rows selected by a bool mask or an int array of row indices (in its order)."""
        return WindowIndex(
            self.sources, self.source[mask], self.scene[mask], self.t0[mask], self.centre[mask]
        )

    def split(self, val_fraction: float, seed: int) -> tuple[WindowIndex, WindowIndex]:
        """Train / val split by *scene* (a seeded hash of source and scene index)."""
        if not 0.0 <= val_fraction < 1.0:
            raise WindowError(f"val_fraction must be in [0, 1), got {val_fraction}")
        key = self.source.astype(np.int64) * 1_000_003 + self.scene.astype(np.int64)
        h = _hash01(key, seed)
        val = h < val_fraction
        if val_fraction > 0 and not val.any():
            # Tiny datasets: hold out the scene with the smallest hash, if another remains.
            uniq = np.unique(key)
            if len(uniq) >= 2:
                val = key == key[np.argmin(h)]
        if val.all():
            val[:] = False
        return self.subset(~val), self.subset(val)

    def num_scenes(self) -> int:
        return int(np.unique(self.source.astype(np.int64) * 1_000_003 + self.scene).size)


def interaction_mask(
    index: WindowIndex,
    features: FeatureConfig,
    brake_mps: float = 3.0,
    lateral_m: float = 1.5,
    horizon_s: float = 3.0,
) -> np.ndarray:
    """(W,) bool: windows whose centre agent, within `horizon_s` after t0, slows down by at
    least `brake_mps` or moves sideways (in its t0 frame) by at least `lateral_m`.

    These are the rare windows that decide closed-loop safety (following a braking car, lane
    changes); in highway data most windows are steady cruising. Each scene is read once."""
    W = len(index)
    out = np.zeros(W, bool)
    if W == 0:
        return out
    k = max(1, round(horizon_s / features.dt))
    keys = index.source.astype(np.int64) * 1_000_003 + index.scene.astype(np.int64)
    for key in np.unique(keys):
        rows = np.nonzero(keys == key)[0]
        src, si = int(index.source[rows[0]]), int(index.scene[rows[0]])
        tr = index.sources[src].dataset[si].tracks
        T = tr.num_steps
        a, t0 = index.centre[rows].astype(np.int64), index.t0[rows].astype(np.int64)
        span = np.minimum(t0[:, None] + np.arange(1, k + 1)[None, :], T - 1)  # (w, k)
        ok = tr.valid[a[:, None], span]  # (w, k)
        v0 = tr.speed[a, t0]
        slow = np.where(ok, v0[:, None] - tr.speed[a[:, None], span], 0.0).max(axis=1)
        h = tr.heading[a, t0]
        d = tr.xy[a[:, None], span] - tr.xy[a, t0][:, None, :]  # (w, k, 2)
        lat = np.abs(-np.sin(h)[:, None] * d[..., 0] + np.cos(h)[:, None] * d[..., 1])
        lat = np.where(ok, lat, 0.0).max(axis=1)
        out[rows] = (slow >= brake_mps) | (lat >= lateral_m)
    return out


def oversample(index: WindowIndex, mask: np.ndarray, factor: int) -> WindowIndex:
    """`index` with the rows in `mask` repeated `factor` times in all (appended, so the
    order stays deterministic and resumable). factor 1 returns `index` unchanged."""
    if factor < 1:
        raise WindowError(f"oversample factor must be >= 1, got {factor}")
    if factor == 1 or not mask.any():
        return index
    extra = np.tile(np.nonzero(mask)[0], factor - 1)
    return index.subset(np.concatenate([np.arange(len(index)), extra]))  # rows, in this order


def _hash01(key: np.ndarray, seed: int) -> np.ndarray:
    """A splitmix64 hash of (key, seed) mapped to [0, 1): stable across runs and machines."""
    with np.errstate(over="ignore"):
        z = key.astype(np.uint64) + np.uint64(seed & 0xFFFFFFFF) * np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def _check_dt(ds: Any, features: FeatureConfig, where: str) -> None:
    info = getattr(ds, "info", None)
    dt = info.get("dt") if isinstance(info, dict) else getattr(info, "dt", None)
    if dt is not None and abs(float(dt) - features.dt) > 1e-6:
        raise WindowError(
            f"{where}: dataset dt={dt} does not match features.dt={features.dt} "
            "(the model's feature config / checkpoint)"
        )


def _centre_mask(src: Source, i: int, valid: np.ndarray, good: np.ndarray, ds: Any) -> np.ndarray:
    A = valid.shape[0]
    if callable(src.centre):
        return np.asarray(src.centre(i, valid, good), bool).reshape(A)
    if src.centre == "all":
        return np.ones(A, bool)
    if src.centre == "good":
        return good
    if src.centre == "ego":
        ego = _scene_ego(ds, i)
        out = np.zeros(A, bool)
        out[ego] = True
        return out
    raise WindowError(
        f"Source.centre must be 'all', 'good', 'ego' or a callable, got {src.centre!r}"
    )


def _scene_ego(ds: Any, i: int) -> int:
    index = getattr(ds, "index", None)  # motionlm.dataset.SceneIndex, or a dict of arrays
    ego = index.get("ego") if isinstance(index, dict) else getattr(index, "ego", None)
    if ego is not None:
        return int(np.asarray(ego)[i])
    return int(ds[i].ego)


def check_good_labels(labels: Sequence[str]) -> tuple[str, ...]:
    bad = [x for x in labels if x not in DRIVER_LABELS]
    if bad:
        raise WindowError(f"good_labels: unknown driver label {bad[0]!r}; known: {DRIVER_LABELS}")
    return tuple(labels)


# ----------------------------------------------------------------------------- batches


def encode_batch(tokenizer: Any, batch: dict[str, torch.Tensor], num_modeled: int) -> None:
    """Add `tokens`, `token_valid` (B, A, T) to a batch of stacked windows (in place)."""
    from motionlm.tokenizer import StartState

    A = num_modeled
    start = StartState(
        xy=batch["start_xy"][:, :A].float(),
        heading=batch["start_heading"][:, :A].float(),
        prev_xy=batch["prev_xy"][:, :A].float(),
    )
    with torch.no_grad():
        enc = tokenizer.encode(batch["future_xy"].float(), batch["future_valid"].bool(), start)
    batch["tokens"] = enc.tokens
    batch["token_valid"] = enc.valid & batch["start_valid"][:, :A, None]
    batch["token_clipped"] = enc.clipped


def drop_history(w: Window) -> Window:
    """The window with the centre agent's (slot 0) past removed: only its state at t0 stays
    (position, heading, velocity), so its future must come from that state and the scene."""
    feat, valid = w.agent_feat.copy(), w.agent_valid.copy()
    feat[0, :-1] = 0.0
    valid[0, :-1] = False
    return dataclasses.replace(w, agent_feat=feat, agent_valid=valid)


@dataclass(frozen=True)
class PerturbConfig:
    """Trajectory perturbation of training windows (see `perturb_centre`): a fixed hash of
    (row, seed) picks `share` of the rows and draws the lateral offset and yaw uniformly in
    [-lateral_m, lateral_m] and [-yaw_rad, yaw_rad]."""

    share: float = 0.0
    lateral_m: float = 1.0
    yaw_rad: float = 0.03
    blend_s: float = 2.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.share <= 1.0:
            raise WindowError(f"perturb share must be in [0, 1], got {self.share}")
        if self.lateral_m < 0 or self.yaw_rad < 0 or not self.blend_s > 0:
            raise WindowError(
                "perturb lateral_m and yaw_rad must be >= 0 and blend_s > 0, got "
                f"{self.lateral_m}, {self.yaw_rad}, {self.blend_s}"
            )


def _rigid(xy: np.ndarray, lateral: float, yaw: float) -> np.ndarray:
    """(..., 2) points of the window frame -> the frame of the pose (0, lateral, yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = xy[..., 0], xy[..., 1] - lateral
    return np.stack([c * x + s * y, -s * x + c * y], axis=-1).astype(xy.dtype)


def _rotate(v: np.ndarray, yaw: float) -> np.ndarray:
    """(..., 2) directions / velocities of the window frame -> the frame rotated by yaw."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1).astype(
        v.dtype
    )


def perturb_centre(
    w: Window, lateral: float, yaw: float, blend_s: float, token_dt: float
) -> Window:
    """The window as if the centre agent stood `lateral` m to the left of its logged pose,
    turned by `yaw` rad, with a target future that steers back onto its logged path within
    `blend_s` s (ChauffeurNet's trajectory perturbation, for recovering from drift).

    The window frame stays the centre agent's (perturbed) pose, as in closed loop: its own
    history, current state and start delta are unchanged, and everything else (the other
    agents' histories and futures, the map) is moved by the inverse of the perturbation. Its
    future target is its logged future in that frame plus an offset that is the whole
    perturbation at t0 and fades out with a smoothstep by `blend_s`."""
    if lateral == 0.0 and yaw == 0.0:
        return w
    af = w.agent_feat.copy()
    others = np.arange(af.shape[0]) > 0
    af[others, :, 0:2] = _rigid(af[others, :, 0:2], lateral, yaw)
    af[others, :, 2:4] = _rotate(af[others, :, 2:4], yaw)
    af[others, :, 4:6] = _rotate(af[others, :, 4:6], yaw)
    af[~w.agent_valid] = 0.0
    mf = w.map_feat.copy()
    mf[..., 0:2] = _rigid(mf[..., 0:2], lateral, yaw)
    mf[..., 2:4] = _rotate(mf[..., 2:4], yaw)
    mf[~w.map_valid] = 0.0
    sxy, sh, pxy = w.start_xy.copy(), w.start_heading.copy(), w.prev_xy.copy()
    sxy[1:] = _rigid(sxy[1:], lateral, yaw)
    pxy[1:] = _rigid(pxy[1:], lateral, yaw)
    sh[1:] = wrap_angle(sh[1:] - yaw)
    fut = _rigid(w.future_xy, lateral, yaw)  # every modeled agent's logged future, new frame
    fh = wrap_angle(w.future_heading - yaw).astype(w.future_heading.dtype)
    # Centre agent: in the new frame its logged path is fut[0]; the perturbed agent's own
    # frame maps that path back to where the unperturbed agent would have been relative to it:
    # w.future_xy[0] (the offset is the full perturbation at t0), blended onto fut[0].
    T = fut.shape[1]
    u = np.clip(token_dt * np.arange(1, T + 1) / max(blend_s, 1e-6), 0.0, 1.0)
    keep = (3 * u**2 - 2 * u**3)[:, None]  # (T, 1) smoothstep: 0 at t0, 1 from blend_s on
    fut[0] = (keep * fut[0] + (1 - keep) * w.future_xy[0]).astype(fut.dtype)
    fh[0] = wrap_angle(keep[:, 0] * fh[0] + (1 - keep[:, 0]) * w.future_heading[0])
    fut[~w.future_valid] = 0.0
    return dataclasses.replace(
        w,
        agent_feat=af,
        map_feat=mf,
        start_xy=sxy.astype(w.start_xy.dtype),
        start_heading=sh.astype(w.start_heading.dtype),
        prev_xy=pxy.astype(w.prev_xy.dtype),
        future_xy=fut,
        future_heading=fh,
    )


class WindowData(torch.utils.data.Dataset):
    """Map-style dataset whose items are whole batches: `data[[i, j, ...]] -> batch dict`."""

    def __init__(
        self,
        index: WindowIndex,
        features: FeatureConfig,
        tokenizer: Any | None = None,
        cache_scenes: int = 16,
        ego_history_dropout: float = 0.0,
        seed: int = 0,
        perturb: PerturbConfig | None = None,
    ) -> None:
        if not 0.0 <= ego_history_dropout < 1.0:
            raise WindowError(f"ego_history_dropout must be in [0, 1), got {ego_history_dropout}")
        self.perturb = perturb if perturb is not None and perturb.share > 0 else None
        self.index = index
        self.features = features
        self.tokenizer = tokenizer  # None: the caller tokenises (encode_batch in the main process)
        self.cache_scenes = cache_scenes
        # Share of rows whose centre agent keeps only its current state (ChauffeurNet's past
        # motion dropout): which rows is a fixed hash of (row, seed), so a resumed run drops
        # the same ones.
        self.ego_history_dropout = float(ego_history_dropout)
        self.seed = int(seed)
        self._cache: OrderedDict[tuple[int, int], Scene] = OrderedDict()

    def __len__(self) -> int:
        return len(self.index)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cache"] = OrderedDict()  # workers start with an empty cache
        return state

    def scene(self, source: int, i: int) -> Scene:
        key = (source, i)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        scene = self.index.sources[source].dataset[i]
        self._cache[key] = scene
        while len(self._cache) > self.cache_scenes:
            self._cache.popitem(last=False)
        return scene

    def windows(self, rows: Sequence[int]) -> dict[str, np.ndarray]:
        """Cut and stack the windows of the given rows (each scene read once)."""
        rows = np.asarray(rows, dtype=np.int64)
        ix = self.index
        # Read each distinct scene once, in first-use order.
        keys = ix.source[rows].astype(np.int64) * 1_000_003 + ix.scene[rows]
        out = []
        scenes: dict[int, Scene] = {}
        for r, key in zip(rows.tolist(), keys.tolist()):
            sc = scenes.get(key)
            if sc is None:
                sc = scenes[key] = self.scene(int(ix.source[r]), int(ix.scene[r]))
            out.append(make_window(sc, int(ix.t0[r]), int(ix.centre[r]), self.features))
        if self.perturb is not None:
            p, dt = self.perturb, self.features.token_dt
            pick = _hash01(rows, self.seed + 4243) < p.share  # (len(rows),)
            lat = p.lateral_m * (2 * _hash01(rows, self.seed + 4253) - 1)
            yaw = p.yaw_rad * (2 * _hash01(rows, self.seed + 4259) - 1)
            out = [
                perturb_centre(w, float(a), float(b), p.blend_s, dt) if k else w
                for w, k, a, b in zip(out, pick.tolist(), lat, yaw)
            ]
        if self.ego_history_dropout > 0:
            drop = _hash01(rows, self.seed + 7919) < self.ego_history_dropout  # (len(rows),)
            out = [drop_history(w) if d else w for w, d in zip(out, drop.tolist())]
        return stack_windows(out)

    def __getitem__(self, rows: Sequence[int]) -> dict[str, torch.Tensor]:
        batch = {k: torch.from_numpy(v) for k, v in self.windows(rows).items()}
        batch["row"] = torch.as_tensor(np.asarray(rows, dtype=np.int64))
        if self.tokenizer is not None:
            encode_batch(self.tokenizer, batch, self.features.num_modeled)
        return batch


class StepBatchSampler(torch.utils.data.Sampler[list[int]]):
    """Infinite, resumable, rank-sharded batches of sample indices.

    The stream is perm(seed + 0) ++ perm(seed + 1) ++ ... over `num_samples`; global step k is
    stream[k * batch_size : (k + 1) * batch_size], and this rank gets its contiguous share
    (batch_size // world_size samples). `start_step` skips the first steps exactly.
    """

    def __init__(
        self,
        num_samples: int,
        batch_size: int,
        seed: int,
        start_step: int = 0,
        rank: int = 0,
        world_size: int = 1,
        max_steps: int | None = None,
    ) -> None:
        if num_samples < 1:
            raise WindowError("StepBatchSampler: no samples")
        if batch_size % world_size:
            raise WindowError(
                f"batch_size={batch_size} must be divisible by the world size {world_size}"
            )
        self.n, self.batch_size, self.seed = num_samples, batch_size, seed
        self.start_step, self.rank, self.world = start_step, rank, world_size
        self.max_steps = max_steps
        self.per_rank = batch_size // world_size

    def epoch_of(self, step: int) -> int:
        return (step * self.batch_size) // self.n

    def _perm(self, epoch: int) -> np.ndarray:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        return torch.randperm(self.n, generator=g).numpy()

    def batch_at(self, step: int) -> list[int]:
        """The global batch of `step` (all ranks)."""
        lo, hi = step * self.batch_size, (step + 1) * self.batch_size
        out: list[np.ndarray] = []
        pos = lo
        while pos < hi:
            epoch, off = divmod(pos, self.n)
            take = min(hi - pos, self.n - off)
            out.append(self._perm(epoch)[off : off + take])
            pos += take
        return np.concatenate(out).tolist()

    def __iter__(self) -> Iterator[list[int]]:
        step = self.start_step
        cached_epoch, perm = -1, np.zeros(0, np.int64)
        lo_r = self.rank * self.per_rank
        while self.max_steps is None or step < self.max_steps:
            lo = step * self.batch_size + lo_r
            idx = []
            for pos in range(lo, lo + self.per_rank):
                epoch, off = divmod(pos, self.n)
                if epoch != cached_epoch:
                    cached_epoch, perm = epoch, self._perm(epoch)
                idx.append(int(perm[off]))
            yield idx
            step += 1

    def __len__(self) -> int:
        if self.max_steps is None:
            raise TypeError("infinite sampler")
        return max(self.max_steps - self.start_step, 0)


def make_loader(
    data: WindowData,
    sampler: torch.utils.data.Sampler[list[int]],
    num_workers: int = 1,
    prefetch_factor: int = 4,
) -> torch.utils.data.DataLoader:
    """A DataLoader whose items are whole batches (the sampler yields index lists)."""
    kwargs: dict[str, Any] = {}
    if num_workers > 0:
        kwargs.update(
            persistent_workers=True,
            prefetch_factor=prefetch_factor,
            multiprocessing_context=_mp_context(),
        )
    return torch.utils.data.DataLoader(
        data,
        batch_size=None,
        sampler=sampler,
        num_workers=num_workers,
        collate_fn=_identity,
        # Own generator: creating the iterator must not consume the global torch RNG,
        # so a resumed run's dropout stream equals an uninterrupted run's.
        generator=torch.Generator().manual_seed(0),
        **kwargs,
    )


def _identity(x: Any) -> Any:
    return x


def _mp_context() -> str:
    # fork is cheapest on Linux; forkserver elsewhere (fork is unsafe after threads on macOS).
    return "fork" if os.name == "posix" and hasattr(os, "fork") else "spawn"


def open_sources(
    data_dirs: Sequence[str | os.PathLike],
    centre: str,
    good_labels: tuple[str, ...],
    good_driving: GoodDrivingConfig | None = None,
):
    """Sources for directories (imports motionlm.dataset lazily)."""
    from motionlm.dataset import Dataset

    out = []
    for d in data_dirs:
        p = Path(d)
        if not p.is_dir():
            raise WindowError(f"data directory {p} does not exist")
        out.append(
            Source(
                Dataset(p),
                centre=centre,
                good_labels=good_labels,
                name=str(p),
                good_driving=good_driving,
            )
        )
    return out
