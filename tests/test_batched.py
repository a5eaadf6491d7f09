"""Lockstep episodes with batched replans (motionlm.agent.batching): the same results as
sequential episodes, seed by seed, in eval (highway and the log replay), a DAgger round and
collect; one generator per batch row in the sampler; a failing episode does not hang."""

from __future__ import annotations

import dataclasses
import json
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.test_export import TINY_FEATURES, TINY_MODEL

HIGHWAY = {"vehicles_count": 6, "duration": 3}  # 30 steps, 6 replans
WALL = ("wall_s", "policy_s", "policy_ms_per_replan")


# A = 4 modeled agents (the default's): every matrix product has >= 4 rows per scene, so
# windows share one call (`rows_exact`); test_export's tiny model (A = 3) plans one by one.
FEATURES4 = dataclasses.replace(TINY_FEATURES, num_modeled=4, num_context=6)


def _checkpoint4(root: Path) -> Path:
    from motionlm.checkpoint import save_pretrained
    from motionlm.model import ModelConfig, MotionLM
    from motionlm.tokenizer import build_tokenizer

    torch.manual_seed(0)
    tok = build_tokenizer({"kind": "verlet"})
    model = MotionLM(ModelConfig.for_features(FEATURES4, tok.vocab_size, **TINY_MODEL))
    with torch.no_grad():  # scaled up as in test_export: plans that vary with the scene
        for p in model.parameters():
            if p.ndim >= 2:
                torch.nn.init.normal_(p, std=2.0 / p.shape[-1] ** 0.5)
    return save_pretrained(root / "ckpt4", model, tok, FEATURES4)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    return _checkpoint4(tmp_path_factory.mktemp("batched"))


def _rows(path: Path) -> list[dict]:
    rows = [json.loads(x) for x in path.read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in WALL} for r in rows]


def test_one_generator_per_row_gives_the_rows_of_batch_of_one_calls(ckpt):
    """Row b of a batched sample with generators [g_0..g_3] == a batch-of-one call with g_b:
    tokens and decoded waypoints bitwise, also for masked agents and shorter plans; and the
    logits of a row do not depend on the batch size (the premise of lockstep episodes)."""
    import motionlm.model as mm
    from motionlm.checkpoint import load_pretrained
    from motionlm.export.examples import example_batch
    from motionlm.model import ModelInputs
    from motionlm.rollout import predict

    pre = load_pretrained(ckpt)
    batch = example_batch(FEATURES4, pre.model_cfg, 4, 5, 3)
    batch["start_valid"][2, 1] = False  # one scene with a missing modeled agent
    one = [{k: v[b : b + 1] for k, v in batch.items()} for b in range(4)]
    gens = lambda: [torch.Generator().manual_seed(100 + b) for b in range(4)]  # noqa: E731
    for kw in ({"top_p": 0.5}, {"top_p": 0.95, "num_steps": 3}, {"temperature": 0.0}):
        full = predict(pre.model, pre.tokenizer, batch, 8, gens(), **kw)
        for b, g in enumerate(gens()):
            alone = predict(pre.model, pre.tokenizer, one[b], 8, g, **kw)
            assert np.array_equal(full.tokens[b], alone.tokens[0]), (b, kw)
            assert np.array_equal(full.xy[b], alone.xy[0]), (b, kw)
    # the rows' tokens differ (the generators differ), so the check above is not vacuous
    full = predict(pre.model, pre.tokenizer, batch, 8, gens(), top_p=0.95)
    assert not np.array_equal(full.tokens[0], full.tokens[1])
    seen: list[torch.Tensor] = []
    spy = lambda logits, *a, **k: seen.append(logits.clone()) or logits.argmax(-1)  # noqa: E731
    orig, mm.sample_logits = mm.sample_logits, spy
    try:
        pre.model.sample(ModelInputs.from_batch(batch), 8, gens())
        batched = list(seen)
        seen.clear()
        pre.model.sample(ModelInputs.from_batch(one[3]), 8, torch.Generator())
    finally:
        mm.sample_logits = orig
    diff = max(float((a[24:32] - b).abs().max()) for a, b in zip(batched, seen))
    assert diff == 0.0, diff
    with pytest.raises(ValueError, match="3 generators for a batch of 4"):
        pre.model.sample(ModelInputs.from_batch(batch), 2, gens()[:3])


def test_eval_on_highway_with_4_envs_per_worker_equals_sequential(tmp_path, ckpt):
    from motionlm.eval.closed_loop import evaluate

    kw = dict(seed=100000, env="highway", env_overrides=HIGHWAY, report=False)
    kw["policy_kwargs"] = {"num_rollouts": 4, "top_p": 0.95}
    a = evaluate(str(ckpt), 6, out_dir=tmp_path / "seq", **kw)
    b = evaluate(str(ckpt), 6, out_dir=tmp_path / "lock", envs_per_worker=4, **kw)
    rows = _rows(tmp_path / "seq" / "episodes.jsonl")
    assert rows == _rows(tmp_path / "lock" / "episodes.jsonl")
    assert [r["seed"] for r in rows] == list(range(100000, 100006))
    assert len({r["progress_m"] for r in rows}) > 1  # the episodes differ from each other
    assert b["config"]["envs_per_worker"] == 4 and a["config"]["envs_per_worker"] == 1
    # the kept logs' plans (futures at every replan) are the same too
    for ea, eb in zip(a["_logs"], b["_logs"]):
        assert len(ea.plans) == len(eb.plans) > 0
        for pa, pb in zip(ea.plans, eb.plans):
            assert np.array_equal(pa["futures"], pb["futures"])


def test_lockstep_batches_the_replans_into_one_call(ckpt):
    """4 episodes, 6 replans each: 6 model calls of 4 windows while all four run."""
    from motionlm.agent.batching import PlanBatcher, replicas
    from motionlm.agent.policy import load_policy
    from motionlm.eval.closed_loop import run_episode, run_episodes_lockstep

    make = lambda: load_policy(str(ckpt), num_rollouts=4)  # noqa: E731
    pols = replicas(make, 4)
    assert pols[1].planner is pols[0].planner and pols[1] is not pols[0]
    batcher = PlanBatcher(4)
    seeds = [7, 8, 9, 10]
    res = run_episodes_lockstep(pols, "highway", seeds, HIGHWAY, batcher=batcher)
    replans = [len(ep.replan_ms) for _, ep in res]
    assert batcher.stats.windows == sum(replans)
    assert batcher.stats.calls < sum(replans) and max(batcher.stats.sizes) == 4
    assert all(p.batcher is None for p in pols)  # detached afterwards
    for s, (row, _) in zip(seeds, res):
        alone, _ = run_episode(make(), "highway", s, HIGHWAY)
        assert {k: v for k, v in row.items() if k not in WALL} == {
            k: v for k, v in alone.items() if k not in WALL
        }


def test_eval_on_the_log_replay_with_2_envs_per_worker_equals_sequential(tmp_path, ckpt):
    from motionlm.cli import main as cli_main
    from tests.test_replay import _convert

    womd, av2 = _convert(tmp_path, cli_main)
    base = ["eval", "--env", "replay", "--data", str(womd), str(av2), "--model", str(ckpt)]
    base += ["--episodes", "2", "--rollouts", "2", "--plan-tokens", "2"]
    assert cli_main([*base, "--out", str(tmp_path / "seq")]) == 0
    assert cli_main([*base, "--envs-per-worker", "2", "--out", str(tmp_path / "lock")]) == 0
    rows = _rows(tmp_path / "seq" / "episodes.jsonl")
    assert rows == _rows(tmp_path / "lock" / "episodes.jsonl")
    assert [r["steps"] for r in rows] == [80, 60]  # WOMD and AV2 scenes side by side


def test_dagger_round_with_4_envs_per_worker_equals_sequential(tmp_path, ckpt):
    from motionlm.train.dagger import DaggerConfig, RoundHooks, run_round
    from motionlm.train.dagger.config import learner_kwargs

    def round_files(E: int) -> dict[str, bytes]:
        from motionlm.agent.policy import load_policy

        cfg = DaggerConfig(
            rounds=2, episodes=5, env_overrides=HIGHWAY, num_rollouts=4, eval_episodes=0,
            train_steps=0, envs_per_worker=E, beta0=0.5, label_horizon_s=1.0,
        )  # fmt: skip
        hooks = RoundHooks(
            make_learner=lambda c, cf: load_policy(c, **learner_kwargs(cf)),
            finetune=lambda *a: str(ckpt),
            evaluate=lambda *a: {},
        )
        run = tmp_path / f"run{E}"
        _, row = run_round(cfg, 0, str(ckpt), str(ckpt), run, hooks)
        assert row["labels"] > 0 and 0 < row["expert_share"] < 1
        rdir = run / "rounds" / "000"
        return {
            str(p.relative_to(rdir)): p.read_bytes()
            for p in sorted(rdir.rglob("*"))
            if p.is_file() and p.name != "DONE"
        }

    seq, lock = round_files(1), round_files(4)
    assert "labels.safetensors" in seq and len(seq) >= 3, sorted(seq)
    assert seq.keys() == lock.keys()
    for k in seq:
        assert seq[k] == lock[k], k


def test_collect_bytes_do_not_depend_on_envs_per_worker(tmp_path):
    from motionlm.train.collect import CollectConfig, collect

    kw = dict(env="highway", scenes=4, duration=1.0, env_config={"vehicles_count": 5})
    a = collect(CollectConfig(out=str(tmp_path / "a"), **kw))
    b = collect(CollectConfig(out=str(tmp_path / "b"), workers=2, envs_per_worker=2, **kw))
    fa = {str(p.relative_to(a)): p.read_bytes() for p in sorted(a.rglob("*")) if p.is_file()}
    fb = {str(p.relative_to(b)): p.read_bytes() for p in sorted(b.rglob("*")) if p.is_file()}
    assert fa == fb and len(fa) >= 2
    assert "envs_per_worker" not in (a / "meta" / "info.json").read_text()


class _Boom(RuntimeError):
    pass


def test_an_episode_failing_inside_a_batch_propagates_without_a_hang(ckpt):
    from motionlm.agent.batching import PlanBatcher, replicas
    from motionlm.agent.policy import load_policy
    from motionlm.eval.closed_loop import run_episodes_lockstep

    pols = replicas(lambda: load_policy(str(ckpt), num_rollouts=2), 4)
    act = pols[2].act
    calls = {"n": 0}

    def failing_act(env):  # episode 2 fails at its 12th step, between replans
        calls["n"] += 1
        if calls["n"] == 12:
            raise _Boom("episode 2 broke")
        return act(env)

    pols[2].act = failing_act
    out: dict = {}

    def run() -> None:
        try:
            run_episodes_lockstep(pols, "highway", [1, 2, 3, 4], HIGHWAY, batcher=PlanBatcher(4))
        except BaseException as e:
            out["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout=60)
    assert not t.is_alive(), "lockstep episodes hung after one failed"
    assert isinstance(out.get("error"), _Boom), out
    # a failing model call fails every episode waiting on it
    from motionlm.agent.batching import run_lockstep

    class BadPlanner:
        def plan(self, batches, gens):
            raise _Boom("model call failed")

    b = PlanBatcher(3)
    tasks = [lambda i=i: b.plan(i, BadPlanner(), {"x": np.zeros(1)}, None) for i in range(3)]
    with pytest.raises(_Boom, match="model call failed"):
        run_lockstep(tasks, b)
    assert b.stats.calls == 3  # one per planner object: three groups of one


def test_a_model_with_3_modeled_agents_plans_window_by_window_and_stays_exact(tmp_path):
    """A = 3 (test_export's tiny model): a batched Linear row differs from a batch of one in
    the last bits (1-3 rows per scene), so its planner does not share calls; plans equal."""
    from motionlm.agent.batching import rows_exact
    from motionlm.agent.policy import load_policy
    from motionlm.export.examples import example_batch
    from tests.test_export import _tiny_checkpoint

    pol = load_policy(str(_tiny_checkpoint(tmp_path)), num_rollouts=4, top_p=0.95)
    assert not rows_exact(3, 4) and rows_exact(4, 1)
    batch = example_batch(TINY_FEATURES, pol.pretrained.model_cfg, 3, 5, 1)
    one = [{k: v[b : b + 1] for k, v in batch.items()} for b in range(3)]
    gens = lambda: [pol.planner.generator(s) for s in (5, 6, 7)]  # noqa: E731
    together = pol.planner.plan(one, gens())
    for (xy, tok), b, g in zip(together, one, gens()):
        xy1, tok1 = pol.planner.plan([b], [g])[0]
        assert np.array_equal(tok, tok1) and np.array_equal(xy, xy1)
