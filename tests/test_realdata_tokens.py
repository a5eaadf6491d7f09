"""The default Verlet tokenizer's round trip on the real tracks of the WOMD and AV2 fixtures.

Windows are cut from both logged scenes (WOMD 91 steps, AV2 110) at every token step
(t0 = 5, 10, 15, ... scene steps) with every agent valid there as the centre: each (agent, t0)
pair is counted once, as the centre agent (slot 0) of its window. The futures are encoded and
decoded with `build_tokenizer({"kind": "verlet"})`; per agent type the test measures the share
of clipped token steps and the round-trip position error up to 1, 3, 5 and 8 s. Without
clipping the Verlet grid keeps every decoded waypoint within w / 2 = 0.1 m per axis of its
target (0.141 m), so the 0.15 m goal must hold for every unclipped agent, real noise or not.

Run `pytest -s tests/test_realdata_tokens.py` to see the per-type table it measures.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from motionlm.features import FeatureConfig
from motionlm.realdata import list_records, read_record
from motionlm.scene import AGENT_TYPES, VEHICLE_TYPES
from motionlm.tokenizer import build_tokenizer
from motionlm.tokenizer.stats import reconstruction_stats, sample_typed_windows, windows_to_batch
from tests.realdata_paths import AV2_DIR, WOMD_FILE

TOK = build_tokenizer({"kind": "verlet"})
HORIZONS_S = (1, 3, 5, 8)
GOAL_M = 0.15  # round-trip position error goal at every horizon (unclipped agents)
CLIP_GOAL = 0.005  # share of clipped token steps the default range should stay under


@pytest.fixture(scope="module")
def windows():
    """{fixture: (windows, (W, A) agent types with only the centre slot typed)}."""
    out = {}
    for fmt, path in (("womd", WOMD_FILE), ("av2", AV2_DIR)):
        scene = read_record(list_records(fmt, [str(path)])[0])
        ws, kinds = sample_typed_windows(
            [scene], FeatureConfig(), max_windows=100_000, seed=0, stride_steps=5
        )
        kinds = kinds.copy()
        kinds[:, 1:] = -1  # count each (agent, t0) once: as the centre of its own window
        out[fmt] = (ws, kinds)
    return out


def round_trip(ws, kinds) -> dict[str, dict]:
    """Per agent type: agent windows, tokens, clip rate, and per horizon the agents that reach
    it, those of them with no clipped step so far, and the largest error over all steps up to
    it of the unclipped ones (metres)."""
    b = windows_to_batch(ws)
    with torch.no_grad():
        enc = TOK.encode(b.future_xy, b.future_valid, b.start, future_heading=b.future_heading)
        xy, _ = TOK.decode(enc.tokens, b.start, enc.valid)
    err = torch.linalg.vector_norm(xy.double() - b.future_xy.double(), dim=-1).numpy()
    valid = enc.valid.numpy()
    clipped = enc.clipped.numpy() & valid
    out: dict[str, dict] = {}
    for ti, name in enumerate(AGENT_TYPES):
        m = (kinds == ti) & valid[..., 0]
        if not m.any():
            continue
        v = valid & m[..., None]
        row = {
            "agent_windows": int(m.sum()),
            "tokens": int(v.sum()),
            "clipped": int(clipped[v].sum()),
            "clip_rate": float(clipped[v].sum()) / int(v.sum()),
        }
        for h in HORIZONS_S:
            k = round(h / TOK.token_dt)
            reach = v[..., k - 1]  # the agent's future is logged up to h
            clean = reach & ~clipped[..., :k].any(-1)
            e = err[..., :k][clean]
            row[f"{h}s"] = {
                "count": int(reach.sum()),
                "unclipped": int(clean.sum()),
                "max_unclipped": float(e.max()) if e.size else float("nan"),
            }
        out[name] = row
    return out


def pooled(rows: list[dict[str, dict]], types: tuple[str, ...]) -> tuple[int, int]:
    """(clipped, tokens) summed over the fixtures' rows of `types`."""
    c = sum(r[t]["clipped"] for r in rows for t in types if t in r)
    n = sum(r[t]["tokens"] for r in rows for t in types if t in r)
    return c, n


def table(title: str, rows: dict[str, dict]) -> str:
    hs = " | ".join(f"{h} s max unclipped (n)" for h in HORIZONS_S)
    lines = [title, f"| type | agent windows | tokens | clipped % | {hs} |"]
    for name, r in rows.items():
        cells = " | ".join(
            f"{r[f'{h}s']['max_unclipped']:.3f} ({r[f'{h}s']['unclipped']})" for h in HORIZONS_S
        )
        lines.append(
            f"| {name} | {r['agent_windows']} | {r['tokens']} | {100 * r['clip_rate']:.3f} "
            f"| {cells} |"
        )
    return "\n".join(lines)


def test_verlet_round_trip_on_real_tracks_per_agent_type(windows):
    (ww, wk), (aw, ak) = windows["womd"], windows["av2"]
    rows = {
        "womd": round_trip(ww, wk),
        "av2": round_trip(aw, ak),
        "both": round_trip(ww + aw, np.concatenate([wk, ak])),
    }
    for title, r in rows.items():
        print("\n" + table(f"default Verlet round trip, {title}:", r))
    both = rows["both"]

    # Every (agent, t0) of both logs once: 864 WOMD and 444 AV2 windows, of which 808 and 406
    # have a centre agent with a logged future token (the others leave right after t0).
    assert len(ww) == 864 and len(aw) == 444
    assert sum(r["agent_windows"] for r in both.values()) == 808 + 406
    assert set(rows["womd"]) == {"car", "truck", "pedestrian", "cyclist"}
    assert set(rows["av2"]) == {"car", "other", "pedestrian", "cyclist"}

    # The per-type clip rate of motionlm.tokenizer.stats is the one measured here.
    rep = reconstruction_stats(TOK, ww + aw, agent_types=np.concatenate([wk, ak]))
    for name, r in both.items():
        assert 0.0 <= r["clip_rate"] <= 1.0
        assert rep["by_type"][name]["clip_rate"] == pytest.approx(r["clip_rate"], abs=1e-12)
        assert rep["by_type"][name]["tokens"] == r["tokens"]

    # Vehicles: every unclipped car / truck is within 0.15 m of its log at every step up to
    # 8 s (the Verlet bound: 0.141 m), and there are many of them at 8 s.
    for h in HORIZONS_S:
        e = [
            both[t][f"{h}s"]["max_unclipped"]
            for t in VEHICLE_TYPES
            if both[t][f"{h}s"]["unclipped"]
        ]
        assert e and max(e) <= GOAL_M, (h, e)
    assert both["car"]["8s"]["unclipped"] == 88  # 49 WOMD + 39 AV2 cars logged through 8 s
    # Vehicle clip rate: under 0.5 % of the token steps over both logs (measured 15 of 7641).
    c, n = pooled([rows["womd"], rows["av2"]], VEHICLE_TYPES)
    assert (c, n) == (15, 7641) and c / n < CLIP_GOAL
    assert both["car"]["clip_rate"] < CLIP_GOAL
    assert rows["womd"]["car"]["clip_rate"] == 0.0
    # Measured above the 0.5 % goal, asserted at its measured value (not loosened): AV2's cars
    # clip 13 of 2398 steps (0.54 %), 10 of them one parked car (scene agent 7, logged speed
    # <= 0.1 m/s) whose box jumps ~3.5 m along its heading and back within 1.5 s, a tracker
    # artefact: a change of delta of 3.1 m per 0.5 s, beyond the +-1.8 m longitudinal Verlet
    # range. WOMD's one truck (14.7 m, logged for 2.2 s; its box jitters by ~0.5 m per 0.1 s)
    # clips 2 of its 6 steps, so no truck window is unclipped at 1 s or later.
    assert rows["av2"]["car"]["clipped"] == 13 and rows["av2"]["car"]["tokens"] == 2398
    assert rows["womd"]["truck"]["clipped"] == 2 and rows["womd"]["truck"]["tokens"] == 6

    # Pedestrians: no step clips (they move < 1 m per token), every one is within 0.15 m at
    # every horizon they reach, and WOMD's are logged through 8 s.
    ped = both["pedestrian"]
    assert ped["clip_rate"] == 0.0
    for h in HORIZONS_S:
        assert ped[f"{h}s"]["unclipped"] == ped[f"{h}s"]["count"]
        assert ped[f"{h}s"]["max_unclipped"] <= GOAL_M, h
    assert ped["8s"]["count"] == 6
    # Cyclists and "other" objects are within the same bound where they are logged.
    for name in ("cyclist", "other"):
        for h in HORIZONS_S:
            if both[name][f"{h}s"]["unclipped"]:
                assert both[name][f"{h}s"]["max_unclipped"] <= GOAL_M, (name, h)
