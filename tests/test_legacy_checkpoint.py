"""A checkpoint saved by an older layout of the code loads and drives identically.

tests/data/checkpoint_v1 (see its NOTICE.md) was written before the modules moved; the
expected positions, controls and metrics were recorded by that code. Changes to module paths,
config defaults or the feature pipeline must leave old checkpoints driving the same.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from motionlm.agent.policy import load_policy
from motionlm.checkpoint import load_pretrained
from motionlm.eval.closed_loop import run_episode

CKPT = Path(__file__).parent / "data" / "checkpoint_v1"
TINY = {"vehicles_count": 6, "duration": 2}
EXPECTED = json.loads((CKPT / "expected_driving.json").read_text())


def test_old_checkpoint_loads_with_its_recorded_config():
    pre = load_pretrained(CKPT)
    assert pre.model_cfg.d_model == 32
    assert pre.features.start_delta == "velocity"
    assert pre.tokenizer.vocab_size == pre.model_cfg.vocab_size


@pytest.mark.parametrize("key", sorted(EXPECTED))
def test_old_checkpoint_drives_as_it_did(key):
    plan_choice, seed = key.split("/")
    want = EXPECTED[key]
    p = load_policy(CKPT, num_rollouts=4, plan_choice=plan_choice, seed=0)
    row, log = run_episode(p, "highway", int(seed), TINY)
    xy = log.scene.tracks.xy[log.scene.ego].astype(np.float64)
    np.testing.assert_allclose(xy, np.array(want["ego_xy"]), atol=1e-5)
    np.testing.assert_allclose(log.controls, np.array(want["controls"]), atol=1e-5)
    for name, value in want["metrics"].items():
        assert row[name] == pytest.approx(value, abs=1e-5, nan_ok=True), name
