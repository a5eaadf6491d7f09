"""The README's quick start runs as written, at small sizes.

The commands are read from the README's "Quick start" block; only sizes are rewritten
(scenes, steps, episodes, tiny model) so the test takes minutes, and every rewrite must find
its target, so a README edit that changes a command fails here until the test follows.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY_MODEL = (
    "model.d_model=32 model.num_heads=2 model.enc_layers=1 model.dec_layers=1 model.num_latents=8"
)
# (pattern, replacement): each must match at least once in the quick-start block
SIZES = [
    (r"--scenes \d+", "--scenes 3"),
    (r"--duration \d+", "--duration 12 --env-config vehicles_count=8"),
    (
        r"(\$M pretrain [^\n]*)",
        rf"\1 max_steps=3 batch_size=4 eval_every=3 save_every=3 val_rollout_windows=2 {TINY_MODEL}",
    ),
    (
        r"(\$M finetune [^\n]*)",
        r"\1 max_steps=2 batch_size=4 eval_every=2 save_every=2 val_rollout_windows=2",
    ),
    (
        r"(\$M eval [^\n]*)--episodes \d+",
        r"\1--episodes 1 --env-config duration=3 vehicles_count=6",
    ),
    (
        r"(\$M dagger [^\n]*)--episodes \d+",
        r"\1--episodes 1 train_steps=2 eval_episodes=0 "
        + '\'env_overrides={"duration": 3, "vehicles_count": 6}\'',
    ),
    (r"--workers \d+", "--workers 1"),
]


def quick_start() -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"## Quick start\s+```bash\n(.*?)```", text, re.S)
    assert m, "README.md has no '## Quick start' bash block"
    return m.group(1)


def test_quick_start_block_names_every_stage():
    block = quick_start()
    for cmd in ("collect", "data verify", "pretrain", "finetune", "eval", "export", "dagger"):
        assert f"$M {cmd}" in block, cmd


@pytest.mark.slow
def test_quick_start_runs_as_written(tmp_path):
    block = quick_start()
    for pattern, repl in SIZES:
        block, n = re.subn(pattern, repl, block)
        assert n, f"the README's quick start no longer contains {pattern!r}"
    bindir = Path(sys.executable).parent
    block = block.replace("M=.venv/bin/motionlm", f"M={bindir / 'motionlm'}")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "RERUN_ANALYTICS": "false"}
    res = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", block],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert res.returncode == 0, f"{block}\n--- stderr ---\n{res.stderr[-4000:]}"
    for path in (
        "data/hw/meta/info.json",
        "runs/ft/checkpoints/last",
        "runs/eval/metrics.json",
        "runs/eval/ep0.rrd",
        "runs/export/export.json",
        "runs/eval_export/metrics.json",
        "runs/dagger/rounds/000/DONE",
    ):
        assert (tmp_path / path).is_file(), path
