"""Checkpoints: round trip, atomic saves, weights_only loading, clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import motionlm.checkpoint as ck
from motionlm.features import FeatureConfig, make_window, stack_windows
from motionlm.model import ModelConfig, ModelInputs, MotionLM
from motionlm.tokenizer import build_tokenizer
from motionlm.train.data import encode_batch
from tests.fixtures import toy_scenes

FEAT = FeatureConfig(num_context=6, num_polylines=4)


def tiny_model(tok, seed: int = 0) -> MotionLM:
    torch.manual_seed(seed)
    cfg = ModelConfig.for_features(
        FEAT, tok.vocab_size, d_model=32, num_heads=2, enc_layers=1, dec_layers=1, num_latents=8
    )
    return MotionLM(cfg)


def batch_and_inputs(tok):
    sc = toy_scenes(1, num_agents=5, num_steps=120, seed=2)[0]
    batch = {
        k: torch.from_numpy(v)
        for k, v in stack_windows([make_window(sc, 20, a, FEAT) for a in range(3)]).items()
    }
    encode_batch(tok, batch, FEAT.num_modeled)
    return batch, ModelInputs.from_batch(batch)


def opt_and_sched(model):
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0 / (s + 1))
    return opt, sched


def one_step(model, opt, sched, batch, inputs):
    _, loss = model(inputs, batch["tokens"], batch["token_valid"])
    opt.zero_grad()
    loss.backward()
    opt.step()
    sched.step()
    return float(loss.detach())


@pytest.fixture
def setup():
    tok = build_tokenizer({"kind": "verlet"})
    model = tiny_model(tok)
    opt, sched = opt_and_sched(model)
    batch, inputs = batch_and_inputs(tok)
    return tok, model, opt, sched, batch, inputs


def test_round_trip_from_run_step_and_pretrained_dirs(tmp_path, setup):
    tok, model, opt, sched, batch, inputs = setup
    one_step(model, opt, sched, batch, inputs)
    step_dir = ck.save_checkpoint(tmp_path, 1, model, tok, FEAT, opt, sched, ck.capture_rng_state())
    assert step_dir == tmp_path / "checkpoints" / "000001"
    assert (tmp_path / "checkpoints" / "last").read_text().strip() == "000001"
    model.eval()
    want, _ = model(inputs, batch["tokens"], batch["token_valid"])
    for path in (tmp_path, step_dir, step_dir / "pretrained_model"):
        pre = ck.load_pretrained(path)
        assert pre.features == FEAT
        assert pre.tokenizer.to_dict() == tok.to_dict()
        assert pre.model_cfg == model.cfg
        assert pre.train_info["step"] == 1
        got, _ = pre.model(inputs, batch["tokens"], batch["token_valid"])
        torch.testing.assert_close(got, want, rtol=0, atol=0)


def test_every_pt_loads_with_weights_only(tmp_path, setup):
    tok, model, opt, sched, batch, inputs = setup
    one_step(model, opt, sched, batch, inputs)
    ck.save_checkpoint(
        tmp_path,
        1,
        model,
        tok,
        FEAT,
        opt,
        sched,
        ck.capture_rng_state(),
        {"epoch": 0, "sample_position": 32},
    )
    files = list(tmp_path.rglob("*.pt"))
    assert files
    for f in files:
        state = torch.load(f, weights_only=True)
        assert state["step"] == 1 and state["extra"]["sample_position"] == 32
    # The optimizer state restores into a fresh optimizer, and RNG states restore exactly.
    opt2, sched2 = opt_and_sched(tiny_model(tok, seed=1))
    opt2.load_state_dict(state["optimizer"])
    sched2.load_state_dict(state["scheduler"])
    assert sched2.last_epoch == 1
    ck.restore_rng_state(state["rng"])
    a = torch.rand(3)
    ck.restore_rng_state(state["rng"])
    torch.testing.assert_close(torch.rand(3), a)


def test_crash_mid_save_keeps_previous_checkpoint(tmp_path, setup, monkeypatch):
    tok, model, opt, sched, batch, inputs = setup
    ck.save_checkpoint(tmp_path, 1, model, tok, FEAT, opt, sched, ck.capture_rng_state())
    before = ck.load_pretrained(tmp_path).model.state_dict()
    one_step(model, opt, sched, batch, inputs)

    def boom(*args, **kwargs):
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(ck.torch, "save", boom)  # fails after the weights were written
    with pytest.raises(OSError, match="simulated"):
        ck.save_checkpoint(tmp_path, 2, model, tok, FEAT, opt, sched, ck.capture_rng_state())
    monkeypatch.undo()
    ckpts = tmp_path / "checkpoints"
    assert (ckpts / "last").read_text().strip() == "000001"
    assert sorted(p.name for p in ckpts.iterdir()) == ["000001", "last"]  # no partial dir left
    after = ck.load_pretrained(tmp_path).model.state_dict()
    for k in before:
        torch.testing.assert_close(after[k], before[k], rtol=0, atol=0)


def test_keep_last_prunes_old_checkpoints(tmp_path, setup):
    tok, model, opt, sched, *_ = setup
    for s in (10, 20, 30, 40):
        ck.save_checkpoint(
            tmp_path, s, model, tok, FEAT, opt, sched, ck.capture_rng_state(), keep_last=2
        )
    names = sorted(p.name for p in (tmp_path / "checkpoints").iterdir() if p.is_dir())
    assert names == ["000030", "000040"]


def test_save_pretrained_is_loadable_and_overwrites(tmp_path, setup):
    tok, model, *_ = setup
    d = ck.save_pretrained(tmp_path / "export_me", model, tok, FEAT, {"note": "x"})
    d = ck.save_pretrained(tmp_path / "export_me", model, tok, FEAT, {"note": "y"})
    pre = ck.load_pretrained(d)
    assert pre.train_info == {"note": "y"}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_clear_errors(tmp_path, setup):
    tok, model, opt, sched, *_ = setup
    with pytest.raises(ck.CheckpointError, match="does not exist"):
        ck.load_pretrained(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ck.CheckpointError, match="is not a checkpoint"):
        ck.load_pretrained(tmp_path / "empty")
    run = tmp_path / "run"
    step = ck.save_checkpoint(run, 5, model, tok, FEAT, opt, sched, ck.capture_rng_state())
    cfg_file = step / "pretrained_model" / "config.json"
    meta = json.loads(cfg_file.read_text())

    # A checkpoint whose tokenizer config is another tokenizer (13 Verlet bins: 169 tokens).
    other = dict(meta, tokenizer={"kind": "verlet", "verlet_bins": 13})
    cfg_file.write_text(json.dumps(other))
    with pytest.raises(
        ck.CheckpointError, match=r"vocab mismatch: model.vocab_size=\d+ but the tokenizer"
    ):
        ck.load_pretrained(run)

    cfg_file.write_text(json.dumps(dict(meta, format_version=99)))
    with pytest.raises(ck.CheckpointError, match=r"format_version.*99"):
        ck.load_pretrained(run)

    cfg_file.write_text(json.dumps(meta))
    (step / "pretrained_model" / "model.safetensors").unlink()
    with pytest.raises(ck.CheckpointError, match=r"missing file model.safetensors"):
        ck.load_pretrained(run)

    (run / "checkpoints" / "last").write_text("000777\n")
    with pytest.raises(ck.CheckpointError, match="names '000777'"):
        ck.load_pretrained(run)


def test_strict_weights(tmp_path, setup):
    tok, model, *_ = setup
    d = ck.save_pretrained(tmp_path / "m", model, tok, FEAT)
    meta = json.loads((d / "config.json").read_text())
    meta["model"]["d_model"] = 64
    meta["model"]["num_heads"] = 4
    (d / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ck.CheckpointError, match="weights do not match"):
        ck.load_pretrained(d)


def test_dataset_dt_check(tmp_path, setup):
    tok, model, *_ = setup
    pre = ck.load_pretrained(ck.save_pretrained(tmp_path / "m", model, tok, FEAT))
    ck.check_dataset_compatible(pre, 0.1, "data/x")
    with pytest.raises(ck.CheckpointError, match=r"data/x: dataset dt=0.2"):
        ck.check_dataset_compatible(pre, 0.2, "data/x")
    assert isinstance(pre.path, Path)


def test_checkpoints_without_map_kinds_keep_the_legacy_map_encoding(tmp_path, setup):
    tok, model, *_ = setup
    d = ck.save_pretrained(tmp_path / "m", model, tok, FEAT)
    assert ck.load_pretrained(d).features.map_kinds == "all"  # new checkpoints
    meta = json.loads((d / "config.json").read_text())
    meta["features"].pop("map_kinds")
    (d / "config.json").write_text(json.dumps(meta))
    assert ck.load_pretrained(d).features.map_kinds == "v1"  # trained on the legacy encoding


def test_damaged_files_raise_checkpoint_errors_naming_them(tmp_path, setup):
    """Truncated / replaced weights, tokenizer and training state: CheckpointError with the
    file's path, never a safetensors / pickle / zip error."""
    tok, model, opt, sched, *_ = setup
    step = ck.save_checkpoint(tmp_path, 1, model, tok, FEAT, opt, sched, ck.capture_rng_state())
    pre_dir = step / "pretrained_model"
    for name in ("model.safetensors", "tokenizer.safetensors"):
        f = pre_dir / name
        good = f.read_bytes()
        for bad in (good[: len(good) // 2], b"", b'{"not": "safetensors"}'):
            f.write_bytes(bad)
            with pytest.raises(ck.CheckpointError, match=rf"{name} is not a readable safetensors"):
                ck.load_pretrained(tmp_path)
        f.write_bytes(good)
    state = step / "training_state" / "state.pt"
    good = state.read_bytes()
    for bad, msg in (
        # where the cut falls decides whether torch's zip reader or unpickler notices
        (good[: len(good) // 2], r"not a (complete torch\.save archive|torch\.save file)"),
        (b"", "empty or cut short"),
        (b"\xff" * 64, "not a torch.save file of tensors"),
    ):
        state.write_bytes(bad)
        with pytest.raises(ck.CheckpointError, match=rf"state\.pt is {msg}"):
            ck.load_training_state(tmp_path)
    torch.save({"format_version": 1, "step": "x"}, state)
    with pytest.raises(ck.CheckpointError, match=r"state\.pt: key 'step' must be an integer"):
        ck.load_training_state(tmp_path)
    state.unlink()
    state.mkdir()
    with pytest.raises(ck.CheckpointError, match=r"state\.pt is not a regular file"):
        ck.load_training_state(tmp_path)
    (tmp_path / "checkpoints" / "last").write_bytes(b"\xff\xfe")
    with pytest.raises(ck.CheckpointError, match=r"last is not a text file"):
        ck.load_pretrained(tmp_path)
