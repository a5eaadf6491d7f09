"""Convert real driving logs (WOMD, AV2) into a motionlm dataset, streaming and in parallel.

    motionlm data convert --format womd training/ --out data/womd --workers 8
    motionlm data convert --format av2 train/ --out data/av2 --limit 1000 --skip-bad

    from motionlm.train.convert import ConvertConfig, convert
    result = convert(ConvertConfig(format="womd", sources=("a.tfrecord",), out="data/w"))

Records (`motionlm.realdata.list_records`: one Scenario of a TFRecord file, one AV2 scenario
folder) are decoded by `workers` processes ('spawn' context) and come back in record order
(`imap`, with at most a few chunks per worker in flight), so the output is byte-identical for
any worker count. The parent writes each shard of `shard_size` scenes as it fills
(`motionlm.dataset.DatasetWriter`): memory holds one shard and the scenes in flight, never
the dataset. meta/info.json comes last, from the same code as `write_dataset`.

Scene ids and seeds. A scene keeps the id its log gives it; the k-th repeat of an id in the
same conversion (the same scenario listed twice, k >= 1) is stored as "<id>#<k>" and counted
in info.json (extra.convert.duplicate_ids), so a dataset never holds one id twice. A real
log has no reset seed: the scene of the record at position p of the listing gets seed
`seed + p` (skipped records keep their positions), so seeds are unique within a conversion.

Bad records. A `RealDataError` (or an invalid Scene) from a record stops the run with
`RecordError` naming the record, or, with `skip_bad`, is logged, counted and skipped
(extra.convert.skipped lists each record with its reason). An error while *listing* the
sources (a truncated or corrupt file framing) cannot be skipped: no record boundary is known.

Resuming. While a conversion runs, DIR/meta/convert_progress.json holds its arguments and
DIR/meta/convert_progress/NNNNNN.json, one per completed shard, the shard's entry (file,
sha256, bytes), the records it holds (positions, names, skipped ones) and its scenes' index
rows. Every file is written to a temporary name and renamed, so a crash leaves no half file
under a final name. Rerunning the same command adopts the completed shards whose sha256
still matches and continues after their last record; the result is byte-identical to an
uninterrupted run. Other arguments (`RESUME_KEYS`) are refused naming the key; the worker
count and `skip_bad` may change (rerun with --skip-bad to get past a bad record). When
info.json is written the progress files are removed; a rerun on a finished conversion with the
same arguments does nothing.
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing as mp
import os
import shutil
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from motionlm.config import atomic_write_text, read_json
from motionlm.dataset import (
    DatasetError,
    DatasetWriter,
    WrittenShard,
    _sha256,
    _version,
    load_info,
)
from motionlm.realdata import FORMATS, RealDataError, RecordRef, list_records, read_record
from motionlm.scene import Scene, SceneError

log = logging.getLogger(__name__)

PROGRESS_FILE = "meta/convert_progress.json"
PROGRESS_DIR = "meta/convert_progress"
RESUME_KEYS: tuple[str, ...] = ("format", "sources", "limit", "shard_size", "seed", "records")
_KEY_FLAGS = {
    "format": "--format",
    "sources": "SRC",
    "limit": "--limit",
    "shard_size": "--shard-size",
    "seed": "--seed",
    "records": "SRC",
}
CHUNK = 2  # records per task sent to a worker
IN_FLIGHT_PER_WORKER = 4  # chunks per worker listed ahead of the writer (bounds memory)


class ConvertError(ValueError):
    """Bad arguments or output directory for a conversion (the message names which)."""


class RecordError(RealDataError):
    """A record could not be converted and `skip_bad` is off; the message names it."""


@dataclass(frozen=True)
class ConvertConfig:
    """What to convert. `workers` changes the speed, never the bytes written."""

    format: str  # "womd" | "av2" (motionlm.realdata.FORMATS)
    sources: tuple[str, ...]  # files / folders, searched by motionlm.realdata.list_records
    out: str  # dataset directory to create (or to resume)
    workers: int = 1  # decoding processes
    limit: int | None = None  # convert only the first N records of the listing
    skip_bad: bool = False  # skip (log and count) records that do not decode
    shard_size: int = 64  # scenes per shard file
    seed: int = 0  # the scene of record position p gets seed `seed + p`

    def __post_init__(self) -> None:
        object.__setattr__(self, "sources", tuple(str(s) for s in self.sources))
        if not self.sources:
            raise ConvertError("data convert: give at least one SRC file or folder")
        if isinstance(self.workers, bool) or int(self.workers) < 1:
            raise ConvertError(f"data convert: --workers must be >= 1, got {self.workers}")
        if self.limit is not None and int(self.limit) < 1:
            raise ConvertError(f"data convert: --limit must be >= 1, got {self.limit}")
        if int(self.shard_size) < 1:
            raise ConvertError(f"data convert: --shard-size must be >= 1, got {self.shard_size}")


@dataclass(frozen=True)
class ConvertResult:
    """What a conversion did (`already_done`: a finished conversion found, nothing written)."""

    out: Path
    records: int  # records in the (limited) listing
    scenes: int  # scenes in the dataset
    skipped: int  # bad records skipped (skip_bad)
    duplicate_ids: int  # scenes renamed "<id>#<k>"
    resumed_shards: int  # shards adopted from an interrupted run
    already_done: bool = False


# ------------------------------------------------------------------ decoding (any process)

_READ: list[Callable[[RecordRef], Scene]] = [read_record]  # per process: the reader in use


def _init_worker(read: Callable[[RecordRef], Scene]) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _READ[0] = read


def _decode(ref: RecordRef) -> tuple[str, Any]:
    """("ok", Scene) or ("bad", message naming the record); other errors are bugs and
    come back as ("crash", message) so the parent reports the record."""
    try:
        sc = _READ[0](ref)
        if not isinstance(sc, Scene):
            raise RealDataError(f"{ref.name()}: the reader returned {type(sc).__name__}")
        sc.validate()
        return "ok", sc
    except (RealDataError, SceneError) as e:
        msg = " ".join(str(e).split())
        return "bad", msg if ref.path in msg else f"{ref.name()}: {msg}"
    except Exception as e:
        return "crash", f"{ref.name()}: {type(e).__name__}: {' '.join(str(e).split())}"


def _decoded(
    refs: list[RecordRef], workers: int, read: Callable[[RecordRef], Scene]
) -> Iterator[tuple[str, Any]]:
    """`_decode` of each ref, in order. With several workers a semaphore holds the task
    feeder to `IN_FLIGHT_PER_WORKER` chunks per worker ahead of the consumer: Pool.imap
    would otherwise decode every record while the writer is busy and hold them all."""
    if workers == 1 or len(refs) <= 1:
        _init_worker(read)
        for ref in refs:
            yield _decode(ref)
        return
    window = max(2, IN_FLIGHT_PER_WORKER) * workers * CHUNK
    slots = threading.Semaphore(window)
    stop = threading.Event()

    def feed() -> Iterator[RecordRef]:
        for ref in refs:
            slots.acquire()
            if stop.is_set():
                return
            yield ref

    ctx = mp.get_context("spawn")
    with ctx.Pool(min(workers, len(refs)), initializer=_init_worker, initargs=(read,)) as pool:
        try:
            for res in pool.imap(_decode, feed(), chunksize=CHUNK):
                slots.release()
                yield res
        finally:
            stop.set()
            for _ in range(window):  # unblock the feeder so the pool can shut down
                slots.release()
            # Let the workers finish the few chunks already queued (at most `window` records)
            # and exit, instead of the `with` block's terminate(): that kills workers mid-task
            # and once stalled for minutes joining the pool's handler threads.
            pool.close()
            pool.join()


# ------------------------------------------------------------------ progress files


def _records_digest(refs: list[RecordRef]) -> str:
    h = hashlib.sha256()
    for r in refs:
        h.update(f"{r.format}\t{r.path}\t{r.index}\t{r.offset}\t{r.length}\n".encode())
    return h.hexdigest()


def _check_same(saved: dict[str, Any], params: dict[str, Any], where: Path) -> None:
    for key in (k for k in RESUME_KEYS if k in params):
        if saved.get(key) != params[key]:
            if key == "records":
                raise ConvertError(
                    f"{where}: the records listed under SRC differ from those of the conversion "
                    f"in progress there (key 'records'); rerun with the same sources or "
                    f"choose another --out"
                )
            raise ConvertError(
                f"{where}: key {key!r} ({_KEY_FLAGS[key]}) is {saved.get(key)!r} there but "
                f"{params[key]!r} now; rerun with the same arguments or choose another --out"
            )


def _sidecar(root: Path, k: int) -> Path:
    return root / PROGRESS_DIR / f"{k:06d}.json"


def _load_done(root: Path) -> list[dict[str, Any]]:
    """The completed shards of an interrupted run, in order, up to the first whose record
    file is missing or unreadable or whose shard file's sha256 no longer matches."""
    done: list[dict[str, Any]] = []
    end = 0
    while True:
        path = _sidecar(root, len(done))
        if not path.is_file():
            break
        try:
            rec = json.loads(path.read_text())
            entry = rec["shard"]
            ok = (
                rec["records"][0] == end
                and entry["file"] == f"shards/{len(done):06d}.safetensors"
                and (root / entry["file"]).is_file()
                and (root / entry["file"]).stat().st_size == entry["bytes"]
                and _sha256(root / entry["file"]) == entry["sha256"]
            )
        except (OSError, ValueError, KeyError, TypeError, IndexError):
            ok = False
        if not ok:
            log.warning(
                "%s: shard %d is incomplete or changed; converting it again", root, len(done)
            )
            break
        done.append(rec)
        end = int(rec["records"][1])
    return done


# ------------------------------------------------------------------ the conversion


def _prepare_out(root: Path, params: dict[str, Any]) -> dict[str, Any] | None:
    """Check DIR against `params` (every RESUME_KEYS entry present is compared): a finished
    conversion with these arguments -> its info (nothing to do); another dataset, other
    arguments, or a non-empty folder that is no conversion -> ConvertError."""
    info_path = root / "meta" / "info.json"
    progress = root / PROGRESS_FILE
    if info_path.exists():
        try:
            info = load_info(root)
        except DatasetError as e:
            raise ConvertError(f"--out {root}: {e}") from None
        saved = info["extra"].get("convert") if isinstance(info["extra"], dict) else None
        if not isinstance(saved, dict):
            raise ConvertError(
                f"{info_path}: --out {root} holds a dataset not written by `motionlm data "
                "convert` (no extra.convert in meta/info.json); choose another --out"
            )
        _check_same(saved, params, info_path)
        return info
    if progress.exists():
        saved = read_json(progress, "conversion progress", ConvertError)
        if not isinstance(saved, dict):
            raise ConvertError(f"{progress}: must be a JSON object")
        _check_same(saved, params, progress)
    elif root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise ConvertError(
            f"--out {root} exists and is neither empty nor a conversion in progress "
            f"(no {PROGRESS_FILE}); choose another --out"
        )
    return None


def _check_sources(cfg: ConvertConfig) -> list[str]:
    """The sources as absolute paths (not resolved); ConvertError for one that is missing, an empty file or
    a folder without any file (no format has records there)."""
    out = []
    for s in cfg.sources:
        p = Path(s)
        if not p.exists():
            raise ConvertError(f"data convert: SRC {s} not found")
        if p.is_file() and p.stat().st_size == 0:
            raise ConvertError(f"data convert: SRC {s} is empty: no {cfg.format} records")
        if p.is_dir() and next((q for q in p.rglob("*") if q.is_file()), None) is None:
            raise ConvertError(f"data convert: SRC {s} holds no file: no {cfg.format} records")
        out.append(os.path.abspath(s))  # symlinks kept: a copy is a record of its own
    return out


def convert(
    cfg: ConvertConfig,
    progress: bool = False,
    records: list[RecordRef] | None = None,
    read: Callable[[RecordRef], Scene] | None = None,
    on_shard: Callable[[WrittenShard], None] | None = None,
) -> ConvertResult:
    """Convert `cfg.sources` into the dataset `cfg.out` (or resume / confirm a finished one).

    `records` replaces the listing and `read` the decoder (a module-level function, as worker
    processes import it by name); `on_shard` is called after each shard and its progress file
    are on disk (tests stop a run there). Raises ConvertError (arguments, output directory),
    RealDataError (listing), RecordError (a bad record without skip_bad).
    """
    root = Path(cfg.out)
    if records is None and cfg.format not in FORMATS:
        raise ConvertError(
            f"data convert: unknown --format {cfg.format!r}; known: {', '.join(FORMATS)}"
        )
    sources = _check_sources(cfg)
    params: dict[str, Any] = {
        "format": cfg.format,
        "sources": sources,
        "limit": cfg.limit,
        "shard_size": int(cfg.shard_size),
        "seed": int(cfg.seed),
    }
    _prepare_out(root, params)  # before listing, which reads every source file's framing
    if records is None:
        records = list_records(cfg.format, sources)
    if not records:
        raise ConvertError(f"data convert: no {cfg.format} records under {', '.join(cfg.sources)}")
    refs = list(records[: cfg.limit] if cfg.limit is not None else records)
    params["records"] = _records_digest(refs)
    finished = _prepare_out(root, params)
    if finished is not None:
        c = finished["extra"]["convert"]
        log.info("%s: this conversion is complete already", root)
        return ConvertResult(
            root,
            len(refs),
            int(finished["counts"]["scenes"]),
            int(c["skipped"]["count"]),
            int(c["duplicate_ids"]),
            0,
            already_done=True,
        )
    done = _load_done(root) if (root / PROGRESS_FILE).exists() else []
    atomic_write_text(root / PROGRESS_FILE, json.dumps(params, indent=1) + "\n")
    for stale in (root / "shards").glob(".*.tmp") if (root / "shards").is_dir() else ():
        stale.unlink()  # a temporary file of a killed run
    k = len(done)
    while _sidecar(root, k).exists():  # records of shards not adopted: written again
        _sidecar(root, k).unlink()
        k += 1

    writer = DatasetWriter(root, cfg.shard_size, validate=False)  # workers validate
    dup_counts: dict[str, int] = {}
    skipped: list[dict[str, str]] = []
    for rec in done:
        writer.adopt(WrittenShard(len(writer.shards), rec["shard"], rec["rows"]))
        for sid in rec["source_ids"]:
            dup_counts[sid] = dup_counts.get(sid, 0) + 1
        skipped.extend(rec["skipped"])
    start = int(done[-1]["records"][1]) if done else 0
    if done:
        log.info("%s: resuming after %d shards (%d records)", root, len(done), start)

    duplicates = sum(n - 1 for n in dup_counts.values())
    first = start  # the first record of the shard being filled
    names: list[str] = []
    source_ids: list[str] = []
    shard_skips: list[dict[str, str]] = []

    def shard_written(shard: WrittenShard, end: int) -> None:
        nonlocal first
        rec = {
            "shard": shard.entry,
            "records": [first, end],
            "names": list(names),
            "source_ids": list(source_ids),
            "skipped": list(shard_skips),
            "rows": shard.rows,
        }
        atomic_write_text(_sidecar(root, shard.index), json.dumps(rec) + "\n")
        skipped.extend(shard_skips)
        first = end
        names.clear()
        source_ids.clear()
        shard_skips.clear()
        if on_shard is not None:
            on_shard(shard)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(refs), initial=start, unit="scene", desc=f"convert {cfg.format}")
    results = _decoded(refs[start:], int(cfg.workers), read or read_record)
    try:
        for pos, (ref, (status, payload)) in enumerate(zip(refs[start:], results), start):
            if bar is not None:
                bar.update(1)
            if status == "crash":
                raise RuntimeError(f"data convert: reading {payload}")
            if status == "bad":
                if not cfg.skip_bad:
                    raise RecordError(
                        f"{payload} (the {len(writer.rows)} scenes of "
                        f"completed shards are kept: rerun the same command to resume, "
                        "with --skip-bad to skip bad records)"
                    )
                log.warning("skipping bad record %s", payload)
                shard_skips.append({"record": ref.name(), "reason": payload})
                if bar is not None:
                    bar.set_postfix(skipped=len(skipped) + len(shard_skips))
                continue
            sc: Scene = payload
            base = sc.scene_id
            n = dup_counts.get(base, 0)
            dup_counts[base] = n + 1
            duplicates += n > 0
            sc = sc.replace(scene_id=f"{base}#{n}" if n else base, seed=int(cfg.seed) + pos)
            names.append(ref.name())
            source_ids.append(base)
            shard = writer.add(sc)
            if shard is not None:
                shard_written(shard, pos + 1)
        last = writer.flush()
        if last is not None:
            shard_written(last, len(refs))
    finally:
        results.close()  # stops the workers now, not when the exception is freed
        if bar is not None:
            bar.close()
    skipped.extend(shard_skips)  # bad records after the last scene
    extra = {
        "convert": {
            **params,
            "records_listed": len(refs),
            "scenes": writer.num_scenes,
            "skipped": {"count": len(skipped), "records": skipped},
            "duplicate_ids": duplicates,
            "motionlm": _version(),
        }
    }
    try:
        writer.close(extra)
    except DatasetError as e:
        raise ConvertError(f"data convert: {e}") from None
    shutil.rmtree(root / PROGRESS_DIR, ignore_errors=True)
    (root / PROGRESS_FILE).unlink(missing_ok=True)
    log.info(
        "converted %d of %d %s records into %s (%d skipped, %d duplicate ids renamed)",
        writer.num_scenes,
        len(refs),
        cfg.format,
        root,
        len(skipped),
        duplicates,
    )
    return ConvertResult(root, len(refs), writer.num_scenes, len(skipped), duplicates, len(done))
