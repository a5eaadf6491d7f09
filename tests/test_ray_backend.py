"""The Ray backend of motionlm.parallel: the same bytes as the local process pool for
closed-loop evaluation (highway-env and the log replay), a DAgger round and collection; a
worker that dies mid-run has its items re-run and the run counts the restart.

One local Ray instance (2 CPUs) serves the whole module.
"""

from __future__ import annotations

import json
import operator
import subprocess
import sys

import pytest
import ray

from motionlm.parallel import ParallelError, run_ordered
from tests.test_export import _tiny_checkpoint

HIGHWAY = {"vehicles_count": 8, "duration": 2}
# Wall-time fields of an episode row and of metrics.json (they differ between any two runs),
# and how it ran (backend, restarts): everything else must match byte for byte.
ROW_TIMING = ("wall_s", "policy_s", "policy_ms_per_replan")
RUN_KEYS = ("wall_s", "episodes_per_s", "policy_time_share", "policy_ms_per_replan", "backend",
            "worker_restarts", "ray_connect_s")  # fmt: skip


@pytest.fixture(scope="module", autouse=True)
def ray_local():
    ray.init(num_cpus=2, include_dashboard=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return str(_tiny_checkpoint(tmp_path_factory.mktemp("ray_ckpt")))


def _crash_on_item(monkeypatch, tmp_path, n=2):
    """A Ray worker exits hard on its n-th item, once (the marker file)."""
    monkeypatch.setenv("MOTIONLM_TEST_EXIT_ON_ITEM", str(n))
    monkeypatch.setenv("MOTIONLM_TEST_EXIT_MARKER", str(tmp_path / "crashed"))


def _episodes(out):
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    return [json.dumps({k: v for k, v in r.items() if k not in ROW_TIMING}) for r in rows]


def _metrics(out):
    m = json.loads((out / "metrics.json").read_text())
    return {k: v for k, v in m.items() if k not in RUN_KEYS}


def _files(root):
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_runner_keeps_item_order_and_reraises_task_errors():
    run = run_ordered(operator.mul, range(9), workers=2, backend="ray", init=int, init_args=("3",))
    assert run.results == [3 * i for i in range(9)] and run.restarts == 0
    # A task's own exception is re-raised, not retried as a lost worker.
    with pytest.raises(ZeroDivisionError):
        run_ordered(operator.truediv, [1, 0], workers=2, backend="ray", init=int, init_args=("1",))


def test_missing_ray_names_the_extra_and_the_packages_do_not_import_it():
    with pytest.raises(ParallelError, match="backend must be one of local, ray"):
        run_ordered(operator.mul, [1], backend="dask")
    # A fresh interpreter: the packages import without Ray, and without Ray installed (None in
    # sys.modules makes `import ray` fail) the runner names the extra.
    code = (
        "import sys, motionlm.eval.closed_loop, motionlm.train.dagger, motionlm.train.collect\n"
        "assert 'ray' not in sys.modules, 'ray imported'\n"
        "sys.modules['ray'] = None\n"
        "from motionlm.parallel import run_ordered\n"
        "run_ordered(max, [1], backend='ray')\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert "ParallelError: backend 'ray' needs Ray" in res.stderr, res.stderr[-2000:]
    assert "pip install motionlm[ray]" in res.stderr


@pytest.mark.slow  # a replacement worker starts (and imports torch) mid-run: about a minute
def test_eval_on_ray_equals_local_and_survives_a_worker_crash(ckpt, tmp_path, monkeypatch):
    from motionlm.eval.closed_loop import evaluate

    kw = dict(
        episodes=2,
        env_overrides=HIGHWAY,
        policy_kwargs={"num_rollouts": 2, "plan_tokens": 2},
        report=False,
    )
    local = evaluate(ckpt, out_dir=tmp_path / "local", **kw)
    # Ray worker 0 exits on its 2nd episode: that episode re-runs on a fresh worker.
    _crash_on_item(monkeypatch, tmp_path)
    crashed = evaluate(ckpt, out_dir=tmp_path / "ray", workers=2, backend="ray", **kw)
    ref = _episodes(tmp_path / "local")
    assert len(ref) == 2 and local["worker_restarts"] == 0 and (tmp_path / "crashed").is_file()
    assert _episodes(tmp_path / "ray") == ref
    # metrics.json differs only in timings and how it ran (config.workers: what was asked)
    m = {k: v for k, v in _metrics(tmp_path / "local").items() if k != "config"}
    assert {k: v for k, v in _metrics(tmp_path / "ray").items() if k != "config"} == m
    assert crashed["worker_restarts"] == 1 and crashed["backend"] == "ray"
    saved = json.loads((tmp_path / "ray" / "metrics.json").read_text())
    assert saved["worker_restarts"] == 1 and saved["config"]["workers"] == 2


def test_eval_on_the_log_replay_on_ray_equals_local(ckpt, tmp_path):
    from motionlm.cli import main as cli_main
    from motionlm.eval.closed_loop import evaluate
    from tests.test_replay import _convert

    womd, av2 = _convert(tmp_path, cli_main)
    kw = dict(
        episodes=2,
        env="replay",
        env_overrides={"data": [str(womd), str(av2)]},
        policy_kwargs={"num_rollouts": 2, "plan_tokens": 2},
        report=False,
    )
    evaluate(ckpt, out_dir=tmp_path / "local", **kw)
    evaluate(ckpt, out_dir=tmp_path / "ray", workers=2, backend="ray", **kw)
    ref = _episodes(tmp_path / "local")
    assert [json.loads(r)["steps"] for r in ref] == [80, 60]
    assert _episodes(tmp_path / "ray") == ref


def _no_finetune(rdir, init, round_dirs, cfg):
    return init


def _no_eval(ckpt, out, cfg):
    return {"collision_rate": 0.0, "progress_m": 0.0, "hard_brake_rate": 0.0}


def test_dagger_round_on_ray_writes_the_local_bytes(ckpt, tmp_path):
    from motionlm.train.dagger import DaggerConfig, RoundHooks, load_learner, run_dagger

    def run(name, **kw):
        cfg = DaggerConfig(
            rounds=1,
            episodes=2,
            env_overrides={"vehicles_count": 8, "duration": 3},
            label_horizon_s=1.0,
            num_rollouts=2,
            plan_tokens=2,
            beta0=0.5,
            eval_episodes=0,
            eval_init=False,
            train_steps=1,
            **kw,
        )
        rows = run_dagger(
            cfg, ckpt, tmp_path / name, RoundHooks(load_learner, _no_finetune, _no_eval)
        )
        rdir = tmp_path / name / "rounds" / "000"
        files = {k: v for k, v in _files(rdir).items() if k != "DONE"}
        return rows[-1], files, (tmp_path / name / "config.json").read_bytes()

    row, ref, config = run("local", rollout_workers=2)
    assert {"labels.safetensors", "meta/info.json", "interventions.jsonl"} <= set(ref)
    assert any(k.startswith("shards/") for k in ref) and row["labels"] > 0
    row_ray, files, config_ray = run("ray", rollout_workers=2, backend="ray")
    # config.json too: where the rollouts ran is not part of the run's identity.
    assert files == ref and config_ray == config and row_ray["worker_restarts"] == 0
    assert row_ray["labels"] == row["labels"] and row_ray["episodes"] == 2


def test_collect_on_ray_writes_the_local_bytes(tmp_path):
    from motionlm.train.collect import CollectConfig, collect

    kw = dict(scenes=3, duration=2.0, env_config={"vehicles_count": 8}, shard_size=2)
    collect(CollectConfig(out=str(tmp_path / "local"), **kw))
    collect(CollectConfig(out=str(tmp_path / "ray"), workers=2, backend="ray", **kw))
    ref = _files(tmp_path / "local")
    assert len([k for k in ref if k.startswith("shards/")]) == 2
    assert _files(tmp_path / "ray") == ref
