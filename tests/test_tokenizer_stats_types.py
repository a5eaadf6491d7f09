"""Tokenizer statistics per agent type, the Verlet range suggestion and the type filter."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from motionlm.features import FeatureConfig
from motionlm.scene import AGENT_TYPES
from motionlm.tokenizer import TokenizerError, VerletConfig, VerletTokenizer, build_tokenizer
from motionlm.tokenizer.stats import (
    QUANTILE_LEVELS,
    format_type_table,
    local_actions,
    reconstruction_stats,
    sample_typed_windows,
    step_deltas,
    suggest_verlet_range,
    windows_to_batch,
)
from tests.fixtures import typed_scenes

BOUND = 0.1 * math.sqrt(2) + 1e-4  # default Verlet: w / 2 per axis, unclipped


@pytest.fixture(scope="module")
def typed():
    scenes = typed_scenes(3)
    windows, kinds = sample_typed_windows(scenes, FeatureConfig(), max_windows=300, seed=0)
    return scenes, windows, kinds


def test_typed_windows_carry_each_modeled_agents_type(typed):
    scenes, windows, kinds = typed
    assert len(windows) == 129 and kinds.shape == (129, 4)
    one = scenes[0]
    ws, ks = sample_typed_windows([one], FeatureConfig(), 100, 0)
    for w, k in zip(ws, ks):
        idx = w.agent_index[:4]
        assert (k[idx < 0] == -1).all()
        assert (k[idx >= 0] == one.tracks.agent_type[idx[idx >= 0]]).all()
    assert (ks >= 0).sum() > len(ws)  # neighbours are typed too
    ped = AGENT_TYPES.index("pedestrian")
    only, kp = sample_typed_windows(typed[0], FeatureConfig(), 300, 0, types=["pedestrian"])
    assert len(only) > 0 and (kp[:, 0] == ped).all()
    with pytest.raises(TokenizerError, match="'bus'"):
        sample_typed_windows(typed[0], FeatureConfig(), 10, 0, types=["bus"])


def test_per_type_report(typed):
    _, windows, kinds = typed
    rep = reconstruction_stats(VerletTokenizer(), windows, agent_types=kinds)
    bt = rep["by_type"]
    assert list(bt) == ["car", "truck", "pedestrian", "cyclist"]  # no "other" in the scenes
    assert sum(r["agent_windows"] for r in bt.values()) == rep["agents"] == 413
    assert sum(r["tokens"] for r in bt.values()) == rep["tokens"] == 3993
    # the 48 m/s car moves 24 m per token, beyond +-22 m: every one of its steps clips
    assert bt["car"]["clip_rate"] == pytest.approx(0.39665, abs=1e-4)
    for name in ("truck", "pedestrian", "cyclist"):
        assert bt[name]["clip_rate"] == 0.0
    for name, r in bt.items():
        h = r["horizons"]
        assert [h[k]["token"] for k in ("1s", "3s", "5s", "8s")] == [2, 6, 10, 16]
        for k, x in h.items():
            if x["count_unclipped"]:
                assert x["max_unclipped"] <= BOUND, (name, k)
    assert bt["car"]["horizons"]["8s"]["max"] == pytest.approx(32.0, abs=1e-3)  # 16 x 2 m
    assert bt["pedestrian"]["horizons"]["8s"]["count"] == 0  # it appears at 2 s
    assert bt["pedestrian"]["horizons"]["1s"]["max"] <= BOUND
    q = bt["car"]["delta_quantiles"]
    assert list(q["delta"]) == [f"{x:g}" for x in QUANTILE_LEVELS]
    assert q["delta"]["1"] == pytest.approx(24.0, abs=1e-3)
    assert bt["pedestrian"]["delta_quantiles"]["delta"]["1"] < 0.8
    table = format_type_table(bt)
    assert "| type | agent windows | tokens | clipped % | 1s mean / max |" in table
    assert "| car | 159 | 1611 | 39.665 |" in table
    assert table.count("| pedestrian | 63 |") == 2  # all, then unclipped


def test_step_deltas_of_constant_velocity():
    scenes = typed_scenes(1)
    windows, kinds = sample_typed_windows(scenes, FeatureConfig(), 100, 0)
    b = windows_to_batch(windows)
    delta, chx, chy = step_deltas(b)
    truck = (kinds == AGENT_TYPES.index("truck")) & b.future_valid[..., 0].numpy()
    v = b.future_valid.numpy() & truck[..., None]
    assert np.allclose(delta[v], 10.0, atol=1e-3)  # 20 m/s x 0.5 s
    assert np.abs(chx[v]).max() < 1e-3 and np.abs(chy[v]).max() < 1e-3


def test_suggestion_meets_the_clip_target(typed):
    _, windows, kinds = typed
    rep = reconstruction_stats(VerletTokenizer(), windows, agent_types=kinds)
    sug = suggest_verlet_range(rep, clip_target=0.005)
    car = sug["per_type"]["car"]
    assert car["delta_max"] == pytest.approx(24.2) and car["delta_bins"] == 243
    assert sug["per_type"]["pedestrian"]["delta_max"] == pytest.approx(0.8)
    assert sug["per_type"]["truck"]["delta_max"] == pytest.approx(10.2)
    cfg = sug["config"]
    assert sug["types"] == ["car", "truck"]
    assert (cfg["delta_min"], cfg["delta_max"], cfg["delta_bins"]) == (-24.2, 24.2, 243)
    tok = build_tokenizer(cfg)
    assert tok.cfg.bin_width == pytest.approx(VerletConfig().bin_width)
    check = reconstruction_stats(tok, windows, agent_types=kinds)["by_type"]
    assert check["car"]["clip_rate"] <= 0.005 and check["truck"]["clip_rate"] <= 0.005
    # the change budget: a quarter of the target per axis, read at the 0.999 level
    assert car["quantile_levels"] == {"delta": 0.998, "change": 0.999}
    with pytest.raises(TokenizerError, match="clip_target"):
        suggest_verlet_range(rep, clip_target=0.0)


def test_local_actions_keep_mask(typed):
    _, windows, kinds = typed
    allv = local_actions(windows)
    veh = np.isin(kinds, [0, 1])
    some = local_actions(windows, veh)
    b = windows_to_batch(windows)
    assert some.shape[0] == int((b.future_valid.numpy() & veh[..., None]).sum())
    assert 0 < some.shape[0] < allv.shape[0]


def test_cli_stats_suggest_and_fit_types(tmp_path, capsys):
    from motionlm.cli import main
    from motionlm.dataset import write_dataset

    data = write_dataset(tmp_path / "typed", typed_scenes(3))
    out = tmp_path / "stats.json"
    args = ["tokenizer", "stats", "--data", str(data), "--max-windows", "300", "--suggest"]
    assert main([*args, "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| car |" in text and "smallest Verlet ranges" in text
    assert 'tokenizer={"kind":"verlet"' in text
    rep = json.loads(out.read_text())
    assert set(rep["by_type"]) == {"car", "truck", "pedestrian", "cyclist"}
    assert rep["suggestion"]["measured_clip_rate"]["car"] <= 0.005
    vocab = tmp_path / "v.safetensors"
    fit = ["tokenizer", "fit", "--data", str(data), "--size", "16", "--out", str(vocab)]
    assert main([*fit, "--types", "car,truck", "--max-windows", "200"]) == 0
    assert "actions of car, truck" in capsys.readouterr().out
    assert main([*fit, "--types", "car,bus"]) != 0
    assert "'bus'" in capsys.readouterr().err
