"""Run every benchmark and write one JSON file plus a markdown summary.

    python -m bench.run --out bench/results            # full (what `make bench` runs)
    python -m bench.run --out /tmp/b --quick           # small sizes, for a smoke check
    python -m bench.run --only tokenizer,model         # a subset

Each benchmark module `bench/bench_<name>.py` exposes `run(quick: bool) -> list[dict]`; entries
carry name, value, unit, goal, met, baseline, ratio and config. Speed claims are ratios measured
in the same run (this 2-core machine is shared and noisy), never absolute timings in tests.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time
import traceback
from pathlib import Path

BENCHMARKS = [
    "collect",
    "convert",
    "tokenizer",
    "model",
    "train",
    "eval",
    "export",
    "dagger",
    "batched",
    "ray",
    "replay",
]


def machine() -> dict:
    info = {
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }
    try:
        import torch

        info["torch"] = torch.__version__
        info["device"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"
        info["torch_threads"] = torch.get_num_threads()
    except ImportError:  # pragma: no cover
        info["torch"] = None
    return info


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)


def summary_markdown(results: dict) -> str:
    m = results["machine"]
    lines = [
        "# Benchmark summary",
        "",
        f"Machine: {m.get('cores')} cores, torch {m.get('torch')}, device {m.get('device')}, "
        f"python {m.get('python')}. Quick: {results['quick']}.",
        "",
        "| benchmark | entry | value | unit | baseline | ratio | goal | met |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for bench, entries in results["benchmarks"].items():
        if isinstance(entries, dict) and "error" in entries:
            lines.append(f"| {bench} | ERROR: {entries['error'].splitlines()[-1]} | | | | | | |")
            continue
        for e in entries:
            met = e.get("met")
            mark = "met" if met is True else ("MISSED" if met is False else "")
            lines.append(
                f"| {bench} | {e.get('name')} | {_fmt(e.get('value'))} | {e.get('unit', '')} | "
                f"{_fmt(e.get('baseline'))} | {_fmt(e.get('ratio'))} | {e.get('goal') or ''} | {mark} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="bench/results")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", default="", help="comma-separated subset of " + ",".join(BENCHMARKS))
    args = ap.parse_args(argv)
    names = [n for n in args.only.split(",") if n] or BENCHMARKS
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {
        "machine": machine(),
        "quick": args.quick,
        "started": time.time(),
        "benchmarks": {},
    }
    failed = 0
    for name in names:
        print(f"[bench] {name} ...", flush=True)
        t = time.perf_counter()
        try:
            mod = importlib.import_module(f"bench.bench_{name}")
            entries = mod.run(quick=args.quick)
            for e in entries:
                e.setdefault("machine", results["machine"])
            results["benchmarks"][name] = entries
        except Exception:
            failed += 1
            results["benchmarks"][name] = {"error": traceback.format_exc()}
            traceback.print_exc()
        print(f"[bench] {name} done in {time.perf_counter() - t:.1f}s", flush=True)
        (out / "results.json").write_text(json.dumps(results, indent=2, default=str))
        (out / "summary.md").write_text(summary_markdown(results))
    print(summary_markdown(results))
    print(f"wrote {out / 'results.json'} and {out / 'summary.md'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
