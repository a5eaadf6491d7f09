"""The exported-model runtime needs only numpy + onnxruntime (no torch, no highway-env).

Fast: a subprocess whose import system refuses torch, highway-env, gymnasium, onnx, safetensors
and the torch-side motionlm modules runs a prediction and joint futures on a tiny export.
Slow: a brand-new venv with only `pip install onnxruntime numpy` and a copy of the numpy-only
motionlm files (RUNTIME_FILES: the core modules the runtime uses and the whole
motionlm/runtime package) does the same.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.fixtures import straight_scene

pytestmark = pytest.mark.filterwarnings("ignore::FutureWarning")

ROOT = Path(__file__).resolve().parents[1]
# Paths under motionlm/: every file of the runtime package, whatever its modules are.
RUNTIME_FILES = (
    "__init__.py",
    "scene.py",
    "geometry.py",
    "features.py",
    "aggregate.py",
    *sorted(
        p.relative_to(ROOT / "motionlm").as_posix()
        for p in (ROOT / "motionlm" / "runtime").glob("*.py")
    ),
)
BLOCKED = (
    "torch",
    "highway_env",
    "gymnasium",
    "onnx",
    "onnxscript",
    "safetensors",
    "motionlm.model",
    "motionlm.tokenizer",
    "motionlm.train",
    "motionlm.eval",
    "motionlm.checkpoint",
    "motionlm.export",
    "motionlm.rollout",
    "motionlm.sim",
)

# Runs inside the child interpreter: argv = export dir, inputs .npz, output .json, blocked names.
RUNNER = r"""
import importlib.abc, json, sys

blocked = [b for b in sys.argv[4].split(",") if b]


class Refuse(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if any(name == b or name.startswith(b + ".") for b in blocked):
            raise ImportError(f"blocked import: {name}")
        return None


sys.meta_path.insert(0, Refuse())

import numpy as np

from motionlm.runtime import load_exported
from motionlm.scene import AgentTracks, RoadMap, Scene

data = dict(np.load(sys.argv[2]))
model = load_exported(sys.argv[1])
batch = {k[6:]: v for k, v in data.items() if k.startswith("batch.")}
greedy = model.predict(batch, num_rollouts=2, greedy=True)
sampled = model.predict(batch, num_rollouts=4, seed=7, top_p=0.9)
tracks = AgentTracks(**{k[7:]: v for k, v in data.items() if k.startswith("tracks.")})
road = RoadMap(**{k[5:]: v for k, v in data.items() if k.startswith("road.")})
scene = Scene("env-test", "hand", 0, 0.1, 0, tracks, road).validate()
modes = model.joint_futures(scene, t0=20, centre=1, num_rollouts=8, num_modes=3, seed=0)
try:
    import torch  # noqa: F401

    torch_importable = True
except ImportError:
    torch_importable = False
json.dump(
    {
        "greedy": greedy.tokens.tolist(),
        "greedy_xy": greedy.xy.tolist(),
        "sampled": sampled.tokens.tolist(),
        "modes_shape": list(modes.xy.shape),
        "modes_prob": modes.prob.tolist(),
        "torch_importable": torch_importable,
        "loaded": sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "highway_env")),
        "motionlm_modules": sorted(m for m in sys.modules if m.split(".")[0] == "motionlm"),
    },
    open(sys.argv[3], "w"),
)
"""


def _load_test_module(name: str):
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def export_case(tmp_path_factory):
    """An ONNX export of a tiny model, an inputs .npz, and what eager / in-process give."""
    import torch

    from motionlm.checkpoint import load_pretrained
    from motionlm.export import example_batch, export_model
    from motionlm.rollout import predict
    from motionlm.runtime import load_exported

    tx = _load_test_module("test_export")
    root = tmp_path_factory.mktemp("env")
    pre = load_pretrained(tx._tiny_checkpoint(root))
    out = export_model(pre, root / "onnx", "onnx")
    batch = example_batch(pre.features, pre.model_cfg, 2, 4, seed=11)
    scene = straight_scene(A=4, T=60)
    arrays = {f"batch.{k}": v for k, v in batch.items()}
    arrays |= {f"tracks.{k}": v for k, v in scene.tracks.__dict__.items()}
    arrays |= {f"road.{k}": v for k, v in scene.road.__dict__.items()}
    np.savez(root / "inputs.npz", **arrays)
    eager = predict(pre.model, pre.tokenizer, batch, 2, torch.Generator().manual_seed(0), 0.0)
    here = load_exported(out).predict(batch, num_rollouts=4, seed=7, top_p=0.9)
    return {
        "dir": out,
        "inputs": root / "inputs.npz",
        "eager_tokens": np.asarray(eager.tokens),
        "eager_xy": np.asarray(eager.xy),
        "sampled_here": here.tokens,
    }


def _run(python: str, cwd: Path, case: dict, tmp_path: Path, blocked: tuple[str, ...]) -> dict:
    """Run RUNNER with `python` from `cwd` (the script's folder is first on sys.path)."""
    script = cwd / "run_runtime.py"
    script.write_text(RUNNER)
    out = tmp_path / "result.json"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    proc = subprocess.run(
        [
            python,
            "-s",
            str(script),
            str(case["dir"]),
            str(case["inputs"]),
            str(out),
            ",".join(blocked),
        ],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


def _check(res: dict, case: dict) -> None:
    assert np.array_equal(np.array(res["greedy"]), case["eager_tokens"])
    assert np.abs(np.array(res["greedy_xy"]) - case["eager_xy"]).max() <= 1e-3
    assert np.array_equal(np.array(res["sampled"]), case["sampled_here"])
    assert res["modes_shape"] == [3, 3, 5, 2]
    assert abs(sum(res["modes_prob"]) - 1.0) < 1e-6
    assert res["loaded"] == []


def test_runtime_works_with_torch_and_friends_blocked(export_case, tmp_path):
    # The child imports motionlm from this checkout (the editable install), blocker on.
    res = _run(sys.executable, tmp_path, export_case, tmp_path, BLOCKED)
    _check(res, export_case)
    assert res["torch_importable"] is False
    # Every motionlm module it imported is one of the files the fresh-venv test copies.
    for name in res["motionlm_modules"]:
        parts = name.split(".")[1:]
        is_pkg = (ROOT.joinpath("motionlm", *parts) / "__init__.py").is_file()
        rel = "/".join([*parts, "__init__.py"] if is_pkg else parts) + ("" if is_pkg else ".py")
        assert rel in RUNTIME_FILES, name


@pytest.mark.slow
def test_runtime_in_a_fresh_venv_with_only_onnxruntime_and_numpy(export_case, tmp_path):
    import numpy
    import onnxruntime

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py = str(venv / "bin" / "python")
    pins = [f"onnxruntime=={onnxruntime.__version__}", f"numpy=={numpy.__version__}"]
    pip = subprocess.run(
        [
            py,
            "-m",
            "pip",
            "install",
            "--no-input",
            "--quiet",
            "-c",
            str(ROOT / "constraints.txt"),
            *pins,
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert pip.returncode == 0, pip.stderr[-3000:]
    pkg = tmp_path / "app"
    for name in RUNTIME_FILES:
        (pkg / "motionlm" / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / "motionlm" / name, pkg / "motionlm" / name)
    res = _run(py, pkg, export_case, tmp_path, ())  # nothing blocked: torch is simply absent
    _check(res, export_case)
    assert res["torch_importable"] is False
