"""CAT-K on real logs: the closest-to-log rollout on a WOMD window and `finetune --catk` on
converted WOMD records through the CLI."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from motionlm.cli import main as cli_main
from tests.fixtures import TINY_TRAIN
from tests.realdata_paths import WOMD_FILE


def _womd_batch():
    from motionlm.features import FeatureConfig, make_window, stack_windows
    from motionlm.realdata import list_records, read_record
    from motionlm.scene import ROLE_PREDICT

    scene = read_record(list_records("womd", [WOMD_FILE])[0])
    feat = FeatureConfig(future_tokens=16, num_modeled=4, num_context=6, num_polylines=8)
    t0 = scene.current_step
    role = scene.tracks.role
    # the tracks to predict that are logged over the whole 8 s (valid future everywhere)
    full = scene.tracks.valid[:, t0:].all(axis=1)
    centres = [int(a) for a in np.flatnonzero((role & ROLE_PREDICT) > 0) if full[a]]
    assert len(centres) >= 2, centres
    wins = [make_window(scene, t0, c, feat) for c in centres[:2]]
    batch = {k: torch.from_numpy(v) for k, v in stack_windows(wins).items()}
    return feat, batch


def test_catk_rollout_on_a_womd_window_stays_on_the_log():
    from motionlm.model import ModelConfig, MotionLM
    from motionlm.tokenizer import build_tokenizer
    from motionlm.train.catk import CatkConfig, CatkTransform

    feat, batch = _womd_batch()
    tok = build_tokenizer({"kind": "verlet"})
    torch.manual_seed(0)
    model = MotionLM(ModelConfig.for_features(feat, tok.vocab_size, d_model=32, num_latents=8))
    fut = batch["future_xy"].float()
    # The centre agents (slot 0) are logged over the whole horizon.
    assert bool(batch["future_valid"][:, 0].all())

    def centre_err(top_k: int) -> np.ndarray:
        tf = CatkTransform(CatkConfig(top_k=top_k, freeze=False))
        tf(model, tok, batch)
        return (tf.last.rolled_xy[:, 0] - fut[:, 0]).norm(dim=-1).numpy()  # (B, T)

    # Top-K = the whole vocabulary: CAT-K degenerates to the log's nearest token every step,
    # so the rollout tracks the real log within the tokenizer's resolution over all 8 s.
    full = centre_err(tok.vocab_size)
    assert float(full.max()) < 0.5, full.max()
    # An untrained model's top 8 of V: the nearest candidate is coarser, but the rollout
    # is pulled back to the log every step instead of drifting away.
    k8 = centre_err(8)
    assert float(k8.mean()) > float(full.mean())
    assert float(k8[:, -1].max()) < 20.0, k8[:, -1]


TINY = [*TINY_TRAIN, "batch_size=4"]


@pytest.mark.slow
def test_finetune_catk_on_converted_womd_through_the_cli(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for i in range(2):
        os.symlink(WOMD_FILE, src / f"part-{i}.tfrecord")
    data, pre, ft = tmp_path / "womd", tmp_path / "pre", tmp_path / "catk"
    assert cli_main(["data", "convert", "--format", "womd", str(src), "--out", str(data)]) == 0
    assert cli_main(["pretrain", "--data", str(data), "--out", str(pre), *TINY, "max_steps=2"]) == 0
    argv = ["finetune", "--catk", "--init", str(pre), "--data", str(data), "--out", str(ft)]
    assert cli_main([*argv, *TINY, "max_steps=3"]) == 0
    cfg = json.loads((ft / "config.json").read_text())
    assert cfg["catk"] is True and cfg["mode"] == "finetune"
    assert (ft / "checkpoints" / "last").read_text().strip() == "000003"
    rows = [json.loads(line) for line in (ft / "metrics.jsonl").read_text().splitlines()]
    info = next(r for r in rows if r["kind"] == "info")
    # CAT-K trains the decoder's attention and the head only (the encoder is frozen).
    assert 0 < info["trainable_parameters"] < info["num_parameters"]
    train = [r for r in rows if r["kind"] == "train"]
    assert train and all(np.isfinite(r["loss"]) for r in train)
