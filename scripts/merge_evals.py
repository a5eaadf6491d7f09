"""Merge closed-loop evaluations of one policy on disjoint seed ranges into one directory.

    python scripts/merge_evals.py OUT DIR [DIR ...]

Each DIR is a `motionlm eval` output (metrics.json + episodes.jsonl). The policy spec and its
kwargs, the env and its overrides must agree, and no seed may repeat; OUT gets the episodes
in seed order and metrics.json aggregated from them (motionlm.eval.metrics.aggregate_metrics,
as `motionlm eval` computes it), with the seed list and the source directories. Used for the
100-seed table: seeds 100000-100049 (the 50-seed evaluations) + 100050-100099.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from motionlm.config import save_json
from motionlm.eval.metrics import aggregate_metrics

SAME = ("policy_spec", "policy_kwargs", "env", "env_overrides", "mix")


def main() -> None:
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    out, dirs = Path(sys.argv[1]), [Path(d) for d in sys.argv[2:]]
    metas = [json.loads((d / "metrics.json").read_text()) for d in dirs]
    for d, m in zip(dirs[1:], metas[1:]):
        for k in SAME:
            if m["config"].get(k) != metas[0]["config"].get(k):
                raise SystemExit(f"{d}: config {k!r} differs from {dirs[0]}'s")
    rows = [json.loads(x) for d in dirs for x in (d / "episodes.jsonl").read_text().splitlines()]
    seeds = [r["seed"] for r in rows]
    if len(set(seeds)) != len(seeds):
        raise SystemExit(f"seeds repeat across {[str(d) for d in dirs]}")
    rows.sort(key=lambda r: r["seed"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    merged = {**aggregate_metrics(rows), "policy": metas[0].get("policy")}
    wall = sum(float(m["wall_s"]) for m in metas)
    merged["wall_s"] = wall  # the evaluations' wall times, summed
    merged["episodes_per_s"] = len(rows) / wall if wall else None
    ep_wall = sum(float(r.get("wall_s", 0.0)) for r in rows)
    merged["policy_time_share"] = (
        sum(float(r.get("policy_s", 0.0)) for r in rows) / ep_wall if ep_wall else None
    )
    cfg = {k: metas[0]["config"].get(k) for k in SAME}
    merged["config"] = {**cfg, "merged_from": [str(d) for d in dirs]}
    merged["seeds"] = sorted(seeds)
    save_json(merged, out / "metrics.json")
    print(f"{out}: {len(rows)} episodes, collision {merged['collision_rate']:.3f}")


if __name__ == "__main__":
    main()
