"""`motionlm data info|verify DIR`: a dataset's summary, or a check of every file's bytes.

    motionlm data info data/highway [--json]     # counts, driving hours, mix; checks file sizes
    motionlm data verify data/highway [--json]   # every file's size and sha256; exit 1 if bad

The dataset itself is `motionlm.dataset` (`Dataset`, `summary`, `verify`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_cli(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True)
    p = sub.add_parser("info", help="summary of a dataset directory")
    p.add_argument("dir", help="dataset directory (holds meta/info.json)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    v = sub.add_parser(
        "verify",
        help="check every shard's and the index's size and sha256 against meta/info.json "
        "(exit 1 if a file is bad)",
    )
    v.add_argument("dir", help="dataset directory (holds meta/info.json)")
    v.add_argument("--json", action="store_true", help="print the report as JSON")


def run_cli(args: argparse.Namespace) -> int:
    return run_verify(args) if args.action == "verify" else run_info(args)


def run_info(args: argparse.Namespace) -> int:
    """`motionlm data info DIR`: the summary, after checking every file's recorded size."""
    from motionlm.dataset import Dataset, summary

    ds = Dataset(args.dir)
    ds.check_files(sha256=False)  # sizes only: cheap; `data verify` reads every byte
    s = summary(ds)
    if args.json:
        print(json.dumps(s, indent=1))
        return 0
    print(f"dataset      {s['dir']}")
    print(f"scenes       {s['scenes']}  ({s['shards']} shards, {s['size_bytes'] / 1e6:.1f} MB)")
    print(f"agents       {s['agents']}")
    print(f"driving      {s['ego_hours']:.2f} h ego, {s['agent_hours']:.2f} h all agents")
    print(f"dt           {s['dt']} s")
    print(f"envs         {', '.join(f'{k}: {v}' for k, v in s['envs'].items())}")
    print(f"driver mix   {', '.join(f'{k}: {v}' for k, v in s['drivers'].items())}")
    cr, off = s["crashes"], s["offroad"]
    print(f"crashes      {cr['agents']} agents ({cr['ego']} ego)")
    print(f"off-road     {off['agents']} agents ({off['ego']} ego)")
    print(f"fingerprint  {s['fingerprint']}")
    # good driving (motionlm.selection): what fine-tuning selects under its default selector
    g = s["good_driving"]
    print(f"good driving {g['agents']} agents, {g['windows']} fine-tuning windows (mode {g['mode']}: {g['scenes_label']} scenes by label, {g['scenes_rules']} by rules)")  # fmt: skip
    if g["by_rule"]:
        print("  per rule   " + ", ".join(f"{k}: {v['agents']}" for k, v in g["by_rule"].items()))
    return 0


def run_verify(args: argparse.Namespace) -> int:
    """`motionlm data verify DIR`: one line per bad file, then "N of M files intact"."""
    from motionlm.dataset import verify

    root = Path(args.dir)
    checks = verify(root)
    intact = sum(c.ok for c in checks)
    if args.json:
        report = {
            "dir": str(root),
            "intact": intact,
            "total": len(checks),
            "files": [c.to_json() for c in checks],
        }
        print(json.dumps(report, indent=1))
    else:
        for c in checks:
            if not c.ok:
                print(f"{root / c.file} {c.problem}")
        print(f"{intact} of {len(checks)} files intact in {root}")
    return 0 if intact == len(checks) else 1
