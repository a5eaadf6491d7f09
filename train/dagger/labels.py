"""DAgger labels on disk and as training windows.

RUN/rounds/NNN/labels.safetensors (`save_labels` / `load_labels`): per labelled state the
scene index into the round's dataset, the t0 step, the expert future xy / heading / speed at
10 Hz in the world frame over the label horizon and its valid mask, with provenance (round,
seed, step, reason index); the JSON metadata key "labels" holds format, version, horizon,
reasons and seeds, and with a condition suite the condition of each scene ("conditions",
parallel to "seeds") and a per-label "condition" index into "condition_names".
`LabelledWindows` serves a round to the training data pipeline: each item
is the labelled scene (`labelled_scene`) whose ego future is the expert's.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from motionlm.scene import AgentTracks, Scene
from motionlm.train.dagger.config import DaggerError
from motionlm.train.dagger.rollouts import RolloutLog

LABELS_FILE = "labels.safetensors"
LABELS_FORMAT = "motionlm-dagger-labels"
LABELS_VERSION = 1


def save_labels(
    path: Path,
    episodes: Sequence[RolloutLog],
    round_index: int,
    horizon: int,
    conditions: Sequence[str] | None = None,
) -> int:
    """Write labels.safetensors for a round; returns the number of labelled states.

    `conditions`: the condition name of each episode (a suite run), recorded in the metadata
    and as each label's "condition" index; None writes the file without them."""
    from safetensors.numpy import save_file

    rows = [(si, lab, ep.seed) for si, ep in enumerate(episodes) for lab in ep.labels]
    L = len(rows)
    xy = np.zeros((L, horizon, 2), np.float64)
    heading = np.zeros((L, horizon), np.float64)
    speed = np.zeros((L, horizon), np.float64)
    valid = np.zeros((L, horizon), bool)
    for j, (_, lab, _) in enumerate(rows):
        n = min(horizon, len(lab.xy))
        xy[j, :n], heading[j, :n], speed[j, :n], valid[j, :n] = (
            lab.xy[:n],
            lab.heading[:n],
            lab.speed[:n],
            True,
        )
    reasons = sorted({lab.reason for _, lab, _ in rows})
    tensors = {
        "scene": np.asarray([r[0] for r in rows], np.int32).reshape(L),
        "t0": np.asarray([r[1].step for r in rows], np.int32).reshape(L),
        "xy": xy,
        "heading": heading,
        "speed": speed,
        "valid": valid,
        "round": np.full(L, round_index, np.int32),
        "seed": np.asarray([r[2] for r in rows], np.int64).reshape(L),
        "step": np.asarray([r[1].step for r in rows], np.int32).reshape(L),
        "reason": np.asarray([reasons.index(r[1].reason) for r in rows], np.int32).reshape(L),
    }
    meta = {
        "format": LABELS_FORMAT,
        "version": LABELS_VERSION,
        "round": int(round_index),
        "horizon_steps": int(horizon),
        "frame": "world (highway-env, y down), steps t0+1..t0+S at 10 Hz",
        "reasons": reasons,
        "seeds": [int(ep.seed) for ep in episodes],
    }
    if conditions is not None:
        if len(conditions) != len(episodes):
            raise DaggerError(
                f"save_labels: {len(conditions)} conditions for {len(episodes)} episodes"
            )
        names = sorted(set(conditions))
        meta["conditions"] = [str(c) for c in conditions]
        meta["condition_names"] = names
        tensors["condition"] = np.asarray(
            [names.index(conditions[r[0]]) for r in rows], np.int32
        ).reshape(L)
    tmp = path.with_name(f".{path.name}.tmp")
    # One metadata key: safetensors writes several keys in hash order (bytes would vary).
    save_file(tensors, str(tmp), metadata={"labels": json.dumps(meta, sort_keys=True)})
    tmp.replace(path)
    return L


def load_labels(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays, metadata) of a labels.safetensors; checks the format."""
    from safetensors import safe_open

    p = Path(path)
    if not p.is_file():
        raise DaggerError(f"labels file {p} does not exist")
    try:
        with safe_open(str(p), framework="numpy") as f:
            try:
                meta = json.loads((f.metadata() or {})["labels"])
            except (KeyError, json.JSONDecodeError):
                meta = {}
            if not isinstance(meta, dict):
                meta = {}
            if meta.get("format") != LABELS_FORMAT or meta.get("version") != LABELS_VERSION:
                raise DaggerError(
                    f"labels file {p}: format {meta.get('format')!r} v{meta.get('version')}, "
                    f"expected {LABELS_FORMAT!r} v{LABELS_VERSION}"
                )
            arrays = {k: f.get_tensor(k) for k in f.keys()}
    except DaggerError:
        raise
    except Exception as e:  # safetensors raises its own error type for a damaged file
        raise DaggerError(f"labels file {p} is not a readable safetensors file: {e}") from e
    return arrays, meta


def labelled_scene(
    scene: Scene,
    t0: int,
    history_steps: int,
    xy: np.ndarray,  # (S, 2) world
    heading: np.ndarray,  # (S,)
    speed: np.ndarray,  # (S,)
    valid: np.ndarray,  # (S,) bool
) -> Scene:
    """The scene cropped to steps [t0 - H, t0 + S] with the ego's future replaced by the label.

    Step H of the result is the labelled state. Steps before the episode start are padded
    invalid; after t0 only the ego is valid (its expert continuation): the NPCs' logged
    futures reacted to the learner, not to the counterfactual expert, so they are masked
    and the loss falls on the ego slot only.
    """
    tr = scene.tracks
    H, S = int(history_steps), len(xy)
    A, T = tr.num_agents, tr.num_steps
    src = np.arange(t0 - H, t0 + 1)  # (H+1,) source steps of the history
    ok = (src >= 0) & (src < T)
    srcc = np.clip(src, 0, T - 1)
    n = H + 1 + S

    def crop(a: np.ndarray, fill: Any) -> np.ndarray:
        out = np.full((A, n, *a.shape[2:]), fill, dtype=a.dtype)
        out[:, : H + 1] = np.where(ok.reshape(1, -1, *([1] * (a.ndim - 2))), a[:, srcc], fill)
        return out

    e = scene.ego
    valid_c = crop(tr.valid, False)
    xy_c = crop(tr.xy, 0)
    hd_c = crop(tr.heading, 0)
    sp_c = crop(tr.speed, 0)
    cr_c = crop(tr.crashed, False)
    on_c = crop(tr.on_road, True)
    xy_c[e, H + 1 :] = np.where(valid[:, None], xy, 0)
    from motionlm.scene import wrap_angle

    hd_c[e, H + 1 :] = np.where(valid, wrap_angle(np.asarray(heading)), 0)
    sp_c[e, H + 1 :] = np.where(valid, speed, 0)
    valid_c[e, H + 1 :] = valid
    cr_c[e, H + 1 :] = False
    on_c[e, H + 1 :] = True
    tracks = AgentTracks(
        xy=xy_c.astype(tr.xy.dtype),
        heading=hd_c.astype(tr.heading.dtype),
        speed=sp_c.astype(tr.speed.dtype),
        valid=valid_c,
        crashed=cr_c,
        on_road=on_c,
        length=tr.length,
        width=tr.width,
        agent_type=tr.agent_type,
        driver=tr.driver,
        track_id=tr.track_id,
    )
    return scene.replace(scene_id=f"{scene.scene_id}-label-t{t0:04d}", tracks=tracks)


class LabelledWindows:
    """A DAgger round as a training source: item i = the labelled scene of label i.

    Duck-types `motionlm.dataset.Dataset` for `motionlm.train.data.Source(centre="ego")`:
    `len`, `ds[i] -> Scene` (cropped so the only window is the labelled state, see
    `labelled_scene`), `info` (dt) and `index` (ego per item).

        src = Source(LabelledWindows("runs/dagger/rounds/000", 10), centre="ego", window_t0=10)
    """

    def __init__(self, round_dir: str | Path, history_steps: int, cache: int = 8) -> None:
        from motionlm.dataset import Dataset

        self.root = Path(round_dir)
        self.scenes = Dataset(self.root)
        self.labels, self.meta = load_labels(self.root / LABELS_FILE)
        self.history_steps = int(history_steps)
        self.info = {"dt": float(self.scenes.info.get("dt", 0.1))}
        egos = np.asarray(self.scenes.index.ego)
        self.index = {"ego": egos[self.labels["scene"]] if len(self) else np.zeros(0, int)}
        self._cache: OrderedDict[int, Scene] = OrderedDict()
        self._cache_size = cache

    def __len__(self) -> int:
        return int(self.labels["scene"].shape[0])

    @property
    def fingerprint(self) -> str:
        """sha256 over the round's scenes (motionlm.dataset.fingerprint) and its labels file."""
        import hashlib

        h = hashlib.sha256(self.scenes.fingerprint.encode())
        h.update((self.root / LABELS_FILE).read_bytes())
        return h.hexdigest()

    def _scene(self, i: int) -> Scene:
        sc = self._cache.get(i)
        if sc is None:
            sc = self.scenes[i]
            self._cache[i] = sc
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return sc

    def __getitem__(self, j: int) -> Scene:
        lab = self.labels
        sc = self._scene(int(lab["scene"][j]))
        return labelled_scene(
            sc,
            int(lab["t0"][j]),
            self.history_steps,
            lab["xy"][j],
            lab["heading"][j],
            lab["speed"][j],
            lab["valid"][j],
        )

    def __getstate__(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["_cache"] = OrderedDict()
        return d


def num_labels(rdir: Path) -> int:
    """Labelled states of a round directory (0 without a readable labels file)."""
    try:
        arrays, _ = load_labels(rdir / LABELS_FILE)
    except DaggerError:
        return 0
    return int(arrays["scene"].shape[0])
