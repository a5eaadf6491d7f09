"""Replay the crashing episodes of an eval directory and say what kind of crash each one is.

    python scripts/crash_anatomy.py MODEL EVAL_DIR [--top-p P] [--mix none]
    python scripts/crash_anatomy.py runs/ft_v7 runs/v3/eval50/finetuned-v7-topp05

Every episode of EVAL_DIR/episodes.jsonl with a collision is driven again with the same policy
settings (so the same crash happens: evaluation is deterministic). At the crash frame the
other car is the crashed vehicle nearest the ego; its position is read in the ego's heading
frame 1 s before the crash. Kinds: "rear-end" (the other car ahead, within 2.5 m sideways),
"hit from behind", "side" (anything else); "ego lane change" when the ego moved > 1.5 m
sideways in the last 2 s, "cut-in" when the other car did. From the plans: the speed change
over 2 s of the chosen plan and of the hardest-braking rollout at the last replan >= 1 s
before the crash (does the model's distribution contain braking at all?).

--lead-probe (model checkpoints): replay each crash to 1 s before it, and sample 64 rollouts
(top-p 1, generator seed 0) from that state twice: as it is, and with the car ahead removed
from the inputs. A model that uses the car ahead brakes more when it is there.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np
import torch
from brake_probe import dv2  # scripts/ is on sys.path when run as a script

from motionlm.eval import closed_loop as cl
from motionlm.eval.policy import load_policy


def anatomy(ep, dt: float = 0.1) -> dict:
    tr = ep.scene.tracks
    e = ep.scene.ego
    t = int(np.nonzero(tr.valid[e])[0].max())  # the crash frame (last recorded step)
    cand = [a for a in range(tr.num_agents) if a != e and tr.valid[a, t] and tr.crashed[a, t]]
    if not cand:
        cand = [a for a in range(tr.num_agents) if a != e and tr.valid[a, t]]
    o = min(cand, key=lambda a: float(np.linalg.norm(tr.xy[a, t] - tr.xy[e, t])))
    b = max(0, t - round(1.0 / dt))
    h = tr.heading[e, b]
    c, s = np.cos(h), np.sin(h)
    d = tr.xy[o, b] - tr.xy[e, b]
    ahead, side = float(c * d[0] + s * d[1]), float(-s * d[0] + c * d[1])
    k = max(0, t - round(2.0 / dt))

    def lateral(a: int) -> float:
        m = tr.xy[a, t] - tr.xy[a, k]
        hk = tr.heading[a, k]
        return float(abs(-np.sin(hk) * m[0] + np.cos(hk) * m[1]))

    kind = (
        "rear-end"
        if ahead > 0 and abs(side) < 2.5
        else "hit from behind"
        if ahead < 0 and abs(side) < 2.5
        else "side"
    )
    plan = [p for p in ep.plans if p["step"] <= t - round(1.0 / dt)]
    row = {
        "seed": ep.seed,
        "time_s": round(t * dt, 1),
        "kind": kind,
        "ego_lane_change": lateral(e) > 1.5,
        "cut_in": lateral(o) > 1.5,
        "ahead_m_1s_before": round(ahead, 1),
        "side_m_1s_before": round(side, 1),
        "ego_speed": round(float(tr.speed[e, b]), 1),
        "other_speed": round(float(tr.speed[o, b]), 1),
    }
    if plan:
        p = plan[-1]
        v = float(tr.speed[e, p["step"]])
        row["plan_dv2"] = round(dv2(p["chosen"], v), 2)
        row["min_rollout_dv2"] = round(min(dv2(f, v) for f in p["futures"]), 2)
    return row


def lead_probe(pol, env_name: str, seed: int, overrides: dict, crash_step: int, env) -> dict:
    """Mean 2-s speed change of 64 rollouts 1 s before the crash, with / without the lead."""
    import dataclasses

    from motionlm.features import make_window, stack_windows
    from motionlm.rollout import predict

    cl.run_episode(pol, env_name, seed, overrides, env=env, max_steps=max(1, crash_step - 10))
    f = pol.features
    scene = pol.recorder.recent_scene(f.history_steps)
    w = make_window(scene, scene.tracks.num_steps - 1, scene.ego, f)
    cur, ok = w.agent_feat[:, -1], w.agent_valid[:, -1]
    v0 = float(np.linalg.norm(cur[0, 4:6]))
    ahead = [i for i in range(1, len(cur)) if ok[i] and 0 < cur[i, 0] < 60 and abs(cur[i, 1]) < 2]
    if not ahead:
        return {"lead_m": None}
    lead = min(ahead, key=lambda i: cur[i, 0])
    pre = pol.pretrained

    def dv(win) -> float:
        g = torch.Generator().manual_seed(0)
        pred = predict(pre.model, pre.tokenizer, stack_windows([win]), 64, g, top_p=1.0)
        xy = np.asarray(pred.xy[0][:, 0])  # (64, T, 2) ego, window frame
        return float((np.linalg.norm(xy[:, 3] - xy[:, 2], axis=-1) / 0.5).mean() - v0)

    av = w.agent_valid.copy()
    av[lead] = False
    return {
        "lead_m": round(float(cur[lead, 0]), 1),
        "dv2_with_lead": round(dv(w), 2),
        "dv2_without_lead": round(dv(dataclasses.replace(w, agent_valid=av)), 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model")
    ap.add_argument("eval_dir")
    ap.add_argument("--top-p", type=float, default=None, help="default: the eval's own")
    ap.add_argument("--mix", default=None, help="default: the eval's own")
    ap.add_argument("--lead-probe", action="store_true", help="see the module doc")
    args = ap.parse_args()
    torch.set_num_threads(1)
    m = json.loads((Path(args.eval_dir) / "metrics.json").read_text())
    conf = m.get("config", {})
    kw = dict(conf.get("policy_kwargs", {}))
    if args.top_p is not None:
        kw["top_p"] = args.top_p
    mix = args.mix if args.mix is not None else conf.get("mix", cl.DEFAULT_MIX)
    rows = [json.loads(x) for x in open(Path(args.eval_dir) / "episodes.jsonl")]
    seeds = [r["seed"] for r in rows if r["collision"] > 0]
    pol = load_policy(args.model, **kw)
    env_name, overrides = conf.get("env", "highway-v0"), conf.get("env_overrides") or {}
    env = cl.make_eval_env(env_name, overrides, mix)
    out = []
    for seed in seeds:
        row, ep = cl.run_episode(pol, env_name, seed, overrides, record=True, env=env)
        if not row["collision"]:
            print(f"seed {seed}: no crash on replay (settings differ from the eval's?)")
            continue
        a = anatomy(ep)
        if args.lead_probe:
            a.update(lead_probe(pol, env_name, seed, overrides, int(row["steps"]), env))
        out.append(a)
        print(json.dumps(a))
    n = len(out)
    print(
        f"\n{n} crashes: "
        + ", ".join(f"{k} {v}" for k, v in Counter(a["kind"] for a in out).items())
    )
    print(
        f"ego lane change {sum(a['ego_lane_change'] for a in out)}, cut-in {sum(a['cut_in'] for a in out)}"
    )
    if n:
        keys = ("plan_dv2", "min_rollout_dv2", "ego_speed", "other_speed", "time_s")
        for key in (*keys, "dv2_with_lead", "dv2_without_lead"):
            vals = [a[key] for a in out if a.get(key) is not None]
            if vals:
                print(f"{key}: mean {np.mean(vals):.2f}, median {np.median(vals):.2f}")


if __name__ == "__main__":
    main()
