"""Closed-loop episodes in highway-env: determinism per seed, policies, outputs, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from motionlm.agent.policy import (
    ConstantVelocityPolicy,
    ExpertPolicy,
    ModelPolicy,
    PolicyError,
    load_policy,
)
from motionlm.eval.closed_loop import EvalError, evaluate, run_episode
from motionlm.features import FeatureConfig

TINY = {"vehicles_count": 6, "duration": 2}  # 20 steps
TIMING = ("wall_s", "policy_s", "policy_ms_per_replan")
REQUIRED = (
    "episodes collision_rate offroad_rate progress_m mean_speed hard_brake_rate mean_abs_jerk "
    "kinematic_infeasibility_rate ttc_violation_rate policy_ms_per_replan config seeds"
).split()


def strip(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in TIMING}


def test_same_seed_gives_the_same_episode():
    p = ExpertPolicy()
    r1, e1 = run_episode(p, "highway", 100000, TINY)
    r2, e2 = run_episode(p, "highway", 100000, TINY)
    _, e3 = run_episode(p, "highway", 100001, TINY)
    assert strip(r1) == strip(r2)
    assert r1["steps"] == 20 and e1.scene.tracks.num_steps == 21
    np.testing.assert_array_equal(e1.scene.tracks.xy, e2.scene.tracks.xy)
    assert not np.array_equal(e1.scene.tracks.xy[:, :5], e3.scene.tracks.xy[:, :5])
    assert r1["collision"] == 0.0 and r1["progress_m"] > 20.0


def test_constant_velocity_plans_a_straight_line():
    from motionlm.sim.env import make_env

    env = make_env("highway", TINY)
    env.reset(seed=3)
    p = ConstantVelocityPolicy()
    p.reset(env, 3)
    v = env.unwrapped.vehicle
    acc, steer = p.act(env)
    plan = p.last_plan["chosen"]  # (16, 2)
    step = np.diff(np.vstack([v.position, plan]), axis=0)
    np.testing.assert_allclose(np.linalg.norm(step, axis=1), v.speed * 0.5, rtol=1e-9)
    assert abs(acc) < 1e-6 and abs(steer) < 1e-6  # already on the plan at its speed


def cv_factory(noise: float):
    """A fake model runtime: R rollouts at constant velocity in the window frame (+ noise)."""

    def factory(seed: int):
        rng = np.random.default_rng(seed)

        def plan_fn(batch):
            v = float(np.hypot(*batch["agent_feat"][0, 0, -1, 4:6]))  # ego speed at t0
            t = np.arange(1, 17) * 0.5
            base = np.zeros((8, 4, 16, 2))
            base[..., 0] = v * t
            xy = base + noise * rng.normal(size=base.shape) * t[:, None]
            return xy.astype(np.float32), np.zeros((8, 4, 16), np.int64)

        return plan_fn

    return factory


def test_model_policy_with_a_plugged_runtime_is_seeded_and_tracks_its_plan():
    p = ModelPolicy(plan_fn_factory=cv_factory(0.3), features=FeatureConfig(), name="fake")
    r1, e1 = run_episode(p, "highway", 100002, TINY, record=True)
    r2, _ = run_episode(p, "highway", 100002, TINY, record=True)
    assert strip(r1) == strip(r2)  # same seed -> same samples -> same metrics
    r3, _ = run_episode(p, "highway", 100003, TINY)
    assert strip(r3) != strip(r1)
    assert len(e1.plans) == 4 and [pl["step"] for pl in e1.plans] == [0, 5, 10, 15]
    assert len(e1.replan_ms) == 4
    pl = e1.plans[0]
    assert pl["futures"].shape == (8, 16, 2) and pl["mode_prob"].sum() == pytest.approx(1.0)
    # Without noise the ego keeps its lane: the controller follows the straight plan.
    q = ModelPolicy(plan_fn_factory=cv_factory(0.0), features=FeatureConfig(), name="cv")
    _, e = run_episode(q, "highway", 100002, TINY)
    y = e.scene.tracks.xy[e.scene.ego, :, 1]
    assert np.ptp(y) < 0.05


def test_plan_start_velocity_hands_the_runtime_the_current_velocity_as_start_delta():
    seen: dict[str, list] = {"trained": [], "velocity": []}

    def recording(kind: str):
        inner = cv_factory(0.0)

        def factory(seed: int):
            fn = inner(seed)

            def plan_fn(batch):
                seen[kind].append({k: np.array(batch[k][0]) for k in ("prev_xy", "agent_feat")})
                return fn(batch)

            return plan_fn

        return factory

    for kind in seen:
        p = ModelPolicy(plan_fn_factory=recording(kind), features=FeatureConfig(), plan_start=kind)
        run_episode(p, "highway", 100002, TINY)
    assert len(seen["trained"]) == len(seen["velocity"]) == 4
    for b in seen["velocity"]:  # every valid agent: prev = start - 0.5 s * velocity at t0
        v = b["agent_feat"][:4, -1, 4:6]
        start = b["agent_feat"][:4, -1, 0:2]
        np.testing.assert_allclose(b["prev_xy"][:4], start - 0.5 * v, atol=1e-4)
    # At the first replan nothing is older than t0: both starts extrapolate the velocity.
    np.testing.assert_allclose(seen["trained"][0]["prev_xy"], seen["velocity"][0]["prev_xy"], 1e-5)
    # Later the trained (past) start is the logged position 0.5 s ago (the ego moved ~0.5 s * speed).
    ego_back = -seen["trained"][2]["prev_xy"][0, 0]
    assert 0.4 * 20 < ego_back < 0.6 * 35
    with pytest.raises(PolicyError, match="plan_start"):
        ModelPolicy(plan_fn_factory=cv_factory(0.0), features=FeatureConfig(), plan_start="x")


def test_expert_plan_diagnostics_follow_the_experts_continuation():
    """expert-plan / expert-tokens: the expert's 8-s continuation through the plan interface.

    The raw plan is the expert's own future at the token rate; the tokenised one is within the
    Verlet grid's rounding of it; followed by the controller, the ego stays on the plan."""
    from motionlm.sim.env import make_env

    cfg = {"vehicles_count": 6, "duration": 3}
    raw, tok = load_policy("expert-plan"), load_policy("expert-tokens")
    assert raw.name == "expert-plan" and tok.tokenize and not raw.tokenize
    env = make_env("highway", cfg)
    env.reset(seed=11)
    raw.reset(env, 11)
    raw.act(env)
    plan = raw.last_plan["chosen"]
    assert plan.shape == (16, 2)
    v = env.unwrapped.vehicle
    assert np.linalg.norm(plan[0] - v.position) == pytest.approx(v.speed * 0.5, rel=0.2)
    assert np.all(np.diff(plan[:, 0]) > 0)  # drives forward along the highway
    env.reset(seed=11)
    tok.reset(env, 11)
    tok.act(env)
    tp = tok.last_plan
    err = np.linalg.norm(tp["chosen"] - tp["expert_plan"], axis=-1)
    assert tp["clipped"] == 0 and err.max() < 0.25, err  # grid step 0.2 m on the 2nd difference
    np.testing.assert_allclose(tp["expert_plan"], plan, atol=1e-9)  # same state, same expert
    for p in (raw, tok):
        row, ep = run_episode(p, "highway", 11, cfg, record=True)
        assert row["collision"] == 0.0 and row["steps"] == 30 and len(ep.plans) == 6
        # The controller lands on the plan: after 0.5 s the ego is at the first waypoint.
        xy = ep.scene.tracks.xy[ep.scene.ego]
        first = ep.plans[1]["chosen"][0]
        assert np.linalg.norm(xy[10] - first) < 0.3


@pytest.mark.slow
def test_checkpoint_policy_runs_a_real_model(tmp_path):
    import torch

    from motionlm.checkpoint import save_pretrained
    from motionlm.model import ModelConfig, MotionLM
    from motionlm.tokenizer import build_tokenizer

    torch.manual_seed(0)
    f = FeatureConfig()
    tok = build_tokenizer({"kind": "verlet"})
    cfg = ModelConfig.for_features(
        f, tok.vocab_size, d_model=16, num_heads=2, enc_layers=0, dec_layers=1, num_latents=4
    )
    save_pretrained(tmp_path / "pretrained_model", MotionLM(cfg), tok, f)
    p = load_policy(tmp_path, num_rollouts=4)
    assert isinstance(p, ModelPolicy)
    r1, e1 = run_episode(p, "highway", 100000, TINY, record=True, max_steps=6)
    r2, _ = run_episode(p, "highway", 100000, TINY, max_steps=6)
    assert strip(r1) == strip(r2) and r1["steps"] == 6
    assert e1.plans[0]["futures"].shape == (4, 16, 2)
    short = load_policy(tmp_path, num_rollouts=4, plan_tokens=3)  # 1.5 s plans: cheaper
    r3, e3 = run_episode(short, "highway", 100000, TINY, record=True, max_steps=6)
    assert e3.plans[0]["futures"].shape == (4, 3, 2) and r3["steps"] == 6


def test_evaluate_writes_outputs(tmp_path):
    a = evaluate("expert", 2, seed=100000, env="highway", env_overrides=TINY, out_dir=tmp_path)
    for k in REQUIRED:
        assert k in a, k
    assert a["seeds"] == [100000, 100001]
    rows = [json.loads(x) for x in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in rows] == [100000, 100001]
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert on_disk["episodes"] == 2 and on_disk["config"]["env"] == "highway-v0"
    assert on_disk["collision_rate"] == np.mean([r["collision"] > 0 for r in rows])
    for f in ("report.md", "metrics.png", "topdown.png"):
        assert (tmp_path / f).stat().st_size > 0
    assert "| collision rate" in (tmp_path / "report.md").read_text()


@pytest.mark.slow
def test_worker_count_does_not_change_results(tmp_path):
    kw = dict(seed=100000, env="highway", env_overrides=TINY, report=False)
    evaluate("expert", 3, out_dir=tmp_path / "a", workers=1, **kw)
    evaluate("expert", 3, out_dir=tmp_path / "b", workers=2, **kw)
    rows = [
        [strip(json.loads(x)) for x in (tmp_path / d / "episodes.jsonl").read_text().splitlines()]
        for d in ("a", "b")
    ]
    assert rows[0] == rows[1] and [r["seed"] for r in rows[0]] == [100000, 100001, 100002]


def test_cli_expert_with_baseline(tmp_path):
    from motionlm.cli import main

    out = tmp_path / "e"
    rc = main(
        ["eval", "--model", "expert", "--episodes", "1", "--seed", "100000", "--out", str(out),
         "--env-config", "vehicles_count=5", "duration=1", "--baselines", "constant-velocity",
         "--rrd", str(out / "ep.rrd")]
    )  # fmt: skip
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["episodes"] == 1 and "constant-velocity" in m["baselines"]
    assert (out / "constant-velocity" / "metrics.json").is_file()
    assert "`constant-velocity`" in (out / "report.md").read_text()
    assert (out / "ep.rrd").stat().st_size > 0


def test_cli_runs_the_expert_plan_diagnostic_at_the_replan_rate(tmp_path):
    from motionlm.cli import main

    out = tmp_path / "p"
    rc = main(
        ["eval", "--model", "expert-tokens", "--episodes", "1", "--seed", "100000", "--out",
         str(out), "--env-config", "vehicles_count=5", "duration=2", "--replan-every", "1.0"]
    )  # fmt: skip
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["policy"] == "expert-tokens" and m["collision_rate"] == 0.0
    row = json.loads((out / "episodes.jsonl").read_text().splitlines()[0])
    assert row["steps"] == 20 and row["progress_m"] > 20.0
    with pytest.raises(PolicyError, match="multiple of dt"):
        load_policy("expert-plan", replan_every_s=0.25)


def test_errors_are_clear(tmp_path):
    with pytest.raises(EvalError, match="--episodes must be >= 1"):
        evaluate("expert", 0, out_dir=tmp_path)
    with pytest.raises(ValueError, match="unknown env 'nope'"):
        evaluate("expert", 1, env="nope", out_dir=tmp_path)
    with pytest.raises(PolicyError, match=r"not a model: .*nothing here \(expected"):
        load_policy(str(tmp_path / "nothing here"))
    with pytest.raises(PolicyError, match="not a model"):  # checked before spawning workers
        evaluate(str(tmp_path / "nothing here"), 2, workers=2, out_dir=tmp_path)
    with pytest.raises(PolicyError, match="plan_choice"):
        ModelPolicy(plan_fn_factory=cv_factory(0.0), features=FeatureConfig(), plan_choice="x")
    # The closed-loop nucleus default.
    from motionlm.agent.policy import CLOSED_LOOP_TOP_P

    assert ModelPolicy(plan_fn_factory=cv_factory(0.0), features=FeatureConfig()).top_p == 0.5
    assert CLOSED_LOOP_TOP_P == 0.5
    with pytest.raises(PolicyError, match=r"top_p=0\.0: must be in"):
        ModelPolicy(plan_fn_factory=cv_factory(0.0), features=FeatureConfig(), top_p=0.0)
    (tmp_path / "exp").mkdir()
    (tmp_path / "exp" / "export.json").write_text("{}")
    with pytest.raises(ValueError, match="export"):  # routed to motionlm.runtime
        load_policy(str(tmp_path / "exp"))


@pytest.mark.slow
def test_open_loop_end_to_end_joint_and_marginal(tmp_path):
    import torch

    from motionlm.checkpoint import save_pretrained
    from motionlm.dataset import write_dataset
    from motionlm.eval.open_loop import evaluate_open_loop
    from motionlm.model import ModelConfig, MotionLM
    from motionlm.tokenizer import build_tokenizer

    _, ep = run_episode(ExpertPolicy(), "highway", 7, {"vehicles_count": 6, "duration": 12})
    write_dataset(tmp_path / "data", [ep.scene])
    torch.manual_seed(0)
    f = FeatureConfig()
    tok = build_tokenizer({"kind": "verlet"})
    cfg = ModelConfig.for_features(
        f, tok.vocab_size, d_model=16, num_heads=2, enc_layers=0, dec_layers=1, num_latents=4
    )
    save_pretrained(tmp_path / "m" / "pretrained_model", MotionLM(cfg), tok, f)
    res = evaluate_open_loop(tmp_path / "m", tmp_path / "data", tmp_path / "ol", num_rollouts=8)
    assert res["windows"] == 2  # t0 = 1 s and 3 s of a 12 s scene
    on_disk = json.loads((tmp_path / "ol" / "open_loop.json").read_text())
    for mode in ("joint", "marginal"):
        m = on_disk[mode]
        assert m["minADE_3s"] <= m["minADE_8s"] and m["minFDE_3s"] > 0
        assert 0.0 <= m["miss_rate"] <= 1.0 and 0.0 <= m["overlap_rate"] <= 1.0
        assert m["logged_overlap_rate"] == 0.0


def test_perturbed_expert_adds_seeded_correlated_acceleration_noise():
    """perturbed-expert = the expert's control + an OU acceleration noise: the same seed gives
    the same noise, another seed another; the steering is the expert's; the noise has the
    configured scale and is correlated over its time constant (DART rollouts for DAgger)."""
    from motionlm.agent.policy import PerturbedExpertPolicy
    from motionlm.sim.env import make_env

    env = make_env("highway", {"vehicles_count": 4, "duration": 30})

    def noise(seed: int, n: int = 250) -> np.ndarray:
        env.reset(seed=seed)
        p, e = load_policy("perturbed-expert"), ExpertPolicy()
        p.reset(env, seed)
        e.reset(env, seed)
        out = []
        for _ in range(n):
            a, b = p.act(env), e.act(env)
            assert a[1] == b[1]  # steering untouched
            out.append(a[0] - b[0])
        return np.asarray(out)

    a, b, c = noise(5), noise(5), noise(6)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    both = np.concatenate([a, c])
    assert 1.0 < both.std() < 3.0  # sigma 2 m/s^2, 2 x 25 s of a 2-s process
    lag1 = np.corrcoef(a[:-1], a[1:])[0, 1]
    assert lag1 > 0.9  # exp(-0.1 / 2) = 0.95 per frame
    assert load_policy("perturbed-expert").ego_label == "learner"
    with pytest.raises(PolicyError, match="sigma >= 0"):
        PerturbedExpertPolicy(tau_s=0)
