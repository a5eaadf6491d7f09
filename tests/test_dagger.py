"""DAgger / HG-DAgger: gates, beta schedules, expert labels, append-only resumable rounds."""

from __future__ import annotations

import numpy as np
import pytest

from motionlm.geometry import time_to_collision
from motionlm.train.dagger.gates import (
    GateConfig,
    GateError,
    InterventionGate,
    parse_gate_kinds,
    plan_discrepancy,
)

# ---------------------------------------------------------------- gates (hand-built situations)


def test_plan_discrepancy_mean_distance():
    a = np.zeros((8, 2))
    b = np.stack([np.zeros(8), np.full(8, 3.0)], -1)
    assert plan_discrepancy(a, b) == pytest.approx(3.0)
    valid = np.array([True] * 4 + [False] * 4)
    b[4:, 1] = 100.0
    assert plan_discrepancy(a, b, valid) == pytest.approx(3.0)
    assert plan_discrepancy(a, b[:4]) == pytest.approx(3.0)  # the shorter horizon


def _closing_ttc_series(dt=0.1):
    """Ego at 30 m/s closes on a 20 m/s lead from a 40 m gap: TTC 4.0, 3.9, ... s."""
    gap = 40.0 - 10.0 * dt * np.arange(30)
    return time_to_collision(gap, 30.0 - 20.0).tolist()


def test_ttc_gate_fires_below_threshold_and_releases_with_hysteresis():
    gate = InterventionGate(
        GateConfig(kinds=("ttc",), ttc_threshold=2.0, ttc_margin=1.0, release_s=1.0, warmup_s=0),
        dt=0.1,
    )
    ttcs = [5.0, 3.0, 2.5, 1.9, 1.5, 2.2, 2.9, 3.5, 4.0] + [4.0] * 12
    active, reasons = [], []
    for x in ttcs:
        a, r = gate.update(ttc=x)
        active.append(a)
        reasons.append(r)
    first = ttcs.index(1.9)
    assert active[:first] == [False] * first
    assert active[first] and reasons[first] == "ttc"
    assert reasons.count("ttc") == 1  # fired once, not re-fired while active
    # 2.2 and 2.9 are above the threshold but within the margin: still the expert.
    assert active[first + 2] and active[first + 3]
    # Clear from ttc=3.5 on (index first+4): released after 10 clear steps (1 s), not before.
    clear_from = first + 4
    assert all(active[clear_from : clear_from + 9])
    assert not active[clear_from + 9]


def test_gate_clear_counter_restarts_when_signal_comes_back():
    gate = InterventionGate(GateConfig(kinds=("ttc",), release_s=0.5, warmup_s=0), dt=0.1)
    seq = [1.0] + [4.0] * 3 + [2.5] + [4.0] * 5
    act = [gate.update(ttc=x)[0] for x in seq]
    assert act[:9] == [True] * 9 and act[9] is False


def test_discrepancy_gate_and_held_value():
    gate = InterventionGate(
        GateConfig(kinds=("discrepancy",), discrepancy_threshold=2.0, release_s=0.2, warmup_s=0),
        dt=0.1,
    )
    assert gate.update(discrepancy=1.0) == (False, "")
    assert gate.update(discrepancy=2.5) == (True, "discrepancy")
    # None keeps the last known value (only measured at replans).
    assert gate.update(discrepancy=None)[0] is True
    assert gate.update(discrepancy=1.5)[0] is True  # 1.5 < 2.0 but not < 2.0 * 0.5
    assert gate.update(discrepancy=0.5)[0] is True
    assert gate.update(discrepancy=None)[0] is False  # two clear steps = 0.2 s


def test_no_gate_never_fires_and_closing_series_fires():
    off = InterventionGate(GateConfig(), dt=0.1)
    assert not any(off.update(ttc=0.1, discrepancy=50.0)[0] for _ in range(3))
    on = InterventionGate(GateConfig(kinds=("ttc",), warmup_s=0), dt=0.1)
    series = _closing_ttc_series()
    fired = [on.update(ttc=x)[1] for x in series]
    assert fired.count("ttc") == 1
    k = fired.index("ttc")
    assert series[k] < 2.0 <= series[k - 1]  # the first step below the threshold


def test_gate_warmup_holds_fire_for_the_first_second():
    gate = InterventionGate(GateConfig(kinds=("ttc",), warmup_s=1.0), dt=0.1)
    fired = [gate.update(ttc=0.5)[1] for _ in range(12)]
    assert fired[:10] == [""] * 10 and fired[10] == "ttc"


def test_gate_parsing_errors():
    assert parse_gate_kinds("ttc, discrepancy") == ("ttc", "discrepancy")
    assert parse_gate_kinds(None) == ()
    with pytest.raises(GateError, match="unknown gate 'tcc'"):
        parse_gate_kinds("tcc")
    with pytest.raises(GateError, match="ttc_threshold"):
        GateConfig(kinds=("ttc",), ttc_threshold=0.0)


# ---------------------------------------------------------------- schedules and config


def test_beta_schedules():
    from motionlm.train.dagger import beta_schedule

    assert [beta_schedule("linear", 1.0, r, 4) for r in range(4)] == [1.0, 0.75, 0.5, 0.25]
    assert [beta_schedule("exp", 0.8, r, 4, 0.5) for r in range(3)] == pytest.approx(
        [0.8, 0.4, 0.2]
    )
    with pytest.raises(ValueError, match="beta schedule"):
        beta_schedule("cosine", 1.0, 0, 3)


def test_config_rejects_seed_overlap_and_cli_overrides():
    import argparse

    from motionlm.cli.dagger import add_cli, config_from_args
    from motionlm.train.dagger import DaggerConfig, DaggerError

    with pytest.raises(DaggerError, match="overlap the evaluation seeds"):
        DaggerConfig(seed=100000)
    p = argparse.ArgumentParser()
    add_cli(p)
    args = p.parse_args(
        "--init x --data d --out o --rounds 2 --gate ttc,discrepancy --label-horizon 3 "
        "gate.ttc_threshold=1.5 train_steps=7".split()
    )
    cfg = config_from_args(args)
    assert cfg.rounds == 2 and cfg.label_horizon_s == 3.0 and cfg.train_steps == 7
    assert cfg.gate.kinds == ("ttc", "discrepancy") and cfg.gate.ttc_threshold == 1.5
    with pytest.raises(ValueError, match=r"unknown config key 'gate_kinds'"):
        config_from_args(p.parse_args("--init x --data d --out o gate_kinds=1".split()))


def test_cli_takes_several_good_datasets_and_names_one_that_is_not(tmp_path):
    import argparse

    from motionlm.cli.dagger import add_cli, run_cli
    from motionlm.train.dagger import DaggerError

    good = tmp_path / "good"
    (good / "meta").mkdir(parents=True)
    (good / "meta" / "info.json").write_text("{}")
    p = argparse.ArgumentParser()
    add_cli(p)
    args = p.parse_args(f"--init x --data {good} --data {tmp_path / 'nope'} --out o".split())
    assert args.data == [str(good), str(tmp_path / "nope")]
    with pytest.raises(DaggerError, match=r"--data .*nope is not a dataset"):
        run_cli(args)


# ---------------------------------------------------------------- closed loop (small env)

ENV_OVERRIDES = {"vehicles_count": 10, "duration": 4}


class Fakes:
    """Hooks with a constant-velocity learner, a no-op fine-tune and a fake evaluation."""

    def __init__(self) -> None:
        self.finetuned: list[tuple[str, list[str]]] = []

    def make_learner(self, ckpt, cfg):
        from motionlm.agent.policy import ConstantVelocityPolicy

        return ConstantVelocityPolicy()

    def finetune(self, rdir, init, round_dirs, cfg):
        from motionlm.train.dagger import LabelledWindows

        # The real fine-tuning reads these sources: check they open.
        n = [len(LabelledWindows(d, history_steps=10)) for d in round_dirs]
        self.finetuned.append((str(init), [d.name for d in round_dirs]))
        out = rdir / "train"
        out.mkdir()
        (out / "weights.txt").write_text(f"{init} + {n}\n")
        return str(out)

    def evaluate(self, ckpt, out, cfg):
        return {"collision_rate": 0.0, "progress_m": float(len(str(ckpt))), "hard_brake_rate": 0.0}

    def hooks(self):
        from motionlm.train.dagger import RoundHooks

        return RoundHooks(self.make_learner, self.finetune, self.evaluate)


def _cfg(**kw):
    from motionlm.train.dagger import DaggerConfig

    base = dict(
        rounds=2,
        episodes=1,
        env_overrides=ENV_OVERRIDES,
        label_horizon_s=2.0,
        eval_episodes=1,
        eval_init=False,
    )
    base.update(kw)
    return DaggerConfig(**base)


def _tree(root):
    from pathlib import Path

    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(Path(root).rglob("*"))
        if p.is_file()
    }


def test_expert_label_equals_tokenised_continuation_both_ways(tmp_path):
    """The stored label, windowed + tokenised by the training pipeline, equals tokenising the
    expert continuation computed directly from the live visited state."""
    import torch

    from motionlm.dataset import write_dataset
    from motionlm.features import FeatureConfig, to_frame
    from motionlm.sim import Expert, make_env
    from motionlm.tokenizer import StartState, build_tokenizer
    from motionlm.train.dagger import LabelledWindows, rollout_episode, save_labels
    from motionlm.train.data import Source, WindowData, WindowIndex, encode_batch

    cfg = _cfg(label_horizon_s=4.0)
    feat = FeatureConfig()
    tok = build_tokenizer({"kind": "verlet"})
    k = feat.steps_per_token
    direct: dict[int, torch.Tensor] = {}

    class SpyExpert(Expert):
        """Tokenises every continuation from the live state at the moment it is asked."""

        def continuation(self, env, horizon_steps):
            out = super().continuation(env, horizon_steps)
            ego = env.unwrapped.vehicle
            step = env.unwrapped.step_count
            origin = np.array([*ego.position, ego.heading], np.float64)
            prev = hist[step - k] if step >= k else None
            fut = to_frame(out[0][k - 1 :: k], origin)  # (8, 2) token-rate, window frame
            if prev is None:
                back = np.array([-ego.speed * feat.token_dt, 0.0])
            else:
                back = to_frame(prev, origin)
            start = StartState.from_numpy(np.zeros(2), np.zeros(()), back)
            enc = tok.encode(
                torch.as_tensor(fut, dtype=torch.float32)[None],
                torch.ones(1, len(fut), dtype=torch.bool),
                StartState(start.xy[None], start.heading[None], start.prev_xy[None]),
            )
            direct[step] = enc.tokens[0]
            return out

    hist: dict[int, np.ndarray] = {}

    class Recorder:
        def __init__(self, env):
            from motionlm.sim import SceneRecorder

            self.rec = SceneRecorder(env, ego_label="learner")
            self.env = env
            hist[0] = np.array(env.unwrapped.vehicle.position, np.float64)

        def record(self):
            self.rec.record()
            u = self.env.unwrapped
            hist[u.step_count] = np.array(u.vehicle.position, np.float64)

        def __getattr__(self, name):
            return getattr(self.rec, name)

    from motionlm.agent.policy import ConstantVelocityPolicy

    env = make_env("highway", ENV_OVERRIDES)
    ep = rollout_episode(
        env,
        200000,
        ConstantVelocityPolicy(),
        SpyExpert(env),
        cfg,
        0.5,
        0,
        recorder_factory=Recorder,
    )
    assert len(ep.labels) == len(direct) > 4
    rdir = tmp_path / "rounds" / "000"
    write_dataset(rdir, [ep.scene])
    save_labels(rdir / "labels.safetensors", [ep], 0, 40)
    lw = LabelledWindows(rdir, feat.history_steps)
    index = WindowIndex.build(
        [Source(lw, centre="ego")], feat, window_stride=10, min_future_tokens=8
    )
    # Exactly one window per label, at the labelled state.
    assert len(index) == len(lw) == len(ep.labels)
    assert (index.t0 == feat.history_steps).all()
    # Windows from the first step (`window_start_step=0`, the default fine-tuning recipe) would
    # add one 1 s before each label, whose first tokens are the learner's own driving: the
    # label source pins its window to the labelled state.
    early = WindowIndex.build(
        [Source(lw, centre="ego")], feat, window_stride=10, min_future_tokens=8, first_t0=0
    )
    assert len(lw) < len(early) <= 2 * len(lw)  # labels in the first second have no t0 = 0
    assert set(early.t0.tolist()) == {0, feat.history_steps}
    pinned = WindowIndex.build(
        [Source(lw, centre="ego", window_t0=feat.history_steps)],
        feat,
        window_stride=10,
        min_future_tokens=8,
        first_t0=0,
    )
    assert len(pinned) == len(lw) and (pinned.t0 == feat.history_steps).all()
    batch = WindowData(index, feat)[list(range(len(index)))]
    encode_batch(tok, batch, feat.num_modeled)
    steps = lw.labels["t0"][index.scene]
    for row, step in enumerate(steps.tolist()):
        assert batch["token_valid"][row, 0, :8].all() and not batch["token_valid"][row, 0, 8:].any()
        assert not batch["token_valid"][row, 1:].any()  # loss on the ego slot only
        torch.testing.assert_close(batch["tokens"][row, 0, :8], direct[step])
    # The round's fingerprint covers its labels: relabelling the same scenes changes it.
    fp = lw.fingerprint
    assert fp == LabelledWindows(rdir, feat.history_steps).fingerprint
    save_labels(rdir / "labels.safetensors", [ep], 1, 40)
    assert LabelledWindows(rdir, feat.history_steps).fingerprint != fp


def test_rounds_append_only_and_resume_equals_uninterrupted(tmp_path):
    from motionlm.train.dagger import run_dagger

    cfg = _cfg()
    # Uninterrupted reference run.
    ref = tmp_path / "ref"
    rows_ref = run_dagger(cfg, "init-ckpt", ref, hooks=Fakes().hooks())
    # Interrupted: stop after round 0, then a half-written round 1 (killed mid-round).
    run = tmp_path / "run"
    fakes = Fakes()
    run_dagger(cfg, "init-ckpt", run, hooks=fakes.hooks(), stop_after=1)
    round0 = _tree(run / "rounds" / "000")
    assert "DONE" in round0 and "labels.safetensors" in round0 and "meta/info.json" in round0
    (run / "rounds" / "001" / "shards").mkdir(parents=True)
    (run / "rounds" / "001" / "junk.tmp").write_text("partial")
    fakes2 = Fakes()
    rows = run_dagger(cfg, "init-ckpt", run, hooks=fakes2.hooks())
    # It continued at round 1 from round 0's checkpoint, training on both rounds.
    assert fakes2.finetuned == [(str(run / "rounds" / "000" / "train"), ["000", "001"])]
    assert not (run / "rounds" / "001" / "junk.tmp").exists()
    # Round 0 untouched byte for byte.
    assert _tree(run / "rounds" / "000") == round0
    # Same data as the uninterrupted run (deterministic rollouts): datasets and labels.
    for r in ("000", "001"):
        a, b = _tree(ref / "rounds" / r), _tree(run / "rounds" / r)
        for name in a:
            if name.startswith(("shards", "meta", "labels", "interventions")):
                assert a[name] == b[name], f"round {r}: {name} differs"
    keys = ("round", "beta", "labels", "interventions", "rollout_crashes", "collision_rate")
    assert [[x[k] for k in keys] for x in rows] == [[x[k] for k in keys] for x in rows_ref]
    assert rows[0]["beta"] == 1.0 and rows[1]["beta"] == 0.5
    assert (run / "rounds.md").is_file() and (run / "rounds.png").is_file()
    # A different config on the same run dir is refused.
    with pytest.raises(ValueError, match="different 'episodes'"):
        run_dagger(_cfg(episodes=3), "init-ckpt", run, hooks=Fakes().hooks())


def test_train_from_init_retrains_the_init_checkpoint_on_the_aggregate(tmp_path):
    """train_from="init": every round fine-tunes --init on all rounds so far (rollouts still
    use the last round's policy); a run whose config.json predates the key resumes as
    "previous"."""
    import json

    from motionlm.train.dagger import DaggerError, run_dagger

    fakes = Fakes()
    run_dagger(_cfg(train_from="init"), "init-ckpt", tmp_path / "a", hooks=fakes.hooks())
    assert fakes.finetuned == [("init-ckpt", ["000"]), ("init-ckpt", ["000", "001"])]
    with pytest.raises(DaggerError, match="train_from must be"):
        _cfg(train_from="scratch")
    # A legacy config (no train_from key) resumes with the default, refuses "init".
    b = tmp_path / "b"
    run_dagger(_cfg(rounds=1), "init-ckpt", b, hooks=Fakes().hooks())
    cfg_file = b / "config.json"
    cfg_file.write_text(
        json.dumps({k: v for k, v in json.loads(cfg_file.read_text()).items() if k != "train_from"})
    )
    run_dagger(_cfg(rounds=2), "init-ckpt", b, hooks=Fakes().hooks())
    with pytest.raises(ValueError, match="different 'train_from'"):
        run_dagger(_cfg(rounds=3, train_from="init"), "init-ckpt", b, hooks=Fakes().hooks())


def test_hg_dagger_logs_interventions_labels_only_them_and_scenarios_replay(tmp_path):
    import json

    from motionlm.agent.policy import ConstantVelocityPolicy, ExpertPolicy
    from motionlm.eval.scenarios import evaluate_scenarios, replay_scenario
    from motionlm.scenario import load_scenarios
    from motionlm.train.dagger import load_labels, run_dagger

    # Dense traffic and a learner that never brakes: the TTC gate must take over.
    cfg = _cfg(
        rounds=1,
        episodes=2,
        env_overrides={"vehicles_count": 15, "duration": 6, "vehicles_density": 2.0},
        gate={"kinds": ["ttc"], "ttc_threshold": 2.0},
    )
    from motionlm.config import from_dict, to_dict
    from motionlm.train.dagger import DaggerConfig

    cfg = from_dict(
        DaggerConfig, {**to_dict(cfg), "gate": {"kinds": ["ttc"], "ttc_threshold": 2.0}}
    )
    run = tmp_path / "hg"
    rows = run_dagger(cfg, "init-ckpt", run, hooks=Fakes().hooks())
    rdir = run / "rounds" / "000"
    ivs = [json.loads(x) for x in (rdir / "interventions.jsonl").read_text().splitlines()]
    assert len(ivs) >= 1 and rows[0]["interventions"] == len(ivs)
    assert all(iv["reason"] == "ttc" and iv["ttc"] < 2.0 for iv in ivs)
    assert {"time_s", "ego", "step", "seed"} <= set(ivs[0])
    assert rows[0]["interventions_per_km"] > 0
    # Labels only while the expert drives (interventions), at replan steps.
    arrays, meta = load_labels(rdir / "labels.safetensors")
    assert meta["reasons"] == ["ttc"]
    assert 0 < len(arrays["t0"]) and (arrays["t0"] % cfg.replan_every_steps == 0).all()
    first = (
        min(iv["step"] for iv in ivs if iv["seed"] == cfg.seed)
        if any(iv["seed"] == cfg.seed for iv in ivs)
        else None
    )
    if first is not None:
        mine = arrays["t0"][arrays["seed"] == cfg.seed]
        assert (mine >= first).all()  # nothing labelled before the first intervention
    # One regression scenario per intervention (and learner crash); replay is deterministic.
    scen = load_scenarios(run / "scenarios")
    assert len(scen) == rows[0]["scenarios_added"] >= len(ivs)
    s0 = scen[0]
    r1 = replay_scenario(s0, ConstantVelocityPolicy())
    r2 = replay_scenario(s0, ConstantVelocityPolicy())
    assert r1 == r2 and r1.prefix_matches
    summary = evaluate_scenarios(ExpertPolicy(), run / "scenarios", out_dir=tmp_path / "s")
    assert summary["num_scenarios"] == len(scen)
    assert (tmp_path / "s" / "scenarios.json").is_file()
    again = evaluate_scenarios(ExpertPolicy(), run / "scenarios")
    assert [r["passed"] for r in again["results"]] == [r["passed"] for r in summary["results"]]


# ---------------------------------------------------------------- end to end with the real model


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    """A 2-scene dataset and a randomly initialised small checkpoint."""
    import torch

    from motionlm.checkpoint import save_pretrained
    from motionlm.features import FeatureConfig
    from motionlm.model import ModelConfig, MotionLM
    from motionlm.tokenizer import build_tokenizer
    from motionlm.train.collect import CollectConfig, collect

    root = tmp_path_factory.mktemp("dagger_e2e")
    data = collect(
        CollectConfig(
            out=str(root / "data"), scenes=2, duration=8.0, env_config={"vehicles_count": 10}
        )
    )
    torch.manual_seed(0)
    feat = FeatureConfig(future_tokens=8)
    tok = build_tokenizer({"kind": "verlet"})
    model = MotionLM(ModelConfig.for_features(feat, tok.vocab_size, d_model=32, num_latents=8))
    ckpt = save_pretrained(root / "init" / "pretrained_model", model, tok, feat)
    return root, data, ckpt


@pytest.mark.slow
def test_dagger_round_with_real_finetune_and_eval(tiny_world):
    import json

    from motionlm.eval.closed_loop import evaluate
    from motionlm.train.dagger import closed_loop_evaluation, default_hooks, run_dagger

    root, data, ckpt = tiny_world
    cfg = _cfg(
        rounds=1,
        episodes=1,
        num_rollouts=2,
        train_steps=3,
        eval_episodes=1,
        train_overrides=("batch_size=4", "num_workers=0", "val_rollout_windows=0"),
    )
    hooks = default_hooks(data, closed_loop_evaluation(evaluate))
    rows = run_dagger(cfg, str(ckpt), root / "run", hooks)
    done = json.loads((root / "run" / "rounds" / "000" / "DONE").read_text())
    assert (root / "run" / "rounds" / "000" / "train" / "checkpoints" / "last").is_file()
    assert rows[-1]["labels"] > 0 and rows[-1]["collision_rate"] is not None
    assert done["checkpoint"].startswith(str(root / "run" / "rounds" / "000" / "train"))


@pytest.mark.slow
def test_catk_through_the_training_loop_freezes_all_but_attention(tiny_world):
    import torch

    from motionlm.checkpoint import load_pretrained
    from motionlm.train.catk import CatkConfig, CatkTransform
    from motionlm.train.loop import TrainConfig, train

    root, data, ckpt = tiny_world
    cfg = TrainConfig.finetune_defaults()
    import dataclasses

    cfg = dataclasses.replace(
        cfg,
        max_steps=3,
        batch_size=4,
        num_workers=0,
        eval_every=0,
        save_every=0,
        val_rollout_windows=0,
        lr=1e-2,
        warmup_steps=1,
        progress=False,
    )
    tf = CatkTransform(CatkConfig(top_k=8))
    res = train(cfg, data, root / "catk", init=str(ckpt), mode="finetune", batch_transform=tf)
    before = load_pretrained(str(ckpt)).model.state_dict()
    after = load_pretrained(str(res.checkpoint)).model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all("attn" in k or k.startswith("decoder.head") for k in changed)
    assert tf.frozen is not None and 0 < tf.frozen[0] < tf.frozen[1]


def test_lead_ttc_on_a_hand_built_highway_situation():
    from highway_env.vehicle.kinematics import Vehicle

    from motionlm.sim import make_env
    from motionlm.train.dagger.gates import lead_ttc

    env = make_env("highway", {"vehicles_count": 1, "duration": 2})
    env.reset(seed=0)
    u = env.unwrapped
    ego = u.vehicle
    road = u.road
    road.vehicles = [ego]
    ego.speed = 25.0
    lane = road.network.get_lane(ego.lane_index)
    s, _ = lane.local_coordinates(ego.position)
    assert lead_ttc(env) == float("inf")  # nobody ahead
    lead = Vehicle(
        road, lane.position(s + 25.0, 0.0), heading=lane.heading_at(s + 25.0), speed=15.0
    )
    road.vehicles.append(lead)
    # Gap 25 m centre to centre, minus half of both 5 m lengths = 20 m, closing at 10 m/s.
    assert lead_ttc(env) == pytest.approx(2.0, abs=1e-6)
    lead.speed = 30.0
    assert lead_ttc(env) == float("inf")
    # Bumpers overlapping: the gate counts it as touching (0 s) even as the lead pulls away.
    lead.position = lane.position(s + 4.0, 0.0)
    assert lead_ttc(env) == 0.0
    lead.position = lane.position(s + 25.0, 0.0)
    gate = InterventionGate(GateConfig(kinds=("ttc",), ttc_threshold=2.5, warmup_s=0), dt=0.1)
    lead.speed = 15.0
    assert gate.update(ttc=lead_ttc(env)) == (True, "ttc")
    # With the rollout's recorder: motionlm.lanes on the recorded frame gives the same numbers.
    from motionlm.sim.recorder import SceneRecorder

    rec = SceneRecorder(env, ego_label="learner")  # records the current frame
    assert lead_ttc(env, rec) == pytest.approx(2.0, abs=1e-3)
    lead.speed = 30.0
    rec.record()
    assert lead_ttc(env, rec) == float("inf")
    lead.position = lane.position(s + 4.0, 0.0)
    rec.record()
    assert lead_ttc(env, rec) == 0.0


def test_label_share_sets_the_repeat_of_the_labelled_windows(tmp_path):
    """label_share 0.3: labels x repeat ~ 0.3 / 0.7 of the good windows; None: label_repeat."""
    from motionlm.dataset import Dataset, write_dataset
    from motionlm.features import FeatureConfig
    from motionlm.train.dagger import DaggerConfig, DaggerError
    from motionlm.train.dagger.rounds import _label_repeat
    from motionlm.train.data import Source, WindowIndex, open_sources
    from motionlm.train.loop import TrainConfig
    from tests.fixtures import toy_scenes

    feat = FeatureConfig(num_context=6, num_polylines=4)
    write_dataset(tmp_path / "good", toy_scenes(6, num_agents=5, num_steps=120, seed=1))
    write_dataset(tmp_path / "lab", toy_scenes(1, num_agents=5, num_steps=120, seed=2))
    tcfg = TrainConfig.finetune_defaults()
    labels = [Source(Dataset(tmp_path / "lab"), centre="ego")]
    # Counted as the training loop enumerates them (fine-tuning windows start at step 0).
    args = (feat, tcfg.window_stride, tcfg.min_future_tokens, tcfg.window_start_step)
    n_good = len(WindowIndex.build(open_sources([tmp_path / "good"], "good", ("expert",)), *args))
    n_lab = len(WindowIndex.build(labels, *args))
    assert 0 < n_lab < n_good
    cfg = DaggerConfig(label_share=0.3)
    rep = _label_repeat(cfg, labels, tmp_path / "good", feat, tcfg)
    assert rep == max(1, round(0.3 / 0.7 * n_good / n_lab))
    share = rep * n_lab / (rep * n_lab + n_good)
    assert abs(share - 0.3) < 0.5 * n_lab / n_good + 1e-9
    assert (
        _label_repeat(DaggerConfig(label_share=None, label_repeat=4), labels, "x", feat, tcfg) == 4
    )
    with pytest.raises(DaggerError, match="label_share"):
        DaggerConfig(label_share=1.0)


def test_plan_choice_reaches_the_learner_and_legacy_runs_resume_as_mode(tmp_path):
    import json

    from motionlm.train.dagger import DaggerError, learner_kwargs, run_dagger

    assert learner_kwargs(_cfg(plan_choice="greedy")) == {
        "num_rollouts": 8,
        "plan_choice": "greedy",
        "plan_start": "trained",
        "top_p": 0.95,
    }
    assert learner_kwargs(_cfg(plan_tokens=5, plan_start="velocity", top_p=0.3)) == {
        "num_rollouts": 8,
        "plan_choice": "mode",
        "plan_start": "velocity",
        "top_p": 0.3,
        "plan_tokens": 5,
    }
    with pytest.raises(DaggerError, match="top_p must be in"):
        _cfg(top_p=0.0)
    # The checked planner with its fallback drives the rollouts as `motionlm eval` deploys it.
    assert learner_kwargs(
        _cfg(plan_choice="checked", check_brake=6.0, check_braking_others=True, top_p=0.5)
    ) == {
        "num_rollouts": 8,
        "plan_choice": "checked",
        "plan_start": "trained",
        "top_p": 0.5,
        "check_brake": 6.0,
        "check_braking_others": True,
    }
    with pytest.raises(DaggerError, match="plan_choice must be"):
        _cfg(plan_choice="best")
    with pytest.raises(DaggerError, match="need plan_choice=checked"):
        _cfg(check_brake=6.0)
    with pytest.raises(DaggerError, match="need plan_choice=checked"):
        _cfg(plan_choice="greedy", check_braking_others=True)
    with pytest.raises(DaggerError, match=r"check_brake must be in \(0, 6\]"):
        _cfg(plan_choice="checked", check_brake=7.0)
    with pytest.raises(DaggerError, match="plan_start must be"):
        _cfg(plan_start="past")
    with pytest.raises(DaggerError, match="plan_tokens must be >= 1"):
        _cfg(plan_tokens=0)
    b = tmp_path / "b"
    run_dagger(_cfg(rounds=1), "init-ckpt", b, hooks=Fakes().hooks())
    cfg_file = b / "config.json"
    old = {
        k: v
        for k, v in json.loads(cfg_file.read_text()).items()
        if k
        not in (
            "plan_choice",
            "plan_tokens",
            "plan_start",
            "top_p",
            "check_brake",
            "check_braking_others",
        )
    }
    cfg_file.write_text(json.dumps(old))  # a run from before the keys: it rolled out "mode"
    run_dagger(_cfg(rounds=2), "init-ckpt", b, hooks=Fakes().hooks())
    with pytest.raises(ValueError, match="different 'plan_choice'"):
        run_dagger(_cfg(rounds=3, plan_choice="greedy"), "init-ckpt", b, hooks=Fakes().hooks())


def test_rollout_policy_drives_instead_of_the_learner_and_every_replan_is_labelled(tmp_path):
    """rollout_policy="constant-velocity", beta0=0: the baseline drives (the ego keeps its
    speed), the learner is never built, each replan is labelled by the expert, and the
    fine-tuning starts from --init. A model path is refused (it would be the learner)."""
    import numpy as np

    from motionlm.dataset import Dataset
    from motionlm.train.dagger import LABELS_FILE, DaggerError, load_labels, run_dagger

    class NoLearner(Fakes):
        def make_learner(self, ckpt, cfg):
            raise AssertionError("the learner must not drive when rollout_policy is set")

    fakes = NoLearner()
    cfg = _cfg(rounds=1, beta0=0.0, rollout_policy="constant-velocity")
    run_dagger(cfg, "init-ckpt", tmp_path / "cv", hooks=fakes.hooks())
    assert fakes.finetuned == [("init-ckpt", ["000"])]
    rdir = tmp_path / "cv" / "rounds" / "000"
    sc = Dataset(rdir)[0]
    ego_speed = sc.tracks.speed[sc.ego][sc.tracks.valid[sc.ego]]
    assert np.ptp(ego_speed) < 1e-6  # constant velocity: never brakes, never speeds up
    labels, _ = load_labels(rdir / LABELS_FILE)
    steps = sc.tracks.valid[sc.ego].sum() - 1
    assert list(labels["t0"]) == list(range(0, int(steps), cfg.replan_every_steps))
    with pytest.raises(DaggerError, match="rollout_policy must be a built-in"):
        _cfg(rollout_policy="runs/ft")


def test_prior_labels_join_every_round_of_a_new_run(tmp_path):
    """prior_labels: an earlier run's labelled round dirs are fine-tuned on beside the new
    run's own rounds (DAgger's aggregate across runs with other rollout policies); a dir
    without labels is named before any rollout runs; the key is part of the run's config."""
    from motionlm.train.dagger import DaggerError, LabelledWindows, run_dagger

    first = Fakes()
    run_dagger(_cfg(rounds=1), "init-ckpt", tmp_path / "a", hooks=first.hooks())
    prior = tmp_path / "a" / "rounds" / "000"
    fakes = Fakes()
    cfg = _cfg(rounds=2, prior_labels=(str(prior),), rollout_policy="constant-velocity")
    run_dagger(cfg, "init-ckpt", tmp_path / "b", hooks=fakes.hooks())
    assert [names for _, names in fakes.finetuned] == [["000", "000"], ["000", "000", "001"]]
    weights = (tmp_path / "b" / "rounds" / "000" / "train" / "weights.txt").read_text()
    n_prior = len(LabelledWindows(prior, history_steps=10))
    assert n_prior > 0 and weights.startswith(f"init-ckpt + [{n_prior}, ")
    with pytest.raises(DaggerError, match=r"prior_labels: .*nowhere.*labels\.safetensors"):
        run_dagger(
            _cfg(rounds=1, prior_labels=(str(tmp_path / "nowhere"),)),
            "init-ckpt",
            tmp_path / "c",
            hooks=Fakes().hooks(),
        )
    assert not (tmp_path / "c" / "rounds").exists()
    with pytest.raises(ValueError, match="different 'prior_labels'"):
        run_dagger(
            _cfg(rounds=3, rollout_policy="constant-velocity"),
            "init-ckpt",
            tmp_path / "b",
            hooks=Fakes().hooks(),
        )


def _seeded_twice(policy, env, seed=500002):
    """Two episodes of a seeded rollout policy on one seed: the ego's paths are identical.
    Returns the second (row, episode)."""
    from motionlm.eval.closed_loop import run_episode

    paths = []
    for _ in range(2):
        row, ep = run_episode(policy, "highway", seed, env, mix="none")
        paths.append(ep.scene.tracks.xy[ep.scene.ego])
    np.testing.assert_array_equal(paths[0], paths[1])
    return row, ep


def test_drifting_expert_holds_heading_errors_the_expert_never_has():
    """The DART rollout policy for lateral drift: on the same seed the expert keeps its lane's
    heading (outside lane changes) while the drifting expert spends frames at a held heading
    error in the configured range; both are seeded (the same seed, the same episode)."""
    import numpy as np

    from motionlm.agent.policy import DriftingExpertPolicy, PolicyError, load_policy
    from motionlm.eval.closed_loop import run_episode

    env = {"lanes_count": 4, "vehicles_count": 5, "duration": 12}
    drift = load_policy("drifting-expert")
    assert isinstance(drift, DriftingExpertPolicy) and drift.ego_label == "learner"
    _, ep = _seeded_twice(drift, env)
    assert drift.lapse_steps > 10
    tr, e = ep.scene.tracks, ep.scene.ego
    h = np.abs(tr.heading[e][tr.valid[e]])  # straight lanes along +x: the heading error
    held = (h > 0.008) & (h < 0.045)
    _, ep_x = run_episode(load_policy("expert"), "highway", 500002, env, mix="none")
    hx = np.abs(ep_x.scene.tracks.heading[ep_x.scene.ego][ep_x.scene.tracks.valid[ep_x.scene.ego]])
    assert held.sum() >= 10 and held.sum() > 3 * ((hx > 0.008) & (hx < 0.045)).sum()
    with pytest.raises(PolicyError, match="lapse_s"):
        DriftingExpertPolicy(lapse_s=(2.0, 1.0))


def test_stopping_expert_stands_still_and_pulls_away_where_the_expert_never_slows():
    """The DART rollout policy for standing still: on the same seed the expert never drops
    below 20 m/s, while the stopping expert brakes to exactly 0 (never reverses), stands for
    its hold time and then pulls away under the expert again; both are seeded."""
    import numpy as np

    from motionlm.agent.policy import PolicyError, StoppingExpertPolicy, load_policy
    from motionlm.eval.closed_loop import run_episode

    env = {"lanes_count": 4, "vehicles_count": 5, "duration": 20}
    stop = load_policy("stopping-expert")
    assert isinstance(stop, StoppingExpertPolicy) and stop.ego_label == "learner"
    row, ep = _seeded_twice(stop, env)
    assert row["collision"] == 0.0 and stop.stand_steps >= 10
    xy = ep.scene.tracks.xy[ep.scene.ego]
    v = np.linalg.norm(np.diff(xy, axis=0), axis=-1) / 0.1
    assert v.min() < 0.05  # a standstill
    assert (np.diff(xy[:, 0]) > -1e-6).all()  # never backwards
    first_stand = int(np.argmax(v < 0.05))
    assert v[first_stand:].max() > 15.0  # and away again
    _, ep_x = run_episode(load_policy("expert"), "highway", 500002, env, mix="none")
    vx = np.linalg.norm(np.diff(ep_x.scene.tracks.xy[ep_x.scene.ego], axis=0), axis=-1) / 0.1
    assert vx.min() > 20.0
    with pytest.raises(PolicyError, match="decel"):
        StoppingExpertPolicy(decel=(4.0, 8.0))
    assert _cfg(rollout_policy="stopping-expert").rollout_policy == "stopping-expert"


def test_a_rollout_ends_once_the_ego_has_been_off_the_road_for_offroad_end_s(tmp_path):
    """highway-env drives on off the road; a round's rollout stops labelling 1 s after."""
    from motionlm.agent.policy import ExpertPolicy
    from motionlm.sim import Expert, make_env
    from motionlm.train.dagger import rollout_episode

    class SteersOff(ExpertPolicy):
        """The expert for 3 s, then a constant steer: off the road about 1-2 s later."""

        def reset(self, env, seed, recorder=None):
            super().reset(env, seed, recorder)
            self.calls = 0

        def act(self, env):
            self.calls += 1
            if self.calls <= 30:
                return super().act(env)
            return np.array([0.0, -0.15])  # (accel m/s^2, steering rad): to the -y side

    over = {"vehicles_count": 5, "duration": 20}
    env = make_env("highway", over)
    cfg = _cfg(offroad_end_s=1.0, env_overrides=over)
    ep = rollout_episode(env, 200000, SteersOff(), Expert(env), cfg, 0.0, 0)
    on = ep.scene.tracks.on_road[ep.scene.ego]
    assert ep.ended_offroad and not ep.crashed
    # Exactly the last 10 steps (1 s at 10 Hz) are off the road, none before them.
    assert not on[-10:].any() and on[:-10].all()
    assert ep.offroad_step == len(ep.actions) - 10
    assert 30 < ep.offroad_step and len(ep.actions) < 100  # well before the episode's end
    on_to_end = rollout_episode(
        env, 200000, SteersOff(), Expert(env), _cfg(offroad_end_s=None), 0.0, 0
    )
    assert not on_to_end.ended_offroad and len(on_to_end.actions) > len(ep.actions)
    # The departure is kept as a regression scenario the model must drive on the road.
    from motionlm.eval.scenarios import replay_scenario
    from motionlm.scenario import load_scenarios
    from motionlm.train.dagger.rounds import _write_scenarios

    assert _write_scenarios(tmp_path, cfg, 0, [ep], 0.1) == 1
    (sc,) = load_scenarios(tmp_path / "scenarios")
    assert sc.expected == "on_road" and sc.source["reason"] == "offroad"
    assert sc.start_step == ep.offroad_step - round(cfg.scenario_crash_lead_s / 0.1)
    assert not replay_scenario(sc, SteersOff()).passed
    assert replay_scenario(sc, ExpertPolicy()).passed


def test_offroad_end_s_is_checked():
    from motionlm.train.dagger import DaggerConfig, DaggerError

    with pytest.raises(DaggerError, match="offroad_end_s"):
        DaggerConfig(offroad_end_s=0.0)
