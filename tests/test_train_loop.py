"""The training loop: overfitting, bit-exact resume, fine-tuning, CLIs and their errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from motionlm.checkpoint import CheckpointError, load_pretrained
from motionlm.cli import main as cli_main
from motionlm.config import ConfigError, apply_overrides
from motionlm.dataset import Dataset, write_dataset
from motionlm.tokenizer import build_tokenizer
from motionlm.train.data import Source, WindowData, WindowError, WindowIndex
from motionlm.train.loop import (
    TrainConfig,
    lr_lambda,
    model_inputs,
    param_groups,
    step_weights,
    token_loss,
    train,
)
from tests.fixtures import TINY_TRAIN, toy_scenes

VOCAB = build_tokenizer({"kind": "verlet"}).vocab_size
TINY = list(TINY_TRAIN)


def tiny_cfg(*extra: str, base: TrainConfig | None = None) -> TrainConfig:
    return apply_overrides(base or TrainConfig(), [*TINY, *extra])


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("loopdata") / "toy"
    write_dataset(root, toy_scenes(4, num_agents=5, num_steps=120, seed=11), shard_size=2)
    return root


def losses(run) -> list[float]:
    recs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"] for r in recs if r["kind"] == "train"]


def test_tiny_model_overfits_tiny_dataset(tmp_path):
    root = tmp_path / "one"
    write_dataset(root, toy_scenes(1, num_agents=4, num_steps=70, seed=5))
    cfg = tiny_cfg(
        "max_steps=150",
        "batch_size=8",
        "lr=0.01",
        "warmup_steps=10",
        "val_fraction=0.0",
        "eval_every=0",
        "save_every=0",
        "log_every=50",
        "window_stride=10",
    )
    res = train(cfg, root, tmp_path / "run")
    pre = load_pretrained(tmp_path / "run")
    index = WindowIndex.build([Source(Dataset(root))], pre.features, 10, 8)
    batch = WindowData(index, pre.features, pre.tokenizer)[list(range(len(index)))]
    with torch.no_grad():
        logits, _ = pre.model(model_inputs(batch, "cpu"), batch["tokens"], batch["token_valid"])
    _, n, correct = token_loss(logits, batch["tokens"], batch["token_valid"])
    acc = float(correct / n)
    assert acc > 0.95, acc
    assert res.train_loss < 0.3
    assert (tmp_path / "run" / "loss.png").stat().st_size > 1000


def test_resume_is_bit_exact(data_dir, tmp_path):
    cfg = tiny_cfg("max_steps=8", "batch_size=8", "log_every=1", "save_every=4", "eval_every=4")
    train(cfg, data_dir, tmp_path / "full")
    train(cfg, data_dir, tmp_path / "cut", stop_at=4)
    assert len(losses(tmp_path / "cut")) == 4
    train(cfg, data_dir, tmp_path / "cut", resume=True)
    full, cut = losses(tmp_path / "full"), losses(tmp_path / "cut")
    assert len(full) == 8
    assert cut == full  # identical floats, not just close
    a = load_pretrained(tmp_path / "full").model.state_dict()
    b = load_pretrained(tmp_path / "cut").model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_validation_metrics_and_constant_velocity(data_dir, tmp_path):
    cfg = tiny_cfg("max_steps=3", "batch_size=8", "val_fraction=0.3", "log_every=1")
    res = train(cfg, data_dir, tmp_path / "run")
    for key in ("val_nll", "val_acc", "minADE@8s", "minFDE@8s", "cv_ADE@8s", "cv_FDE@8s"):
        assert key in res.val and np.isfinite(res.val[key]), key
    assert res.val["minFDE@8s"] >= res.val["minADE@8s"] >= 0
    # The toy agents accelerate by up to 1 m/s^2: constant velocity misses by <= 0.5 a t^2.
    assert 0 < res.val["cv_FDE@8s"] < 0.5 * 1.0 * 8.0**2 + 1.0
    rec = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    train_rec = [r for r in rec if r["kind"] == "train"]
    assert all(0.0 <= r["data_wait_share"] <= 1.0 and r["tokens_per_s"] > 0 for r in train_rec)
    info = next(r for r in rec if r["kind"] == "info")
    assert info["num_parameters"] == res.num_parameters > 0


def test_schedule_and_param_groups():
    cfg = TrainConfig(warmup_steps=10, max_steps=110, min_lr_ratio=0.1)
    f = lr_lambda(cfg)
    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0)
    assert f(60) == pytest.approx(0.55) and f(110) == pytest.approx(0.1)
    from motionlm.model import ModelConfig, MotionLM

    model = MotionLM(ModelConfig(d_model=32, num_heads=2, num_latents=4, vocab_size=10))
    groups = {g["name"]: g for g in param_groups(model, 1e-3, 0.1, encoder_lr_scale=0.1)}
    assert groups["encoder/decay"]["lr"] == pytest.approx(1e-4)
    assert groups["decoder/decay"]["lr"] == pytest.approx(1e-3)
    nodecay = [p for g in groups.values() if g["weight_decay"] == 0.0 for p in g["params"]]
    decay = [p for g in groups.values() if g["weight_decay"] > 0 for p in g["params"]]
    assert all(p.dim() >= 2 for p in decay)
    assert any(p.dim() == 1 for p in nodecay)  # biases and norms
    n_all = sum(p.numel() for p in model.parameters())
    assert sum(p.numel() for p in decay + nodecay) == n_all


def test_cli_pretrain_then_finetune(data_dir, tmp_path, capsys):
    pre = tmp_path / "pre"
    args = ["--data", str(data_dir), "--out", str(pre), *TINY, "max_steps=4", "batch_size=8"]
    assert cli_main(["pretrain", *args, "--lr=0.002"]) == 0
    saved = json.loads((pre / "config.json").read_text())
    assert (
        saved["lr"] == 0.002 and saved["max_steps"] == 4 and saved["model"]["vocab_size"] == VOCAB
    )
    # The README's pre-training recipe is the default.
    assert saved["oversample_interactions"] == 3 and saved["features"]["start_delta"] == "velocity"
    # Resume with a longer schedule from the run's own config.
    assert (
        cli_main(
            ["pretrain", "--data", str(data_dir), "--out", str(pre), "--resume", "max_steps=6"]
        )
        == 0
    )
    assert (pre / "checkpoints" / "last").read_text().strip() == "000006"

    ft = tmp_path / "ft"
    assert (
        cli_main(
            [
                "finetune",
                "--init",
                str(pre),
                "--data",
                str(data_dir),
                "--out",
                str(ft),
                *TINY,
                "max_steps=3",
                "batch_size=4",
            ]
        )
        == 0
    )
    cfg = json.loads((ft / "config.json").read_text())
    assert cfg["mode"] == "finetune" and cfg["loss_agents"] == "centre"
    assert cfg["lr"] == 3e-4 and cfg["encoder_lr_scale"] == 1.0
    # The README's fine-tuning recipe is the default.
    assert cfg["oversample_interactions"] == 4 and cfg["window_start_step"] == 0
    # Model and features came from the checkpoint, not from the finetune defaults.
    assert cfg["model"]["d_model"] == 32 and cfg["features"]["num_context"] == 6
    out = capsys.readouterr().out
    assert "run:" in out and "val_nll" in out


def test_resume_keeps_a_run_recorded_before_the_recipe_defaults(data_dir, tmp_path):
    """A run whose config.json predates oversample_interactions and features.start_delta
    continues with the values it was trained with (1, past), not today's defaults (3,
    velocity): the checkpoint's features and the schedule stay the run's own."""
    pre = tmp_path / "old"
    args = ["--data", str(data_dir), "--out", str(pre)]
    old = ["oversample_interactions=1", "features.start_delta=past"]
    assert cli_main(["pretrain", *args, *TINY, "batch_size=8", "max_steps=2", *old]) == 0
    saved = json.loads((pre / "config.json").read_text())
    del saved["oversample_interactions"], saved["features"]["start_delta"]
    (pre / "config.json").write_text(json.dumps(saved))
    assert cli_main(["pretrain", *args, "--resume", "max_steps=3"]) == 0
    resumed = json.loads((pre / "config.json").read_text())
    assert resumed["oversample_interactions"] == 1 and resumed["features"]["start_delta"] == "past"
    assert (pre / "checkpoints" / "last").read_text().strip() == "000003"


def test_finetune_uses_only_good_centre_agents(data_dir, tmp_path):
    cfg = tiny_cfg("max_steps=2", "batch_size=4")
    train(cfg, data_dir, tmp_path / "pre")
    ft_cfg = tiny_cfg(
        "max_steps=2",
        "batch_size=4",
        "oversample_interactions=1",  # count each window once
        base=TrainConfig.finetune_defaults(),
    )
    train(ft_cfg, data_dir, tmp_path / "ft", init=tmp_path / "pre", mode="finetune")
    info = next(json.loads(x) for x in (tmp_path / "ft" / "metrics.jsonl").read_text().splitlines())
    ds = Dataset(data_dir)
    good = WindowIndex.build(
        [Source(ds, centre="good")],
        load_pretrained(tmp_path / "pre").features,
        first_t0=ft_cfg.window_start_step,
    )
    assert info["train_windows"] + info["val_windows"] == len(good)
    assert info["data"] == [{"source": str(data_dir), "fingerprint": ds.fingerprint}]


def test_bad_inputs_give_clear_errors(data_dir, tmp_path, capsys):
    with pytest.raises(ConfigError, match=r"unknown config key 'lrr'.*did you mean 'lr'"):
        apply_overrides(TrainConfig(), ["lrr=1"])
    rc = cli_main(
        ["pretrain", "--data", str(data_dir), "--out", str(tmp_path / "x"), "--model.d_modle=64"]
    )
    assert rc == 2
    err = capsys.readouterr().err
    assert "d_modle" in err and "did you mean" in err and "d_model" in err

    (tmp_path / "notdata").mkdir()
    rc = cli_main(["pretrain", "--data", str(tmp_path / "notdata"), "--out", str(tmp_path / "y")])
    assert rc == 2
    assert "notdata" in capsys.readouterr().err

    with pytest.raises(WindowError, match="has no checkpoint"):
        train(tiny_cfg(), data_dir, tmp_path / "fresh", resume=True)

    # Fine-tuning on a dataset without good drivers.
    bad = []
    for sc in toy_scenes(2, num_agents=3, num_steps=80, seed=1):
        tr = sc.tracks
        bad.append(
            sc.replace(tracks=tr.__class__(**{**tr.__dict__, "driver": np.full_like(tr.driver, 5)}))
        )
    write_dataset(tmp_path / "reckless", bad)
    pre = tmp_path / "pre"
    train(tiny_cfg("max_steps=1", "batch_size=4"), data_dir, pre)
    with pytest.raises(WindowError, match="no good-driving windows"):
        train(
            tiny_cfg(base=TrainConfig.finetune_defaults()),
            tmp_path / "reckless",
            tmp_path / "ft",
            init=pre,
            mode="finetune",
        )

    # features.* overrides cannot change an --init checkpoint's features (the model was
    # trained on them): an error, not a silently ignored key.
    with pytest.raises(ConfigError, match=r"features.\* overrides .* do not apply"):
        train(
            tiny_cfg("features.start_delta=past", base=TrainConfig.finetune_defaults()),
            data_dir,
            tmp_path / "ft_sd",
            init=pre,
            mode="finetune",
        )

    # A dataset at another rate than the checkpoint's features.
    write_dataset(tmp_path / "fast", toy_scenes(2, num_steps=200, dt=0.05))
    with pytest.raises(WindowError, match=r"dataset dt=0.05 does not match features.dt=0.1"):
        train(
            tiny_cfg(base=TrainConfig.finetune_defaults()),
            tmp_path / "fast",
            tmp_path / "ft2",
            init=pre,
            mode="finetune",
        )

    # A checkpoint whose tokenizer is not the one its model was trained with.
    cfg_file = pre / "checkpoints" / "000001" / "pretrained_model" / "config.json"
    meta = json.loads(cfg_file.read_text())
    meta["tokenizer"] = {"kind": "verlet", "verlet_bins": 13}
    cfg_file.write_text(json.dumps(meta))
    rc = cli_main(
        ["finetune", "--init", str(pre), "--data", str(data_dir), "--out", str(tmp_path / "ft3")]
    )
    assert rc == 2
    assert "vocab mismatch" in capsys.readouterr().err
    with pytest.raises(CheckpointError):
        load_pretrained(pre)


def test_step_weights_halve_every_halflife_and_weight_the_loss():
    assert step_weights(None, 4, 0.5) is None
    w = step_weights(1.0, 5, 0.5)
    torch.testing.assert_close(w, torch.tensor([1.0, 2**-0.5, 0.5, 2**-1.5, 0.25]))
    # Loss on a hand-made case: CE of token t is t (via logits), weights w_t -> sum w_t * t.
    V = 3
    logits = torch.zeros(1, 1, 5, V)
    targets = torch.zeros(1, 1, 5, dtype=torch.long)
    for t in range(5):  # CE_t = log(1 + 2 e^{t}) - 0: grows with t
        logits[0, 0, t, 1:] = float(t)
    ce = torch.log1p(2 * torch.exp(torch.arange(5.0)))
    valid = torch.ones(1, 1, 5, dtype=torch.bool)
    s, n, _ = token_loss(logits, targets, valid, step_weight=w)
    torch.testing.assert_close(s, (ce * w).sum())
    torch.testing.assert_close(n, w.sum())
    s0, n0, _ = token_loss(logits, targets, valid)
    assert s / n < s0 / n0  # the late (high-CE) tokens weigh less
    with pytest.raises(ConfigError, match="step_weight_halflife_s"):
        TrainConfig(step_weight_halflife_s=0.0)
