"""`motionlm data convert` throughput (1 vs 2 workers), peak memory and disk use, per format.

    python -m bench.run --only convert                  # 200 copies of each real fixture
    python -m bench.bench_convert --quick               # 20 copies
    python -m bench.bench_convert --copies 50 --formats av2 --out /tmp/convert.json

Inputs: N copies of the real fixtures (symlinks in a temporary folder): the WOMD TFRecord
(one Scenario of 0.95 MB, 83 tracks, 301 map features) and the AV2 scenario folder (58
tracks). A "synthetic" format (WOMD-sized scenes made with numpy, no decoding) measures what
the parent's shard writer alone sustains: the ceiling the decoders are measured against.

Each (format, workers) configuration converts in a fresh Python process, so its numbers are
its own: wall time from the start of `convert` (listing included, process start and imports
excluded: a worker's first import of the reader is included), peak RSS as VmHWM from /proc
of that process (the writer, and the decoder when workers=1) and of its children, sampled
every 0.1 s (the largest decode worker; see `_ChildPeaks` for why not getrusage). The rate after the first
shard (config after_first_shard_scenes_per_s) leaves out the workers' start-up, which a
487k-scenario run pays once. Disk bytes per 1000 scenes
count every file of the dataset (shards, index, info.json).

Goal: >= 50 WOMD scenes/s with 2 workers (487k training scenarios in < 3 h), same for AV2.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

GOAL_SCENES_PER_S = 50.0
WOMD_SCENARIOS = 487_000  # WOMD training split (shared/reference/realdata.md)


def _entry(
    name: str,
    value: float,
    unit: str,
    goal: Any = None,
    met: bool | None = None,
    baseline: float | None = None,
    ratio: float | None = None,
    **config: Any,
) -> dict:
    return {
        "name": name,
        "value": float(value),
        "unit": unit,
        "goal": goal,
        "met": met,
        "baseline": baseline,
        "ratio": ratio,
        "config": config,
    }


# ------------------------------------------------------------------ inputs


def _sources(fmt: str, root: Path, copies: int) -> list[str]:
    """`copies` records of the format as SRC arguments (symlinks to the fixture)."""
    root.mkdir(parents=True, exist_ok=True)
    if fmt == "synthetic":
        (root / "synthetic.rec").write_bytes(b"x")
        return [str(root / "synthetic.rec")]
    from tests.realdata_paths import AV2_DIR, WOMD_FILE

    out = []
    for k in range(copies):
        if fmt == "womd":
            p = root / f"part-{k:05d}.tfrecord"
            p.symlink_to(Path(WOMD_FILE).resolve())
        else:
            (root / f"{k:05d}").mkdir()
            p = root / f"{k:05d}" / Path(AV2_DIR).name
            p.symlink_to(Path(AV2_DIR).resolve(), target_is_directory=True)
        out.append(str(p))
    return out


def synthetic_read(ref):  # -> Scene; module level: workers import it by name
    """A WOMD-sized scene (83 agents x 91 steps, 1200 map polylines of 10 points) from
    numpy: no decoding, so a conversion of these measures the writer alone."""
    from motionlm.scene import DRIVER_LABELS, AgentTracks, RoadMap, Scene, TrafficSignals

    rng = np.random.default_rng(ref.index)
    A, T, M, P = 83, 91, 1200, 10
    return Scene(
        scene_id=f"synthetic-{ref.index:06d}",
        env="synthetic",
        seed=0,
        dt=0.1,
        ego=0,
        tracks=AgentTracks(
            xy=rng.normal(0, 50, (A, T, 2)).astype(np.float32),
            heading=rng.uniform(-3, 3, (A, T)).astype(np.float32),
            speed=rng.uniform(0, 20, (A, T)).astype(np.float32),
            valid=rng.random((A, T)) < 0.8,
            crashed=np.zeros((A, T), bool),
            on_road=np.ones((A, T), bool),
            length=np.full(A, 4.5, np.float32),
            width=np.full(A, 2.0, np.float32),
            agent_type=np.zeros(A, np.int8),
            driver=np.full(A, DRIVER_LABELS.index("logged"), np.int8),
            track_id=np.arange(A, dtype=np.int32),
            role=np.zeros(A, np.uint8),
        ),
        road=RoadMap(
            points=rng.normal(0, 100, (M, P, 2)).astype(np.float32),
            valid=np.ones((M, P), bool),
            kind=np.zeros(M, np.int8),
            speed_limit=np.zeros(M, np.float32),
            feature_id=np.arange(M, dtype=np.int64),
            subtype=np.zeros(M, np.int8),
        ),
        current_step=10,
        signals=TrafficSignals.empty(T),
    )


# ------------------------------------------------------------------ one configuration


def _hwm_mb(pid: int | str = "self") -> float:
    """VmHWM (peak resident set) of a process from /proc, in MB; 0 if it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024 / 1e6
    except (OSError, ValueError):
        pass
    return 0.0


class _ChildPeaks(threading.Thread):
    """Samples the VmHWM of this process's children every 0.1 s (the decode workers): the
    largest value seen per child. VmHWM is a high-water mark, so a sample late in a worker's
    life is its peak; getrusage(RUSAGE_CHILDREN) would not do: Linux carries the forking
    parent's mark across exec into the child's ru_maxrss."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.peaks: dict[int, float] = {}
        self.done = threading.Event()

    def run(self) -> None:
        me = os.getpid()
        while not self.done.wait(0.1):
            for name in os.listdir("/proc"):
                if not name.isdigit():
                    continue
                try:
                    stat = Path(f"/proc/{name}/stat").read_text()
                except OSError:
                    continue
                if int(stat.rsplit(")", 1)[1].split()[1]) == me:
                    pid = int(name)
                    self.peaks[pid] = max(self.peaks.get(pid, 0.0), _hwm_mb(pid))


def run_one(fmt: str, workers: int, copies: int, tmp: Path, shard_size: int) -> dict[str, Any]:
    """Convert `copies` records in this process; the measurements as a dict."""
    from motionlm.dataset import dir_size
    from motionlm.realdata import RecordRef
    from motionlm.train.convert import ConvertConfig, convert

    src = _sources(fmt, tmp / "src", copies)
    out = tmp / "out"
    cfg = ConvertConfig(
        "synthetic" if fmt == "synthetic" else fmt,
        tuple(src),
        str(out),
        workers=workers,
        shard_size=shard_size,
    )
    kw: dict[str, Any] = {}
    if fmt == "synthetic":
        kw = {
            "records": [RecordRef("synthetic", src[0], i) for i in range(copies)],
            "read": synthetic_read,
        }
    first: list[float] = []  # when the first shard was on disk (workers started, warm)
    peaks = _ChildPeaks()
    peaks.start()
    t = time.perf_counter()
    r = convert(cfg, on_shard=lambda sh: first or first.append(time.perf_counter()), **kw)
    end = time.perf_counter()
    peaks.done.set()
    peaks.join()
    wall = end - t
    after_first = r.scenes - min(shard_size, r.scenes)
    steady = after_first / (end - first[0]) if first and after_first and end > first[0] else None
    return {
        "format": fmt,
        "workers": workers,
        "scenes": r.scenes,
        "wall_s": wall,
        "scenes_per_s": r.scenes / wall,
        "steady_scenes_per_s": steady,
        "rss_parent_mb": _hwm_mb(),
        "rss_worker_mb": max(peaks.peaks.values(), default=0.0),
        "bytes": dir_size(out),
        "shard_size": shard_size,
    }


def _measure(fmt: str, workers: int, copies: int, shard_size: int) -> dict[str, Any]:
    """`run_one` in a fresh process (its own RSS, its own imports), from the repo root."""
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory(prefix="motionlm-bench-convert-") as tmp:
        cmd = [sys.executable, "-m", "bench.bench_convert", "--one", fmt, str(workers)]
        cmd += ["--copies", str(copies), "--shard-size", str(shard_size), "--tmp", tmp]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        p = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
        if p.returncode != 0:
            raise RuntimeError(f"convert bench {fmt} w{workers} failed:\n{p.stderr[-3000:]}")
        return json.loads(p.stdout.strip().splitlines()[-1])


def bench_format(fmt: str, copies: int, shard_size: int = 64) -> list[dict]:
    res = {w: _measure(fmt, w, copies, shard_size) for w in (1, 2)}
    out = []
    for w, m in res.items():
        goal = met = None
        if w == 2 and fmt != "synthetic":
            goal, met = f">= {GOAL_SCENES_PER_S:g}", m["scenes_per_s"] >= GOAL_SCENES_PER_S
        out.append(
            _entry(
                f"convert_{fmt}_scenes_per_s_w{w}",
                m["scenes_per_s"],
                "scenes/s",
                goal=goal,
                met=met,
                copies=copies,
                workers=w,
                wall_s=m["wall_s"],
                shard_size=shard_size,
                after_first_shard_scenes_per_s=m["steady_scenes_per_s"],
            )
        )
    ratio = res[2]["scenes_per_s"] / res[1]["scenes_per_s"]
    out.append(
        _entry(
            f"convert_{fmt}_speedup_2_workers",
            ratio,
            "x",
            baseline=res[1]["scenes_per_s"],
            ratio=ratio,
            copies=copies,
            hours_for_womd_training=WOMD_SCENARIOS / res[2]["scenes_per_s"] / 3600,
        )
    )
    for w, m in res.items():
        out.append(
            _entry(
                f"convert_{fmt}_peak_rss_w{w}",
                m["rss_worker_mb"] if w == 2 else m["rss_parent_mb"],
                "MB",
                copies=copies,
                workers=w,
                parent_mb=m["rss_parent_mb"],
                worker_mb=m["rss_worker_mb"] if w == 2 else None,
                measured="VmHWM from /proc: the largest decode worker for w2, the one "
                "process (writer and decoder) for w1",
            )
        )
    m = res[1]
    out.append(
        _entry(
            f"convert_{fmt}_disk_per_1000_scenes",
            m["bytes"] / m["scenes"] * 1000 / 1e6,
            "MB",
            copies=copies,
            bytes=m["bytes"],
            scenes=m["scenes"],
            shard_size=shard_size,
        )
    )
    return out


def run(quick: bool, formats: tuple[str, ...] = ("womd", "av2", "synthetic")) -> list[dict]:
    copies = 20 if quick else 200
    out: list[dict] = []
    for fmt in formats:
        out += bench_format(fmt, copies)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="20 copies instead of 200")
    p.add_argument("--copies", type=int, default=None, help="records per format (override)")
    p.add_argument("--formats", default="womd,av2,synthetic", help="comma-separated")
    p.add_argument("--out", type=Path, default=None, help="write the entries as JSON here")
    p.add_argument("--one", nargs=2, metavar=("FORMAT", "WORKERS"), help=argparse.SUPPRESS)
    p.add_argument("--shard-size", type=int, default=64, help=argparse.SUPPRESS)
    p.add_argument("--tmp", type=Path, default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.one:  # one configuration, measured in this process (see _measure)
        fmt, w = a.one[0], int(a.one[1])
        print(json.dumps(run_one(fmt, w, a.copies or 200, a.tmp, a.shard_size)))
        return
    copies = a.copies or (20 if a.quick else 200)
    res: list[dict] = []
    for fmt in a.formats.split(","):
        res += bench_format(fmt, copies)
    text = json.dumps(res, indent=1)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
