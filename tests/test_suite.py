"""`motionlm eval --suite`: every policy on every condition of a suite (motionlm.eval.suite)."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

import motionlm.eval.suite as suite_mod
from motionlm.eval.suite import (
    cell_stats,
    check_goals,
    evaluate_suite,
    mean_stats,
    paired_stats,
    rate_stats,
    suite_policies,
)
from motionlm.sim.conditions import SuiteError, load_suite

TINY_SUITE = """
[suite]
name = "tiny"
seed = 910000
episodes = 3

[[condition]]
name = "two-lanes"
env = "highway"
[condition.env_config]
lanes_count = 2
vehicles_count = 4
duration = 2

[[condition]]
name = "merge"
env = "merge"
[condition.env_config]
duration = 2
"""
POLICIES = ["expert", "constant-velocity"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny suite evaluated once (2 conditions x 2 policies x 2 episodes): (suite, out, res)."""
    root = tmp_path_factory.mktemp("suite")
    (root / "tiny.toml").write_text(TINY_SUITE)
    suite = load_suite(root / "tiny.toml")
    out = root / "out"
    res = evaluate_suite(["constant-velocity"], suite, out, episodes=2, progress=False)
    return suite, out, res


def test_suite_json_holds_every_cell_with_standard_errors(tiny):
    suite, out, _ = tiny
    saved = json.loads((out / "suite.json").read_text())
    assert saved["suite"] == suite.to_dict() and saved["suite"]["suite"]["episodes"] == 3
    assert saved["episodes"] == 2 and saved["seeds"] == [910000, 910001]
    # The expert was added (progress is measured against it) after the asked-for policy.
    assert list(saved["policies"]) == ["constant-velocity", "expert"]
    assert saved["reference"] == "expert"
    assert list(saved["cells"]) == ["two-lanes", "merge"]
    for cond in ("two-lanes", "merge"):
        for pol in ("constant-velocity", "expert"):
            cell = saved["cells"][cond][pol]
            assert cell["episodes"] == 2 and cell["dir"] == f"{cond}/{pol}"
            assert cell["reused"] is False
            for key in ("collision_rate", "offroad_rate", "progress_m", "progress_pct"):
                assert f"{key}_se" in cell
            m = json.loads((out / cond / pol / "metrics.json").read_text())
            assert m["seeds"] == [910000, 910001] and m["config"]["policy_spec"] == pol
        # The expert's progress is exactly 100 % of itself; its goals hold trivially.
        assert saved["cells"][cond]["expert"]["progress_pct"] == 100.0
        assert saved["goals"]["cells"][cond]["expert"]["pass"] is True
    m = json.loads((out / "merge" / "expert" / "metrics.json").read_text())
    assert m["config"]["env"] == "merge-v0" and m["config"]["env_overrides"] == {"duration": 2}
    # Cell numbers are those of the episodes: 20 steps of 0.1 s at highway speeds.
    rows = [json.loads(x) for x in (out / "merge/expert/episodes.jsonl").read_text().splitlines()]
    assert saved["cells"]["merge"]["expert"]["progress_m"] == pytest.approx(
        sum(r["progress_m"] for r in rows) / 2
    )
    assert saved["cells"]["merge"]["expert"]["progress_m"] > 20.0
    assert saved["goals"]["rules"] == {
        "collision_margin": 0.02,
        "offroad_margin": 0.0,
        "progress_pct": 95.0,
    }
    md = (out / "suite.md").read_text()
    assert md.count("| two-lanes |") == 2 and md.count("| merge |") == 2
    assert "±" in md and "reference" in md
    assert (out / "suite.png").stat().st_size > 10_000


def test_standard_errors_on_hand_built_rows():
    p, se = rate_stats([0.0, 1.0, 0.0, 0.0])
    assert p == 0.25 and se == pytest.approx(math.sqrt(0.25 * 0.75 / 4))
    assert rate_stats([0.0, 0.0]) == (0.0, 0.0)
    m, se = mean_stats([10.0, 20.0, 30.0, float("nan")])  # NaN skipped: n = 3
    assert m == 20.0 and se == pytest.approx(10.0 / math.sqrt(3))
    assert math.isnan(mean_stats([5.0])[1])  # one episode: no sample std
    rows = [
        {"collision": 1.0, "offroad": 0.0, "progress_m": 100.0, "hard_brake": 0.0,
         "mean_abs_jerk": 1.0},
        {"collision": 0.0, "offroad": 0.0, "progress_m": 200.0, "hard_brake": 1.0,
         "mean_abs_jerk": 3.0},
    ]  # fmt: skip
    c = cell_stats(rows)
    assert c["episodes"] == 2 and c["collision_rate"] == 0.5 and c["offroad_rate_se"] == 0.0
    assert c["collision_rate_se"] == pytest.approx(math.sqrt(0.5 * 0.5 / 2))
    assert c["progress_m"] == 150.0 and c["progress_m_se"] == pytest.approx(50.0)
    assert c["mean_abs_jerk"] == 2.0 and c["mean_abs_jerk_se"] == pytest.approx(1.0)


def test_goals_against_the_expert():
    expert = {"collision_rate": 0.0, "offroad_rate": 0.01, "progress_m": 1000.0}

    def cell(collision=0.0, offroad=0.0, progress=1000.0):
        return {"collision_rate": collision, "offroad_rate": offroad, "progress_m": progress}

    assert check_goals(cell(collision=0.02), expert)["pass"] is True
    g = check_goals(cell(collision=0.03), expert)
    assert g == {"collision": False, "offroad": True, "progress": True, "pass": False}
    assert check_goals(cell(offroad=0.01), expert)["offroad"] is True
    assert check_goals(cell(offroad=0.02), expert)["offroad"] is False
    assert check_goals(cell(progress=950.0), expert)["progress"] is True
    assert check_goals(cell(progress=949.0), expert)["progress"] is False  # 94.9 %
    assert check_goals({**cell(), "progress_pct": 94.9}, expert)["progress"] is False
    assert check_goals({**cell(), "collision_rate": float("nan")}, expert)["collision"] is False


def _rows(collisions, progress, seed=910000):
    return [
        {"seed": seed + i, "collision": float(c), "offroad": 0.0, "progress_m": float(p)}
        for i, (c, p) in enumerate(zip(collisions, progress))
    ]


def test_paired_differences_seed_by_seed():
    """Differences per seed: the shared start-to-start spread cancels, so a 10 m gain on every
    start counts although the cells' own SEs (about 130 m) overlap."""
    base = _rows([1, 0, 0, 0], [100.0, 300.0, 500.0, 700.0])
    better = _rows([0, 0, 0, 0], [110.0, 310.0, 510.0, 710.0])
    p = paired_stats(better, base, expert_progress_m=1000.0)
    assert p["episodes"] == 4
    assert p["collision"][0] == -0.25 and p["collision"][1] == pytest.approx(0.25)  # 1 SE
    assert p["offroad"] == [0.0, 0.0]
    assert p["progress_pct"] == [pytest.approx(1.0), 0.0]  # +1 point on every seed
    assert p["verdict"] == "better"
    assert paired_stats(base, better, 1000.0)["verdict"] == "worse"
    assert paired_stats(base, base, 1000.0)["verdict"] == "no difference"
    # Seed order does not matter; a noisy gain within 2 SE is no difference.
    noisy = _rows([1, 0, 0, 0], [140.0, 280.0, 530.0, 690.0])  # diffs +40 -20 +30 -10
    q = paired_stats(list(reversed(noisy)), base, 1000.0)
    assert q["progress_pct"][0] == pytest.approx(1.0)
    assert q["progress_pct"][1] == pytest.approx(
        float(np.std([4.0, -2.0, 3.0, -1.0], ddof=1)) / 2.0
    )
    assert q["verdict"] == "no difference"
    # Fewer crashes but less progress beyond 2 SE on every seed: mixed.
    mixed = _rows([0, 0, 0, 0], [90.0, 290.0, 490.0, 690.0])
    base4 = _rows([1, 1, 1, 1], [100.0, 300.0, 500.0, 700.0])
    assert paired_stats(mixed, base4, 1000.0)["verdict"] == "mixed"
    with pytest.raises(SuiteError, match=r"merge: x against y.*same seeds"):
        paired_stats(_rows([0], [1.0], seed=5), base, 1000.0, where="merge: x against y")


def test_compare_pairs_every_policy_with_the_named_one(tiny, tmp_path):
    """--compare: suite.json "paired" and a table in suite.md; the paired progress difference
    is the mean of the per-seed differences in % of the expert's mean progress."""
    import shutil

    suite, out, _ = tiny
    work = tmp_path / "copy"
    shutil.copytree(out, work)  # the finished cells are reused; perturbed-expert runs
    res = evaluate_suite(
        ["constant-velocity", "perturbed-expert"],
        suite,
        work,
        episodes=2,
        progress=False,
        compare="constant-velocity",
    )
    assert res["paired"]["against"] == "constant-velocity"
    for cond in ("two-lanes", "merge"):
        assert list(res["paired"]["cells"][cond]) == ["perturbed-expert"]  # never the expert

        def rows(pol, cond=cond):
            text = (work / cond / pol / "episodes.jsonl").read_text()
            return {r["seed"]: r for r in map(json.loads, text.splitlines())}

        a, b = rows("perturbed-expert"), rows("constant-velocity")
        ref = res["cells"][cond]["expert"]["progress_m"]
        want = [100.0 * (a[k]["progress_m"] - b[k]["progress_m"]) / ref for k in a]
        got = res["paired"]["cells"][cond]["perturbed-expert"]["progress_pct"]
        assert got[0] == pytest.approx(np.mean(want))
        assert got[1] == pytest.approx(np.std(want, ddof=1) / math.sqrt(2))
    md = (work / "suite.md").read_text()
    assert "Paired against `constant-velocity`" in md and "| merge | `perturbed-expert` |" in md
    assert "paired" not in evaluate_suite(["constant-velocity"], suite, work, episodes=2)
    with pytest.raises(SuiteError, match="--compare 'runs/ft' is not one of"):
        evaluate_suite(["constant-velocity"], suite, work, episodes=2, compare="runs/ft")


def test_a_second_run_reuses_every_cell(tiny, monkeypatch):
    suite, out, first = tiny
    calls = []
    monkeypatch.setattr(suite_mod, "evaluate", lambda *a, **k: calls.append(a))
    mtime = os.stat(out / "merge" / "expert" / "metrics.json").st_mtime_ns
    res = evaluate_suite(["constant-velocity", "expert"], suite, out, episodes=2, progress=False)
    assert calls == []
    assert os.stat(out / "merge" / "expert" / "metrics.json").st_mtime_ns == mtime
    assert all(c["reused"] for row in res["cells"].values() for c in row.values())
    assert (
        res["cells"]["merge"]["expert"]["progress_m"]
        == first["cells"]["merge"]["expert"]["progress_m"]
    )
    # An incomplete cell (metrics.json but no episodes.jsonl: interrupted between the two
    # writes) runs again; the fake evaluate restores the file it would have written.
    rows = (out / "merge" / "expert" / "episodes.jsonl").read_text()
    (out / "merge" / "expert" / "episodes.jsonl").unlink()

    def fake(spec, n, **kw):
        calls.append((spec, kw["env"]))
        (kw["out_dir"] / "episodes.jsonl").write_text(rows)

    monkeypatch.setattr(suite_mod, "evaluate", fake)
    evaluate_suite(["constant-velocity"], suite, out, episodes=2, progress=False)
    assert calls == [("expert", "merge-v0")]


def test_a_cell_with_another_config_is_an_error_naming_it(tiny, monkeypatch):
    suite, out, _ = tiny
    with pytest.raises(
        SuiteError, match=r"two-lanes/constant-velocity/metrics\.json: holds another .*seed"
    ):
        evaluate_suite(["constant-velocity"], suite, out, episodes=2, seed=5, progress=False)
    with pytest.raises(SuiteError, match="seeds differ"):  # 3 episodes: the seed list differs
        evaluate_suite(["constant-velocity"], suite, out, progress=False)
    before = json.loads((out / "two-lanes/expert/metrics.json").read_text())["seeds"]
    assert before == [910000, 910001]  # nothing ran: every cell is checked first
    calls = []

    def fake(spec, n, **kw):  # stands in for the re-run and stops the suite there
        calls.append((spec, n, kw["seed"], kw["out_dir"].relative_to(out).as_posix()))
        raise RuntimeError("stop")

    monkeypatch.setattr(suite_mod, "evaluate", fake)
    with pytest.raises(RuntimeError, match="stop"):  # overwrite: the cell runs again
        evaluate_suite(["expert"], suite, out, episodes=2, seed=5, overwrite=True, progress=False)
    assert calls == [("expert", 2, 5, "two-lanes/expert")]


ONE_CONDITION = """
[suite]
name = "one"
seed = 910000
episodes = 1

[[condition]]
name = "two-lanes"
env = "highway"
[condition.env_config]
lanes_count = 2
vehicles_count = 4
duration = 1
"""


def _tiny_model(directory, seed):
    import torch

    from motionlm.checkpoint import save_pretrained
    from motionlm.features import FeatureConfig
    from motionlm.model import ModelConfig, MotionLM
    from motionlm.tokenizer import build_tokenizer

    torch.manual_seed(seed)
    f = FeatureConfig()
    tok = build_tokenizer({"kind": "verlet"})
    cfg = ModelConfig.for_features(
        f, tok.vocab_size, d_model=16, num_heads=2, enc_layers=0, dec_layers=1, num_latents=4
    )
    return save_pretrained(directory, MotionLM(cfg), tok, f)


def test_policy_fingerprint_follows_the_files_and_the_resolved_controller(tmp_path):
    from motionlm.agent.controller import ControllerConfig
    from motionlm.agent.policy import policy_fingerprint

    model = _tiny_model(tmp_path / "m" / "pretrained_model", seed=0)
    a = policy_fingerprint(tmp_path / "m")
    assert a == policy_fingerprint(model)  # the run / pretrained_model dir: the same files
    assert len(a["policy_digest"]) == 16
    assert a["controller"]["longitudinal"] == ControllerConfig().longitudinal
    assert policy_fingerprint(tmp_path / "m", longitudinal="profile")["controller"] == {
        **a["controller"],
        "longitudinal": "profile",
    }
    _tiny_model(tmp_path / "m" / "pretrained_model", seed=1)  # retrained under the same path
    assert policy_fingerprint(tmp_path / "m")["policy_digest"] != a["policy_digest"]
    assert policy_fingerprint("expert") == {"policy_digest": None, "controller": None}
    assert policy_fingerprint("cv", longitudinal="profile")["controller"] == a["controller"]
    assert policy_fingerprint("expert-plan")["controller"] == a["controller"]
    with pytest.raises(ValueError, match="longitudinal"):
        policy_fingerprint(tmp_path / "m", longitudinal="cruise")


def test_a_model_cell_is_reused_by_its_files_not_its_path(tmp_path, monkeypatch, caplog):
    (tmp_path / "one.toml").write_text(ONE_CONDITION)
    suite = load_suite(tmp_path / "one.toml")
    _tiny_model(tmp_path / "m" / "pretrained_model", seed=0)
    spec, kw, out = str(tmp_path / "m"), {"num_rollouts": 2}, tmp_path / "out"
    first = evaluate_suite([spec], suite, out, policy_kwargs=kw, progress=False)
    cell = out / "two-lanes" / "m" / "metrics.json"
    saved = json.loads(cell.read_text())["config"]
    assert saved["policy_digest"] and saved["controller"]["longitudinal"] == "track"

    def refuse(*a, **k):
        raise AssertionError("a reusable cell ran again")

    monkeypatch.setattr(suite_mod, "evaluate", refuse)
    again = evaluate_suite([spec], suite, out, policy_kwargs=kw, progress=False)
    assert again["cells"]["two-lanes"]["m"]["reused"]
    assert (
        again["cells"]["two-lanes"]["m"]["progress_m"]
        == first["cells"]["two-lanes"]["m"]["progress_m"]
    )
    # Retrained under the same path: the digest differs, nothing runs, the file is named.
    _tiny_model(tmp_path / "m" / "pretrained_model", seed=1)
    with pytest.raises(SuiteError, match=r"two-lanes/m/metrics\.json: holds .*policy_digest"):
        evaluate_suite([spec], suite, out, policy_kwargs=kw, progress=False)
    # A changed controller default (here: the stored cell ran with another lookahead).
    _tiny_model(tmp_path / "m" / "pretrained_model", seed=0)
    m = json.loads(cell.read_text())
    m["config"]["controller"]["lookahead_s"] = 0.5
    cell.write_text(json.dumps(m))
    with pytest.raises(SuiteError, match="controller differ"):
        evaluate_suite([spec], suite, out, policy_kwargs=kw, progress=False)
    # A cell written before fingerprints were recorded: reused by its spec, with a warning.
    for k in ("policy_digest", "controller"):
        m["config"].pop(k)
    cell.write_text(json.dumps(m))
    with caplog.at_level("WARNING", logger=suite_mod.log.name):
        legacy = evaluate_suite([spec], suite, out, policy_kwargs=kw, progress=False)
    assert legacy["cells"]["two-lanes"]["m"]["reused"]
    assert "written before policy_digest and controller were recorded" in caplog.text


def test_sampling_suites_and_bad_policies_are_refused(tmp_path):
    with pytest.raises(
        SuiteError, match=r"'highway-sampled' samples config keys .*must not sample"
    ):
        evaluate_suite(["expert"], load_suite("cover"), tmp_path, episodes=1)
    assert not (tmp_path / "suite.json").exists()
    with pytest.raises(ValueError, match="not a model"):
        evaluate_suite([str(tmp_path / "nothing")], load_suite("default"), tmp_path, episodes=1)
    assert suite_policies(["cv", "cv", "Expert"]) == ["cv", "Expert"]
    assert suite_policies(["constant-velocity"]) == ["constant-velocity", "expert"]


def test_builtin_default_suite():
    suite = load_suite("default")
    names = suite.names()
    assert len(names) >= 8 and {"train", "merge", "roundabout"} <= set(names)
    assert suite.seed == 910000 and all(not c.sample for c in suite.conditions)
    assert suite.select(["roundabout", "merge"]).names() == ["merge", "roundabout"]


def test_cli_suite_writes_the_table_and_plot(tmp_path, capsys):
    from motionlm.cli import main

    (tmp_path / "tiny.toml").write_text(TINY_SUITE)
    out = tmp_path / "cli"
    argv = ["eval", "--suite", str(tmp_path / "tiny.toml"), "--model", "constant-velocity",
            "--conditions", "merge", "--episodes", "1", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "| merge | `constant-velocity` |" in printed and "| merge | `expert` |" in printed
    assert "two-lanes" not in printed
    res = json.loads((out / "suite.json").read_text())
    assert list(res["cells"]) == ["merge"] and res["episodes"] == 1
    assert res["seeds"] == [910000]  # the suite's seed
    assert "| merge | `expert` |" in (out / "suite.md").read_text()
    assert (out / "suite.png").stat().st_size > 10_000
    assert main(argv) == 0 and "2 cells reused" in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra, flag",
    [
        (["--env-config", "duration=3"], "--env-config"),
        (["--env", "merge"], "--env"),
        (["--mix", "default"], "--mix"),
        (["--open-loop"], "--open-loop"),
        (["--data", "d"], "--data"),
        (["--scenarios", "s"], "--scenarios"),
    ],
)
def test_cli_suite_conflicts_are_clear(tmp_path, capsys, extra, flag):
    from motionlm.cli import main

    argv = ["eval", "--suite", "default", "--model", "expert", "--out", str(tmp_path), *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--suite sets the env" in err and f"drop {flag}" in err
    assert not (tmp_path / "suite.json").exists()


def test_cli_suite_name_and_condition_errors(tmp_path, capsys):
    from motionlm.cli import main

    out = str(tmp_path)
    assert main(["eval", "--suite", "nope", "--model", "expert", "--out", out]) == 2
    assert "built-in suites are cover, default" in capsys.readouterr().err
    argv = ["eval", "--suite", "default", "--model", "expert", "--conditions", "moon", "--out", out]
    assert main(argv) == 2
    assert "has no condition 'moon'" in capsys.readouterr().err
    assert main(["eval", "--model", "expert", "--conditions", "merge", "--out", out]) == 2
    assert "--conditions is for --suite" in capsys.readouterr().err
    assert main(["eval", "--model", "expert", "--compare", "expert", "--out", out]) == 2
    assert "--compare is for --suite" in capsys.readouterr().err
    argv = ["eval", "--suite", "default", "--model", "expert", "--compare", "runs/x", "--out", out]
    assert main(argv) == 2
    assert (
        "--compare 'runs/x' is not one of the suite's policies: expert" in capsys.readouterr().err
    )
    assert not (tmp_path / "suite.json").exists()
