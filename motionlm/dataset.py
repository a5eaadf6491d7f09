"""On-disk scene datasets: safetensors shards + a validated `meta/info.json`.

    from motionlm.dataset import Dataset, write_dataset
    write_dataset("data/highway", scenes, info_extra={"collect": {...}}, shard_size=64)
    ds = Dataset("data/highway")
    len(ds), ds[3]                     # a motionlm.scene.Scene, trimmed to its true A and T
    ds.index.num_steps                 # (S,) per-scene arrays, no scene loaded
    ds.scene_good_agents(3)            # (A,) bool, motionlm.scene.good_agents
    w = DatasetWriter("data/womd", shard_size=64)   # incremental: w.add(scene) ..., w.close()
    composition(ds)                    # agents per type and role, polylines per map kind

    motionlm data info data/highway [--json]     # also checks every file's recorded size
    motionlm data verify data/highway [--json]   # every file's size and sha256; exit 1 if bad

Layout (self-contained per directory, so DAgger rounds `DIR/rounds/NNN/` open the same way):

    DIR/
      meta/info.json              format, schema_version, created_by, counts, dt, envs,
                                  drivers, crashes, offroad, seeds, shards[{file, scenes,
                                  sha256, bytes}], index{file, sha256}, extra
      meta/index.safetensors      per-scene small arrays (shard, row, num_agents, ...)
      shards/000000.safetensors   a block of scenes padded to [S, A_max, T_max, ...] and
                                  [S, M_max, P, ...], scene ids/envs in the metadata

Counts: `scenes`; `agents` (tracks over all scenes); `steps` (sum of scene lengths, the
ego's logged frames); `agent_steps` (valid agent-frames). `drivers`, `crashes.by_driver` and
`offroad.by_driver` count agents per driver label (an agent counts as crashed / off road if it
is at any valid step).

Reading is lazy: a shard is opened with `safe_open` (memory-mapped) and one scene is read
with `get_slice(name)[row]`; open handles are cached per process. Each shard's sha256 is
checked the first time this process opens it; a corrupted or truncated shard raises
DatasetError naming the file, other shards stay readable. Files are written to a temporary
name and renamed; info.json is written last, so a directory without it is not a dataset.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import stat
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from motionlm.config import atomic_write_text, os_error_text, read_json
from motionlm.scene import (
    AGENT_TYPES,
    DRIVER_LABELS,
    GOOD_DRIVERS,
    MAP_KINDS,
    ROLE_NAMES,
    SCHEMA_VERSION,
    AgentTracks,
    RoadMap,
    Scene,
    TrafficSignals,
    good_agents,
)

log = logging.getLogger(__name__)

FORMAT_NAME = "motionlm-scenes"
FORMAT_VERSION = 2  # bump on any change of the layout below; readers refuse other versions
READABLE_VERSIONS = (1, 2)  # (format_version == schema_version): 1 loads with v2 defaults
INFO_KEYS: tuple[str, ...] = (
    "format",
    "schema_version",
    "format_version",
    "created_by",
    "counts",
    "dt",
    "envs",
    "drivers",
    "crashes",
    "offroad",
    "seeds",
    "shards",
    "index",
    "extra",
)
META_KEY = "motionlm"  # the single safetensors metadata key (a JSON object)
COUNT_KEYS = ("scenes", "agents", "steps", "agent_steps")
SHARD_KEYS = ("file", "scenes", "sha256", "bytes")

# Shard tensors: name -> (scene field path, padded axes after S)
_TRACK_FIELDS = (
    "xy",
    "heading",
    "speed",
    "valid",
    "crashed",
    "on_road",
    "length",
    "width",
    "agent_type",
    "driver",
    "track_id",
    "role",
)
_MAP_FIELDS = ("points", "valid", "kind", "speed_limit", "feature_id", "subtype")
_V2_FIELDS = ("tracks.role", "road.feature_id", "road.subtype")  # absent from version 1 shards
_INDEX_FIELDS = (
    "shard",
    "row",
    "num_agents",
    "num_steps",
    "num_polylines",
    "ego",
    "seed",
    "ego_crashed",
    "num_crashed",
    "num_offroad",
    "num_good",
)


class DatasetError(ValueError):
    """A dataset file is missing, corrupted or inconsistent. The message names the file."""


# --------------------------------------------------------------------------- index


@dataclass(frozen=True)
class SceneIndex:
    """Per-scene small arrays, read from meta/index.safetensors (no scene is loaded)."""

    scene_id: np.ndarray  # (S,) str
    env: np.ndarray  # (S,) str
    shard: np.ndarray  # (S,) int32, index into info["shards"]
    row: np.ndarray  # (S,) int32, row inside the shard
    num_agents: np.ndarray  # (S,) int32
    num_steps: np.ndarray  # (S,) int32
    num_polylines: np.ndarray  # (S,) int32
    ego: np.ndarray  # (S,) int32
    seed: np.ndarray  # (S,) int64
    ego_crashed: np.ndarray  # (S,) bool
    num_crashed: np.ndarray  # (S,) int32 agents that crash at some step
    num_offroad: np.ndarray  # (S,) int32 agents off road at some step
    num_good: np.ndarray  # (S,) int32 good_agents() with the default GOOD_DRIVERS

    def __len__(self) -> int:
        return int(self.shard.shape[0])

    def __getitem__(self, name: str) -> np.ndarray:
        return getattr(self, name)


def _scene_stats(sc: Scene) -> dict[str, Any]:
    tr = sc.tracks
    crashed = (tr.crashed & tr.valid).any(axis=1)  # (A,)
    offroad = (~tr.on_road & tr.valid).any(axis=1)  # (A,)
    return {
        "num_agents": tr.num_agents,
        "num_steps": tr.num_steps,
        "num_polylines": sc.road.num_polylines,
        "ego": int(sc.ego),
        "seed": int(sc.seed),
        "ego_crashed": bool(crashed[sc.ego]),
        "num_crashed": int(crashed.sum()),
        "num_offroad": int(offroad.sum()),
        "num_good": int(good_agents(sc).sum()),
        "crashed": crashed,
        "offroad": offroad,
    }


# --------------------------------------------------------------------------- writing


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def fingerprint(info: dict[str, Any]) -> str:
    """sha256 over the index's and every shard's sha256, in shard order (hex, 64 chars).

    Derived from meta/info.json alone (no file is read), so every dataset has one, also those
    written before the key existed: two directories with the same fingerprint hold the same
    bytes, which tells a data difference from an arithmetic one when a run is not reproduced.
    """
    h = hashlib.sha256(str(info["index"]["sha256"]).encode())
    for sh in info["shards"]:
        h.update(str(sh["sha256"]).encode())
    return h.hexdigest()


def _atomic_save(tensors: dict[str, np.ndarray], metadata: dict[str, Any], path: Path) -> None:
    """Save with all metadata in ONE key: safetensors orders several metadata keys by a hash
    map, which differs between processes and would make identical data differ in bytes."""
    from safetensors.numpy import save_file

    metadata = {META_KEY: json.dumps(metadata, sort_keys=True)}

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        save_file(tensors, str(tmp), metadata=metadata)
        os.chmod(tmp, 0o644)  # safetensors writes 0600; datasets are shared read-only data
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _pad_stack(arrs: list[np.ndarray], shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    out = np.zeros((len(arrs), *shape), dtype=dtype)
    for i, a in enumerate(arrs):
        out[(i, *tuple(slice(0, n) for n in a.shape))] = a
    return out


def _shard_tensors(scenes: list[Scene]) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    A = max(s.tracks.num_agents for s in scenes)
    T = max(s.tracks.num_steps for s in scenes)
    M = max(s.road.num_polylines for s in scenes)
    P = max(s.road.points.shape[1] for s in scenes)
    out: dict[str, np.ndarray] = {}
    for name in _TRACK_FIELDS:
        arrs = [np.asarray(getattr(s.tracks, name)) for s in scenes]
        a0 = arrs[0]
        dims = (A, T, 2) if name == "xy" else (A, T) if a0.ndim == 2 else (A,)
        dtype = {"f": np.float32, "b": np.bool_}.get(a0.dtype.kind, a0.dtype)
        if name == "track_id":
            dtype = np.int32
        elif name in ("agent_type", "driver"):
            dtype = np.int8
        elif name == "role":
            dtype = np.uint8
        out[f"tracks.{name}"] = _pad_stack(arrs, dims, dtype)
    for name in _MAP_FIELDS:
        arrs = [np.asarray(getattr(s.road, name)) for s in scenes]
        dims = (M, P, 2) if name == "points" else (M, P) if name == "valid" else (M,)
        dtype = {
            "points": np.float32,
            "valid": np.bool_,
            "kind": np.int8,
            "feature_id": np.int64,
            "subtype": np.int8,
        }.get(name, np.float32)
        out[f"road.{name}"] = _pad_stack(arrs, dims, dtype)
    # Traffic signals: (S, Q_max) lane ids / stop points, (S, Q_max, T) states; Q per scene.
    sigs = [s.signals for s in scenes]
    Q = max((g.num_signals for g in sigs if g is not None), default=0)
    out["signals.lane_id"] = _pad_stack(
        [g.lane_id if g is not None else np.zeros(0, np.int64) for g in sigs], (Q,), np.int64
    )
    out["signals.stop_xy"] = _pad_stack(
        [g.stop_xy if g is not None else np.zeros((0, 2), np.float32) for g in sigs],
        (Q, 2),
        np.float32,
    )
    out["signals.state"] = _pad_stack(
        [g.state if g is not None else np.zeros((0, 0), np.int8) for g in sigs], (Q, T), np.int8
    )
    out["num_signals"] = np.array(
        [g.num_signals if g is not None else -1 for g in sigs], np.int32
    )  # -1: the scene has no signal record (None), 0: an empty one
    out["current_step"] = np.array([s.current_step for s in scenes], np.int32)
    out["num_agents"] = np.array([s.tracks.num_agents for s in scenes], np.int32)
    out["num_steps"] = np.array([s.tracks.num_steps for s in scenes], np.int32)
    out["num_polylines"] = np.array([s.road.num_polylines for s in scenes], np.int32)
    out["num_points"] = np.array([s.road.points.shape[1] for s in scenes], np.int32)
    out["ego"] = np.array([s.ego for s in scenes], np.int32)
    out["seed"] = np.array([s.seed for s in scenes], np.int64)
    out["dt"] = np.array([s.dt for s in scenes], np.float64)
    meta = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "schema_version": SCHEMA_VERSION,
        "scene_ids": [s.scene_id for s in scenes],
        "envs": [s.env for s in scenes],
    }
    return out, meta


def _version() -> str:
    from motionlm import __version__

    return f"motionlm {__version__}"


def _scene_row(sc: Scene) -> dict[str, Any]:
    """What the index and info.json need of one scene, JSON-ready (a resumed writer reloads
    the rows of the shards already on disk instead of their scenes)."""
    st = _scene_stats(sc)
    tr = sc.tracks
    n = len(DRIVER_LABELS)
    row = {k: st[k] for k in _INDEX_FIELDS[2:]}
    row.update(
        scene_id=sc.scene_id,
        env=sc.env,
        dt=float(sc.dt),
        agent_steps=int(tr.valid.sum()),
        drivers=np.bincount(tr.driver, minlength=n).tolist(),
        crashed_by=np.bincount(tr.driver[st["crashed"]], minlength=n).tolist(),
        offroad_by=np.bincount(tr.driver[st["offroad"]], minlength=n).tolist(),
        ego_offroad=bool(st["offroad"][sc.ego]),
    )
    return row


@dataclass(frozen=True)
class WrittenShard:
    """One shard file on disk: its info.json entry and the rows of its scenes."""

    index: int  # position in info["shards"]
    entry: dict[str, Any]  # {file, scenes, sha256, bytes}
    rows: list[dict[str, Any]]  # `_scene_row` per scene, in row order


class DatasetWriter:
    """A dataset written incrementally: `add(scene)` fills shards of `shard_size` scenes and
    writes each as it fills (memory holds one shard), `close()` writes the index and
    meta/info.json. `write_dataset` is this writer over an iterable.

        w = DatasetWriter("data/x", shard_size=64)
        for sc in scenes:
            w.add(sc)               # a WrittenShard when this scene completed one, else None
        w.close(info_extra={...})   # -> Path; raises DatasetError when no scene was added

    `adopt(shard)` takes a shard a previous run left on disk (its entry and rows, as `add`
    returned them), so a stopped conversion resumes without rewriting it. Opening a writer on
    a directory that holds a dataset deletes its meta/info.json first (only with `overwrite`):
    the directory stops being a dataset before any shard changes.
    """

    def __init__(
        self,
        out_dir: str | os.PathLike,
        shard_size: int = 64,
        overwrite: bool = False,
        validate: bool = True,
        info_extra: dict[str, Any] | None = None,
    ) -> None:
        self.root = Path(out_dir)
        self.info_path = self.root / "meta" / "info.json"
        if self.info_path.exists() and not overwrite:
            raise DatasetError(
                f"{self.info_path} exists: refusing to overwrite a dataset (overwrite=True)"
            )
        if shard_size < 1:
            raise DatasetError(f"write_dataset: shard_size must be >= 1, got {shard_size}")
        if info_extra is not None:
            json.dumps(info_extra)  # fail early if not JSON-ready
        self.shard_size = int(shard_size)
        self.validate = bool(validate)
        self.info_extra = info_extra
        self.shards: list[dict[str, Any]] = []
        self.rows: list[dict[str, Any]] = []
        self._shard_of: list[int] = []  # per row: its shard
        self._buf: list[Scene] = []
        self._buf_rows: list[dict[str, Any]] = []
        self._seen: set[str] = set()
        if self.info_path.exists():  # overwrite: no longer a dataset before any shard changes
            self.info_path.unlink()
        (self.root / "shards").mkdir(parents=True, exist_ok=True)

    @property
    def num_scenes(self) -> int:
        """Scenes added so far (written or buffered)."""
        return len(self.rows) + len(self._buf)

    @property
    def pending(self) -> int:
        """Scenes added but not yet in a shard file."""
        return len(self._buf)

    def add(self, sc: Scene) -> WrittenShard | None:
        if self.validate:
            sc.validate()
        if sc.scene_id in self._seen:
            raise DatasetError(f"write_dataset: duplicate scene_id {sc.scene_id!r}")
        self._seen.add(sc.scene_id)
        self._buf.append(sc)
        self._buf_rows.append(_scene_row(sc))
        return self.flush() if len(self._buf) >= self.shard_size else None

    def flush(self) -> WrittenShard | None:
        """Write the buffered scenes as the next shard (none buffered: None)."""
        if not self._buf:
            return None
        k = len(self.shards)
        rel = f"shards/{k:06d}.safetensors"
        tensors, meta = _shard_tensors(self._buf)
        _atomic_save(tensors, meta, self.root / rel)
        entry = {
            "file": rel,
            "scenes": len(self._buf),
            "sha256": _sha256(self.root / rel),
            "bytes": (self.root / rel).stat().st_size,
        }
        done = WrittenShard(k, entry, list(self._buf_rows))
        self._append(done)
        self._buf.clear()
        self._buf_rows.clear()
        return done

    def adopt(self, shard: WrittenShard) -> None:
        """Take a shard already on disk (a resumed run): it must be the next one, in order."""
        if self._buf:
            raise DatasetError("DatasetWriter.adopt: scenes are buffered; adopt shards first")
        want = f"shards/{len(self.shards):06d}.safetensors"
        if shard.index != len(self.shards) or shard.entry["file"] != want:
            raise DatasetError(
                f"DatasetWriter.adopt: shard {shard.entry['file']} is not the next one ({want})"
            )
        for r in shard.rows:
            if r["scene_id"] in self._seen:
                raise DatasetError(f"write_dataset: duplicate scene_id {r['scene_id']!r}")
            self._seen.add(r["scene_id"])
        self._append(shard)

    def _append(self, shard: WrittenShard) -> None:
        self.shards.append(dict(shard.entry))
        self.rows.extend(shard.rows)
        self._shard_of.extend([shard.index] * len(shard.rows))

    def close(self, info_extra: dict[str, Any] | None = None) -> Path:
        """Write the last shard, the index and meta/info.json (`info_extra`, else the one given
        to the constructor, as info["extra"]); returns the directory."""
        extra = self.info_extra if info_extra is None else info_extra
        if extra is not None:
            json.dumps(extra)
        self.flush()
        root, rows = self.root, self.rows
        if not rows:
            raise DatasetError(f"write_dataset: no scenes to write to {root}")
        dts = {float(r["dt"]) for r in rows}
        if len(dts) != 1:
            raise DatasetError(f"write_dataset: scenes have different dt values {sorted(dts)}")
        S = len(rows)
        idx: dict[str, list[Any]] = {"shard": list(self._shard_of), "row": []}
        for sh in self.shards:
            idx["row"].extend(range(int(sh["scenes"])))
        for k in _INDEX_FIELDS[2:]:
            idx[k] = [r[k] for r in rows]
        index_tensors = {
            k: np.asarray(
                v, np.int64 if k == "seed" else np.bool_ if k == "ego_crashed" else np.int32
            )
            for k, v in idx.items()
        }
        for k, v in index_tensors.items():
            if v.shape != (S,):
                raise DatasetError(
                    f"write_dataset: index field {k} has shape {v.shape}, want ({S},)"
                )
        ids = [r["scene_id"] for r in rows]
        envs_list = [r["env"] for r in rows]
        envs: dict[str, int] = {}
        for e in envs_list:
            envs[e] = envs.get(e, 0) + 1
        counts = {
            "scenes": S,
            "agents": sum(int(r["num_agents"]) for r in rows),
            "steps": sum(int(r["num_steps"]) for r in rows),
            "agent_steps": sum(int(r["agent_steps"]) for r in rows),
        }

        def by_driver(key: str) -> dict[str, int]:
            tot = np.sum([r[key] for r in rows], axis=0, dtype=np.int64)
            return {lab: int(tot[j]) for j, lab in enumerate(DRIVER_LABELS)}

        drivers, crash_by, off_by = (
            by_driver("drivers"),
            by_driver("crashed_by"),
            by_driver("offroad_by"),
        )
        index_rel = "meta/index.safetensors"
        _atomic_save(index_tensors, {"scene_ids": ids, "envs": envs_list}, root / index_rel)
        info = {
            "format": FORMAT_NAME,
            "schema_version": SCHEMA_VERSION,
            "format_version": FORMAT_VERSION,
            "created_by": _version(),
            "counts": counts,
            "dt": dts.pop(),
            "envs": dict(sorted(envs.items())),
            "drivers": drivers,
            "crashes": {
                "agents": sum(crash_by.values()),
                "ego": sum(int(r["ego_crashed"]) for r in rows),
                "by_driver": crash_by,
            },
            "offroad": {
                "agents": sum(off_by.values()),
                "ego": sum(int(r["ego_offroad"]) for r in rows),
                "by_driver": off_by,
            },
            "seeds": [int(r["seed"]) for r in rows],
            "shards": self.shards,
            "index": {"file": index_rel, "sha256": _sha256(root / index_rel)},
            "extra": extra or {},
        }
        keep = {root / sh["file"] for sh in self.shards}
        for stale in (root / "shards").glob("*.safetensors"):  # left by an overwritten dataset
            if stale not in keep:
                stale.unlink()
        atomic_write_text(self.info_path, json.dumps(info, indent=1, sort_keys=False) + "\n")
        log.info("wrote %d scenes in %d shards to %s", S, len(self.shards), root)
        return root


def write_dataset(
    out_dir: str | os.PathLike,
    scenes_iter: Iterable[Scene],
    info_extra: dict[str, Any] | None = None,
    shard_size: int = 64,
    overwrite: bool = False,
    validate: bool = True,
) -> Path:
    """Write scenes (any iterable, consumed once, in order) as a dataset; returns the dir.

    Shards hold `shard_size` scenes each. `info_extra` (JSON-ready) is stored as
    info["extra"] (e.g. the collect config). Refuses an existing dataset unless `overwrite`.
    Output bytes depend only on the scenes and `info_extra` (no timestamps).
    """
    w = DatasetWriter(out_dir, shard_size, overwrite, validate, info_extra)
    for sc in scenes_iter:
        w.add(sc)
    return w.close()


# --------------------------------------------------------------------------- reading


def _check_keys(d: Any, keys: tuple[str, ...], where: str, path: Path) -> None:
    if not isinstance(d, dict):
        what = f"key {where.rstrip('.')!r}" if where else "the top level"
        raise DatasetError(f"{path}: {what} must be a JSON object, got {type(d).__name__}")
    missing = [k for k in keys if k not in d]
    if missing:
        raise DatasetError(f"{path}: missing key {where}{missing[0]!r}")
    unknown = sorted(set(d) - set(keys))
    if unknown:
        raise DatasetError(f"{path}: unknown key {where}{unknown[0]!r}")


def load_info(root: str | os.PathLike) -> dict[str, Any]:
    """Read and validate DIR/meta/info.json; DatasetError names the file and key."""
    path = Path(root) / "meta" / "info.json"
    if not path.exists():
        raise DatasetError(f"{path} not found: {Path(root)} is not a motionlm dataset")
    info = read_json(path, "dataset info", DatasetError)
    _check_keys(info, INFO_KEYS, "", path)
    if info["format"] != FORMAT_NAME:
        raise DatasetError(f"{path}: key 'format' is {info['format']!r}, expected {FORMAT_NAME!r}")
    for key in ("schema_version", "format_version"):
        if info[key] not in READABLE_VERSIONS:
            raise DatasetError(
                f"{path}: key {key!r} is {info[key]!r}, this motionlm reads versions "
                f"{', '.join(map(str, READABLE_VERSIONS))}"
            )
    _check_keys(info["counts"], COUNT_KEYS, "counts.", path)
    if not isinstance(info["shards"], list) or not info["shards"]:
        raise DatasetError(f"{path}: key 'shards' must be a non-empty list")
    for i, sh in enumerate(info["shards"]):
        _check_keys(sh, SHARD_KEYS, f"shards[{i}].", path)
    _check_keys(info["index"], ("file", "sha256"), "index.", path)
    for where, entry in (
        ("index", info["index"]),
        *((f"shards[{i}]", sh) for i, sh in enumerate(info["shards"])),
    ):
        for key in ("file", "sha256"):
            if not isinstance(entry[key], str) or not entry[key]:
                raise DatasetError(f"{path}: key {where}.{key!r} must be a non-empty string")
        for key in ("scenes", "bytes"):
            if key in entry and (isinstance(entry[key], bool) or not isinstance(entry[key], int)):
                raise DatasetError(f"{path}: key {where}.{key!r} must be an integer")
    total = sum(int(sh["scenes"]) for sh in info["shards"])
    if total != info["counts"]["scenes"]:
        raise DatasetError(
            f"{path}: key 'counts.scenes' is {info['counts']['scenes']} but shards hold {total}"
        )
    if not isinstance(info["dt"], int | float) or info["dt"] <= 0:
        raise DatasetError(f"{path}: key 'dt' must be a positive number, got {info['dt']!r}")
    return info


_HANDLES: dict[tuple[Any, ...], Any] = {}  # (pid, path, mtime, size) -> safe_open handle
_VERIFIED: dict[tuple[Any, ...], bool] = {}


def _open(path: Path, sha256: str | None, what: str = "shard file") -> Any:
    """A cached safe_open handle of a shard / the index, its sha256 checked on first open."""
    from safetensors import safe_open

    try:
        st = path.stat()
    except FileNotFoundError:
        raise DatasetError(f"{what} {path} is missing") from None
    if not stat.S_ISREG(st.st_mode):
        raise DatasetError(f"{what} {path} is not a regular file")
    # keyed by file identity too, so a dataset rewritten in place is not served stale
    key = (os.getpid(), str(path), st.st_mtime_ns, st.st_size)
    h = _HANDLES.get(key)
    if h is not None:
        return h
    if sha256 is not None and not _VERIFIED.get(key):
        try:
            got = _sha256(path)
        except OSError as e:
            raise DatasetError(f"{what} {path} {os_error_text(e)}") from None
        if got != sha256:
            raise DatasetError(
                f"{what} {path} is corrupted or truncated (sha256 {got[:12]}... != "
                f"{sha256[:12]}... in meta/info.json)"
            )
        _VERIFIED[key] = True
    try:
        open(path, "rb").close()  # safetensors reports EACCES as a missing file
        h = safe_open(str(path), framework="numpy")
    except OSError as e:
        raise DatasetError(f"{what} {path} {os_error_text(e)}") from None
    except Exception as e:  # safetensors raises its own error types
        raise DatasetError(f"{what} {path} cannot be read: {_one_line(e)}") from None
    _HANDLES[key] = h
    return h


def _one_line(e: BaseException) -> str:
    """An exception's message on one line (library messages can span several)."""
    return " ".join(str(e).split()) or type(e).__name__


class Dataset:
    """A scene dataset directory (see module docstring). Indexing returns `Scene`s.

    `verify=True` checks each shard's sha256 the first time the process opens it.
    """

    def __init__(self, root: str | os.PathLike, verify: bool = True) -> None:
        self.root = Path(root)
        self.info: dict[str, Any] = load_info(self.root)
        self.verify = bool(verify)
        self.index = self._load_index()

    def _load_index(self) -> SceneIndex:
        rel = self.info["index"]["file"]
        path = self.root / rel
        h = _open(path, self.info["index"]["sha256"] if self.verify else None, "index file")
        try:
            meta = json.loads((h.metadata() or {})[META_KEY])
            arrays = {k: h.get_tensor(k) for k in _INDEX_FIELDS}
            ids = np.asarray(meta["scene_ids"], dtype=object)
            envs = np.asarray(meta["envs"], dtype=object)
        except Exception as e:
            raise DatasetError(f"index file {path} is incomplete: {_one_line(e)}") from None
        S = int(self.info["counts"]["scenes"])
        if len(ids) != S or any(v.shape != (S,) for v in arrays.values()):
            raise DatasetError(f"index file {path} does not hold {S} scenes")
        return SceneIndex(scene_id=ids, env=envs, **arrays)

    def check_files(self, sha256: bool = False) -> None:
        """Raise DatasetError naming the first file (index, then shards in order) that is
        missing, not a regular file or not of its recorded size; with `sha256`, also one whose
        checksum differs (every file is read). Scenes are read lazily, so without this a bad
        shard only shows when a scene in it is first read."""
        for c in check_files(self.root, self.info, sha256):
            if not c.ok:
                what = "index file" if c.file == self.info["index"]["file"] else "shard file"
                raise DatasetError(f"{what} {self.root / c.file} {c.problem}")

    @property
    def fingerprint(self) -> str:
        """See `fingerprint`: equal for directories holding the same bytes."""
        return fingerprint(self.info)

    def __len__(self) -> int:
        return len(self.index)

    def __iter__(self) -> Iterator[Scene]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, scenes={len(self)})"

    def _shard(self, k: int) -> Any:
        sh = self.info["shards"][k]
        return _open(self.root / sh["file"], sh["sha256"] if self.verify else None)

    def _check(self, i: int) -> int:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"scene index {i} out of range for {self.root} ({n} scenes)")
        return i % n

    def _read(self, h: Any, name: str, row: int, trim: tuple[int, ...], path: Path) -> np.ndarray:
        try:
            sl = h.get_slice(name)
            key = (row, *tuple(slice(0, n) for n in trim))
            return np.asarray(sl[key])
        except Exception as e:
            raise DatasetError(
                f"shard file {path}: cannot read tensor {name!r}: {_one_line(e)}"
            ) from None

    def __getitem__(self, i: int) -> Scene:
        i = self._check(int(i))
        ix = self.index
        k, row = int(ix.shard[i]), int(ix.row[i])
        A, T, M = int(ix.num_agents[i]), int(ix.num_steps[i]), int(ix.num_polylines[i])
        path = self.root / self.info["shards"][k]["file"]
        h = self._shard(k)
        P = int(self._read(h, "num_points", row, (), path))
        v1 = int(self.info["format_version"]) < 2
        tr: dict[str, np.ndarray] = {}
        for name in _TRACK_FIELDS:
            if v1 and f"tracks.{name}" in _V2_FIELDS:
                continue  # the dataclass default
            trim = (
                (A, T)
                if name in ("xy", "heading", "speed", "valid", "crashed", "on_road")
                else (A,)
            )
            tr[name] = self._read(h, f"tracks.{name}", row, trim, path)
        rm: dict[str, np.ndarray] = {}
        for name in _MAP_FIELDS:
            if v1 and f"road.{name}" in _V2_FIELDS:
                continue
            trim = (M, P) if name in ("points", "valid") else (M,)
            rm[name] = self._read(h, f"road.{name}", row, trim, path)
        signals, current = None, -1
        if not v1:
            current = int(self._read(h, "current_step", row, (), path))
            Q = int(self._read(h, "num_signals", row, (), path))
            if Q >= 0:
                signals = TrafficSignals(
                    lane_id=self._read(h, "signals.lane_id", row, (Q,), path),
                    stop_xy=self._read(h, "signals.stop_xy", row, (Q, 2), path),
                    state=self._read(h, "signals.state", row, (Q, T), path),
                )
        return Scene(
            scene_id=str(ix.scene_id[i]),
            env=str(ix.env[i]),
            seed=int(ix.seed[i]),
            dt=float(self._read(h, "dt", row, (), path)),
            ego=int(ix.ego[i]),
            tracks=AgentTracks(**tr),
            road=RoadMap(**rm),
            current_step=current,
            signals=signals,
        )

    def scene_good_agents(self, i: int, good_labels: tuple[str, ...] = GOOD_DRIVERS) -> np.ndarray:
        """(A,) bool good agents of scene i, read without the trajectories."""
        i = self._check(int(i))
        ix = self.index
        k, row = int(ix.shard[i]), int(ix.row[i])
        A, T = int(ix.num_agents[i]), int(ix.num_steps[i])
        path = self.root / self.info["shards"][k]["file"]
        h = self._shard(k)
        driver = self._read(h, "tracks.driver", row, (A,), path)
        valid = self._read(h, "tracks.valid", row, (A, T), path)
        crashed = self._read(h, "tracks.crashed", row, (A, T), path)
        on_road = self._read(h, "tracks.on_road", row, (A, T), path)
        ids = [DRIVER_LABELS.index(g) for g in good_labels]
        return (
            np.isin(driver, ids) & ~(crashed & valid).any(axis=1) & ~(~on_road & valid).any(axis=1)
        )

    def good_mask(self, good_labels: tuple[str, ...] = GOOD_DRIVERS) -> np.ndarray:
        """(S,) bool: scenes with at least one good agent (index only for the default labels)."""
        if tuple(good_labels) == tuple(GOOD_DRIVERS):
            return self.index.num_good > 0
        return np.array([self.scene_good_agents(i, good_labels).any() for i in range(len(self))])


# --------------------------------------------------------------------------- verify


@dataclass(frozen=True)
class FileCheck:
    """One data file of a dataset checked against meta/info.json."""

    file: str  # path relative to the dataset directory, as in info.json
    ok: bool
    problem: str | None = None  # what is wrong, read after the path: "is missing", ...
    bytes: int | None = None  # its size on disk (None: missing or not a regular file)

    def to_json(self) -> dict[str, Any]:
        return {"file": self.file, "ok": self.ok, "problem": self.problem, "bytes": self.bytes}


def _data_files(info: dict[str, Any]) -> list[dict[str, Any]]:
    """The index's and every shard's entry of info.json, in that order."""
    return [info["index"], *info["shards"]]


def check_file(root: Path, entry: dict[str, Any], sha256: bool = True) -> FileCheck:
    """Check one info.json entry {file, sha256[, bytes]}: present, a regular file, of the
    recorded size and (with `sha256`) checksum. The file is hashed in 1 MiB blocks."""
    rel = str(entry["file"])
    path = root / rel
    try:
        st = path.stat()
    except FileNotFoundError:
        return FileCheck(rel, False, "is missing")
    except OSError as e:
        return FileCheck(rel, False, os_error_text(e))
    if not stat.S_ISREG(st.st_mode):
        return FileCheck(rel, False, "is not a regular file")
    want = entry.get("bytes")
    if want is not None and st.st_size != want:
        return FileCheck(
            rel,
            False,
            f"has {st.st_size} bytes, meta/info.json records {want} (truncated or replaced)",
            st.st_size,
        )
    if not sha256:
        try:  # readable at all (permissions): opening costs no read
            open(path, "rb").close()
        except OSError as e:
            return FileCheck(rel, False, os_error_text(e), st.st_size)
    else:
        try:
            got = _sha256(path)
        except OSError as e:
            return FileCheck(rel, False, os_error_text(e), st.st_size)
        if got != entry["sha256"]:
            return FileCheck(
                rel,
                False,
                f"has a sha256 mismatch ({got[:12]}... on disk, {str(entry['sha256'])[:12]}... "
                "in meta/info.json)",
                st.st_size,
            )
    return FileCheck(rel, True, None, st.st_size)


def check_files(
    root: str | os.PathLike, info: dict[str, Any], sha256: bool = True
) -> list[FileCheck]:
    """`check_file` for the index and every shard of a loaded info.json."""
    return [check_file(Path(root), e, sha256) for e in _data_files(info)]


def verify(root: str | os.PathLike) -> list[FileCheck]:
    """Every data file of DIR checked against meta/info.json (sizes and sha256). A missing
    or malformed info.json raises DatasetError; a bad data file is a failed FileCheck."""
    return check_files(root, load_info(root), sha256=True)


# --------------------------------------------------------------------------- summary


def dir_size(root: str | os.PathLike) -> int:
    return sum(p.stat().st_size for p in Path(root).rglob("*") if p.is_file())


def composition(ds: Dataset) -> dict[str, dict[str, int]]:
    """Agents per `AGENT_TYPES` entry, agents carrying each `ROLE_NAMES` flag (an agent can
    carry several) and map polylines per `MAP_KINDS` entry, over the whole dataset.

    info.json does not hold these (simulated data has one type, no roles): they are counted
    from each shard's small integer tensors (agent_type, role, kind and the per-scene counts,
    a few bytes per agent), without reading trajectories. Format 1 shards have no roles.
    """
    types = np.zeros(len(AGENT_TYPES), np.int64)
    kinds = np.zeros(len(MAP_KINDS), np.int64)
    roles = dict.fromkeys(ROLE_NAMES, 0)
    for k, sh in enumerate(ds.info["shards"]):
        h = ds._shard(k)
        path = ds.root / sh["file"]
        try:
            n_agents = h.get_tensor("num_agents")  # (S,)
            n_lines = h.get_tensor("num_polylines")  # (S,)
            agent_type = h.get_tensor("tracks.agent_type")  # (S, A_max)
            kind = h.get_tensor("road.kind")  # (S, M_max)
            has_role = "tracks.role" in h.keys()
            role = h.get_tensor("tracks.role") if has_role else None  # (S, A_max)
        except Exception as e:
            raise DatasetError(f"shard file {path} cannot be read: {_one_line(e)}") from None
        agents = np.arange(agent_type.shape[1])[None, :] < n_agents[:, None]  # (S, A_max)
        lines = np.arange(kind.shape[1])[None, :] < n_lines[:, None]  # (S, M_max)
        types += np.bincount(agent_type[agents].astype(np.int64), minlength=len(AGENT_TYPES))[
            : len(AGENT_TYPES)
        ]
        kinds += np.bincount(kind[lines].astype(np.int64), minlength=len(MAP_KINDS))[
            : len(MAP_KINDS)
        ]
        if role is not None:
            r = role[agents]
            for name, flag in ROLE_NAMES.items():
                roles[name] += int(((r & flag) != 0).sum())
    return {
        "agent_types": {t: int(types[j]) for j, t in enumerate(AGENT_TYPES)},
        "roles": roles,
        "map_kinds": {m: int(kinds[j]) for j, m in enumerate(MAP_KINDS)},
    }


def _label_masks(ds: Dataset, i: int) -> tuple[np.ndarray, np.ndarray]:
    """(valid (A, T), good (A,) by the default labels) of scene i, without its trajectories."""
    ix = ds.index
    k, row = int(ix.shard[i]), int(ix.row[i])
    A, T = int(ix.num_agents[i]), int(ix.num_steps[i])
    path = ds.root / ds.info["shards"][k]["file"]
    valid = ds._read(ds._shard(k), "tracks.valid", row, (A, T), path)
    return valid, ds.scene_good_agents(i)


def summary(ds: Dataset, good_driving: Any = None) -> dict[str, Any]:
    """What `motionlm data info` prints. "good_driving": the agents and fine-tuning windows
    that `motionlm.selection` selects under `good_driving` (default GoodDrivingConfig(),
    what `motionlm finetune` uses), per rule where scenes are judged by rules; datasets that
    select by label are counted without reading trajectories, others read every scene.
    `composition` is included."""
    from motionlm.selection import dataset_selection

    info = ds.info
    dt = float(info["dt"])
    c = info["counts"]
    ego_steps = float(np.maximum(ds.index.num_steps - 1, 0).sum())
    return {
        "dir": str(ds.root),
        "scenes": c["scenes"],
        "agents": c["agents"],
        "ego_hours": ego_steps * dt / 3600.0,
        "agent_hours": c["agent_steps"] * dt / 3600.0,
        "drivers": {k: v for k, v in info["drivers"].items() if v},
        "crashes": info["crashes"],
        "offroad": info["offroad"],
        "envs": info["envs"],
        "dt": dt,
        "shards": len(info["shards"]),
        "size_bytes": dir_size(ds.root),
        "fingerprint": fingerprint(info),
        "good_driving": dataset_selection(
            ds, good_driving, label_masks=lambda i: _label_masks(ds, i)
        ),
        **composition(ds),
    }
