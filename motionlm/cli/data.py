"""`motionlm data info|verify|convert`: a dataset's summary, a check of every file's bytes,
a conversion of real driving logs into a dataset.

    motionlm data info data/highway [--json]     # counts, driving hours, mix; checks file sizes
    motionlm data verify data/highway [--json]   # every file's size and sha256; exit 1 if bad
    motionlm data convert --format womd SRC... --out data/womd [--workers 8] [--limit N]
        [--skip-bad] [--shard-size 64] [--seed 0]  # exit 1 on a bad record; rerun resumes

The dataset itself is `motionlm.dataset` (`Dataset`, `summary`, `verify`); the conversion is
`motionlm.train.convert` (`ConvertConfig`, `convert`).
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
    c = sub.add_parser(
        "convert",
        help="convert real driving logs (WOMD TFRecords, AV2 scenario folders) into a dataset; "
        "rerunning the same command resumes a stopped conversion",
    )
    c.add_argument("--format", required=True, help="womd | av2")
    c.add_argument("sources", nargs="+", metavar="SRC", help="files or folders of records")
    c.add_argument("--out", required=True, help="dataset directory to create (or resume)")
    c.add_argument("--workers", type=int, default=1, help="decoding processes")
    c.add_argument("--limit", type=int, default=None, help="convert the first N records only")
    c.add_argument(
        "--skip-bad",
        action="store_true",
        help="skip records that do not decode (named in the log and in meta/info.json) "
        "instead of stopping with exit status 1",
    )
    c.add_argument("--shard-size", type=int, default=64, help="scenes per shard")
    c.add_argument("--seed", type=int, default=0, help="the scene of record p gets seed SEED+p")


def run_cli(args: argparse.Namespace) -> int:
    if args.action == "convert":
        return run_convert(args)
    return run_verify(args) if args.action == "verify" else run_info(args)


def run_convert(args: argparse.Namespace) -> int:
    """`motionlm data convert`: exit 0 when the dataset is complete, 1 when a record (or a
    source file's framing) is bad, 2 for bad arguments (raised to `motionlm.cli.main`)."""
    from motionlm.cli import _error
    from motionlm.realdata import RealDataError
    from motionlm.train.convert import ConvertConfig, convert

    cfg = ConvertConfig(
        format=args.format,
        sources=tuple(args.sources),
        out=args.out,
        workers=args.workers,
        limit=args.limit,
        skip_bad=args.skip_bad,
        shard_size=args.shard_size,
        seed=args.seed,
    )
    try:
        r = convert(cfg, progress=True)
    except RealDataError as e:  # the data is bad, not the command
        _error("data", str(e))
        return 1
    what = "found complete" if r.already_done else "wrote"
    print(
        f"{what} {r.scenes} scenes of {r.records} {cfg.format} records in {r.out} "
        f"({r.skipped} skipped, {r.duplicate_ids} duplicate ids renamed, "
        f"{r.resumed_shards} shards resumed)"
    )
    return 0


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
    print(f"agent types  {', '.join(f'{k}: {v}' for k, v in s['agent_types'].items())}")
    roles = ", ".join(f"{k}: {v}" for k, v in s["roles"].items() if v) or "none"
    print(f"roles        {roles}")
    print(f"map kinds    {', '.join(f'{k}: {v}' for k, v in s['map_kinds'].items())}")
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
