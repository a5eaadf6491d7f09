"""DAgger rounds driven on a condition suite: round-robin rollouts in each condition's env,
config and mix, a round evaluation per condition, labels that name their condition."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.test_dagger import Fakes

# Two tiny conditions: a 2-lane highway with 3 cars, and the merge road; 2 s episodes.
TINY_SUITE = {
    "suite": {"name": "tiny", "seed": 0, "episodes": 2},
    "condition": [
        {
            "name": "highway-2",
            "env": "highway",
            "env_config": {"lanes_count": 2, "vehicles_count": 3, "duration": 2},
        },
        {"name": "merge", "env": "merge", "env_config": {"duration": 2}},
    ],
}
HIGHWAY_2 = {"lanes_count": 2, "vehicles_count": 3, "duration": 2}


class SuiteFakes(Fakes):
    """Fakes that record every env built for rollouts and every evaluation call."""

    def __init__(self) -> None:
        super().__init__()
        self.built: list[tuple[str, dict, int | None]] = []
        self.evals: list[tuple[str, str, dict, int, int]] = []

    def make_env(self, cfg):
        from motionlm.train.dagger.rounds import _make_env  # the default: env, config, mix

        env = _make_env(cfg)
        lanes = env.unwrapped.config.get("lanes_count")  # merge-v0 has a fixed road
        self.built.append((cfg.env, dict(cfg.env_overrides), lanes))
        return env

    def evaluate(self, ckpt, out, cfg):
        assert cfg.suite is None  # the hook sees one condition's plain config
        self.evals.append(
            (out.parent.name, out.name, dict(cfg.env_overrides), cfg.eval_episodes, cfg.eval_seed)
        )
        merge = cfg.env == "merge-v0"
        return {
            "collision_rate": 0.5 if merge else 0.0,
            "offroad_rate": 0.0,
            "progress_m": 40.0 if merge else 60.0,
            "hard_brake_rate": 0.25 if merge else 0.0,
            "mean_abs_jerk": 2.0 if merge else 1.0,
        }

    def hooks(self):
        from motionlm.train.dagger import RoundHooks

        return RoundHooks(self.make_learner, self.finetune, self.evaluate, make_env=self.make_env)


def _cfg(**kw):
    from motionlm.train.dagger import DaggerConfig

    base = dict(
        rounds=1, episodes=4, suite=TINY_SUITE, label_horizon_s=2.0, eval_episodes=2, eval_init=True
    )
    base.update(kw)
    return DaggerConfig(**base)


def test_suite_round_robin_rollouts_labels_and_per_condition_evaluation(tmp_path):
    from motionlm.dataset import Dataset
    from motionlm.train.dagger import DaggerError, load_labels, run_dagger

    fakes = SuiteFakes()
    run = tmp_path / "run"
    rows = run_dagger(_cfg(), "init-ckpt", run, hooks=fakes.hooks())
    # One env per condition configuration, built once and reused for the second episode.
    assert fakes.built == [("highway-v0", HIGHWAY_2, 2), ("merge-v0", {"duration": 2}, None)]
    rdir = run / "rounds" / "000"
    # Round robin: seeds 200000..200003 -> highway-2, merge, highway-2, merge.
    scenes = list(Dataset(rdir))
    assert [sc.seed for sc in scenes] == [200000, 200001, 200002, 200003]
    assert [sc.env for sc in scenes] == ["highway-v0", "merge-v0", "highway-v0", "merge-v0"]
    # 2 s at 10 Hz (or fewer steps after a crash), every actor recorded.
    assert all(sc.tracks.num_steps <= 21 for sc in scenes)
    assert scenes[0].tracks.num_agents == 1 + 3  # the ego and the condition's vehicles_count
    # Every car starts on one of the 2 lane centres (y = 0 or 4 m).
    assert set(np.round(scenes[0].tracks.xy[:, 0, 1], 3).tolist()) <= {0.0, 4.0}
    info = json.loads((rdir / "meta" / "info.json").read_text())["extra"]["dagger"]
    assert info["suite"] == "tiny"
    assert [c["condition"] for c in info["scene_conditions"]] == ["highway-2", "merge"] * 2
    assert info["scene_conditions"][0]["env_config"] == HIGHWAY_2
    assert info["scene_conditions"][1] == {
        "seed": 200001,
        "condition": "merge",
        "env": "merge-v0",
        "env_config": {"duration": 2},
        "mix": "none",
    }
    # Labels name their condition: per scene in the metadata, per label as an index.
    arrays, meta = load_labels(rdir / "labels.safetensors")
    assert meta["conditions"] == ["highway-2", "merge", "highway-2", "merge"]
    assert meta["condition_names"] == ["highway-2", "merge"]
    names = np.array(meta["condition_names"])[arrays["condition"]]
    assert (names == np.array(meta["conditions"])[arrays["scene"]]).all()
    row = rows[-1]
    assert row["round"] == 0 and row["condition_episodes"] == {"highway-2": 2, "merge": 2}
    per_label = {n: int((names == n).sum()) for n in ("highway-2", "merge")}
    assert row["condition_labels"] == per_label and sum(per_label.values()) == row["labels"] > 0
    # beta 1 (round 0): every replan (each 5 steps) of every episode is labelled.
    steps = [sc.tracks.num_steps - 1 for sc in scenes]
    assert row["labels"] == sum(-(-s // 5) for s in steps)
    # Evaluation: init and round 0, 2 episodes from eval_seed 100000 in each condition.
    assert fakes.evals == [
        ("eval_init", "highway-2", HIGHWAY_2, 2, 100000),
        ("eval_init", "merge", {"duration": 2}, 2, 100000),
        ("eval", "highway-2", HIGHWAY_2, 2, 100000),
        ("eval", "merge", {"duration": 2}, 2, 100000),
    ]
    for r in rows:  # init and round 0
        assert r["conditions"]["merge"]["collision_rate"] == 0.5
        assert r["conditions"]["highway-2"]["progress_m"] == 60.0
        assert r["conditions"]["merge"]["mean_abs_jerk"] == 2.0
        assert r["collision_rate"] == pytest.approx(0.25)  # mean over the two conditions
        assert r["progress_m"] == pytest.approx(50.0)
    saved = json.loads((run / "rounds.json").read_text())
    assert saved[1]["conditions"]["merge"]["hard_brake_rate"] == 0.25
    md = (run / "rounds.md").read_text()
    assert "## Condition highway-2" in md and "## Condition merge" in md
    assert "| 0 | 0.5 | 0 | 40 | 0.25 | 2 | 2 | " in md  # merge, round 0
    # The suite's content is the run's identity: a changed condition is refused.
    assert json.loads((run / "config.json").read_text())["suite"] == TINY_SUITE
    changed = json.loads(json.dumps(TINY_SUITE))
    changed["condition"][0]["env_config"]["vehicles_count"] = 4
    with pytest.raises(DaggerError, match="different 'suite'"):
        run_dagger(_cfg(rounds=2, suite=changed), "init-ckpt", run, hooks=SuiteFakes().hooks())
    # The same suite resumes (nothing left to do for rounds=1).
    assert len(run_dagger(_cfg(), "init-ckpt", run, hooks=SuiteFakes().hooks())) == 2


def test_suite_lockstep_envs_match_one_at_a_time_and_worker_cache_is_bounded():
    """envs_per_worker=2 steps a highway and a merge episode side by side: the same logs as
    one env at a time; a worker keeps envs for at most MAX_CONDITION_ENVS configurations."""
    from motionlm.train.dagger.rounds import (
        MAX_CONDITION_ENVS,
        _rollout_close,
        _rollout_init,
        _rollout_task,
    )

    fakes = SuiteFakes()
    cfg = _cfg(episodes=2)
    one = _rollout_init(cfg, "x", fakes.make_env, None, fakes.make_learner, 1)
    logs1 = _rollout_task(one, ([200000], 1.0, 0)) + _rollout_task(one, ([200001], 1.0, 0))
    two = _rollout_init(cfg, "x", fakes.make_env, None, fakes.make_learner, 2)
    logs2 = _rollout_task(two, ([200000, 200001], 1.0, 0))
    assert [lg.scene.env for lg in logs2] == ["highway-v0", "merge-v0"]
    for a, b in zip(logs1, logs2, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.scene.tracks.xy, b.scene.tracks.xy)
        assert len(a.labels) == len(b.labels) > 0
    _rollout_close(two)  # the reverse order of init: each close restores what its init found
    _rollout_close(one)
    # Six highway configurations (vehicles_count 1..6), one episode each.
    six = {
        "suite": {"name": "six", "seed": 0},
        "condition": [
            {"name": f"v{n}", "env_config": {"vehicles_count": n, "duration": 1}}
            for n in range(1, 7)
        ],
    }
    fakes = SuiteFakes()
    state = _rollout_init(
        _cfg(episodes=6, suite=six), "x", fakes.make_env, None, fakes.make_learner, 1
    )
    for s in range(200000, 200006):
        (env,) = state.envs_for([s])
        assert env.unwrapped.config["vehicles_count"] == s - 200000 + 1
    assert len(fakes.built) == 6 and len(state.cached) == MAX_CONDITION_ENVS == 4
    assert len(state.experts) == 4  # the evicted envs' experts went with them
    (again,) = state.envs_for([200005])  # the newest configuration: cached, not rebuilt
    assert len(fakes.built) == 6 and again.unwrapped.config["vehicles_count"] == 6
    _rollout_close(state)


def test_rollout_worker_runs_one_torch_thread_and_restores_the_count():
    """A rollout worker steps its episodes on one intra-op thread (two workers with a thread
    per core each oversubscribe a small CPU) and gives the process its count back on close."""
    import torch

    from motionlm.train.dagger.rounds import _rollout_close, _rollout_init

    before = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        fakes = SuiteFakes()
        state = _rollout_init(_cfg(episodes=2), "x", fakes.make_env, None, fakes.make_learner, 1)
        assert torch.get_num_threads() == 1 and state.threads == 3
        _rollout_close(state)
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)


def test_suite_config_errors_name_the_fields():
    from motionlm.train.dagger import DaggerError

    with pytest.raises(DaggerError, match=r"suite sets the env.*drop mix"):
        _cfg(mix={"idm": 1.0})
    with pytest.raises(DaggerError, match=r"drop env / env_overrides"):
        _cfg(env="merge", env_overrides={"duration": 3})
    with pytest.raises(DaggerError, match="env=replay does not take a suite"):
        _cfg(env="replay", env_overrides={"data": ["d"]})
    with pytest.raises(DaggerError, match=r"episodes \(1\) < the 2 conditions of suite 'tiny'"):
        _cfg(episodes=1)
    bad = json.loads(json.dumps(TINY_SUITE))
    bad["condition"][0]["env_config"]["lanes_cont"] = 2
    with pytest.raises(DaggerError, match=r"env_config.lanes_cont.*did you mean 'lanes_count'"):
        _cfg(suite=bad)


def test_cli_suite_and_conditions(tmp_path):
    import argparse

    from motionlm.cli.dagger import add_cli, config_from_args
    from motionlm.train.dagger import DaggerError

    p = argparse.ArgumentParser()
    add_cli(p)
    base = "--init x --data d --out o".split()
    cfg = config_from_args(
        p.parse_args(
            [*base, "--suite", "default", "--conditions", "merge,train", "--episodes", "2"]
        )
    )
    assert [c["name"] for c in cfg.suite["condition"]] == ["train", "merge"]  # suite order
    assert cfg.suite["condition"][1]["env"] == "merge-v0" and cfg.env == "highway-v0"
    f = tmp_path / "tiny.toml"
    f.write_text(
        '[suite]\nname = "tiny"\nseed = 0\n[[condition]]\nname = "m"\nenv = "merge"\n'
        "[condition.env_config]\nduration = 2\n"
    )
    cfg = config_from_args(p.parse_args([*base, "--suite", str(f)]))
    assert cfg.suite["condition"][0]["env_config"] == {"duration": 2}
    with pytest.raises(DaggerError, match="--conditions selects conditions of a --suite"):
        config_from_args(p.parse_args([*base, "--conditions", "merge"]))
    with pytest.raises(DaggerError, match="has no condition 'nope'"):
        config_from_args(p.parse_args([*base, "--suite", "default", "--conditions", "nope"]))
    with pytest.raises(DaggerError, match="drop env"):
        config_from_args(p.parse_args([*base, "--suite", str(f), "--env", "merge"]))
