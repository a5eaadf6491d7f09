"""Two-process gloo DDP (torchrun) follows the single-process loss curve."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from motionlm.dataset import write_dataset
from tests.fixtures import toy_scenes

ARGS = [
    "model.d_model=32",
    "model.num_heads=2",
    "model.enc_layers=1",
    "model.dec_layers=1",
    "model.num_latents=8",
    "features.num_context=6",
    "features.num_polylines=4",
    "num_workers=0",
    "num_threads=1",
    "progress=false",
    "max_steps=6",
    "batch_size=8",
    "log_every=1",
    "save_every=3",
    "eval_every=0",
    "val_windows=8",
    "val_rollout_windows=0",
    "lr=0.003",
    "warmup_steps=2",
]


def run_losses(run) -> list[float]:
    recs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"] for r in recs if r["kind"] == "train"]


@pytest.mark.slow
def test_two_process_gloo_matches_single_process(tmp_path):
    data = tmp_path / "data"
    write_dataset(data, toy_scenes(4, num_agents=5, num_steps=120, seed=21), shard_size=2)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    common = ["--data", str(data), *ARGS]
    single = subprocess.run(
        [sys.executable, "-m", "motionlm.cli", "pretrain", "--out", str(tmp_path / "one"), *common],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert single.returncode == 0, single.stderr[-2000:]
    ddp = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "motionlm.cli",
            "pretrain",
            "--out",
            str(tmp_path / "two"),
            *common,
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    one, two = run_losses(tmp_path / "one"), run_losses(tmp_path / "two")
    assert len(one) == len(two) == 6
    # Same global batches, gradients normalised by the global token count: equal up to
    # float summation order.
    for a, b in zip(one, two):
        assert abs(a - b) < 1e-4 * max(1.0, abs(a)), (one, two)
    info = [json.loads(x) for x in (tmp_path / "two" / "metrics.jsonl").read_text().splitlines()]
    assert info[0]["world_size"] == 2
    assert (tmp_path / "two" / "checkpoints" / "last").read_text().strip() == "000006"
