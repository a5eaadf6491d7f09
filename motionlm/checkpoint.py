"""Checkpoints: a self-contained model directory plus the training state, written atomically.

A run directory looks like this (the contract in docs/CONTRACTS.md)::

    RUN/
      config.json                      resolved TrainConfig of the run
      metrics.jsonl                    one JSON object per logged step / validation
      loss.png                         loss curve, written at the end
      checkpoints/
        last                           text file naming the newest step dir, e.g. "000300"
        000300/
          pretrained_model/            everything needed to *use* the model
            config.json                {format, format_version, model, tokenizer, features, train_info}
            model.safetensors          model weights (strict state dict)
            tokenizer.safetensors      tokenizer tensors (Verlet bins / k-disks vocabulary)
          training_state/
            state.pt                   optimizer, scheduler, RNG states, step, epoch, sample position
                                       (tensors and primitives only: torch.load(weights_only=True))

Writes go into a hidden temporary directory next to the target which is renamed into place
only once complete, and `last` is replaced atomically after that, so a crash mid-save leaves
the previous checkpoint intact and `last` pointing at it.

    save_checkpoint("runs/pre", 300, model, tokenizer, features, opt, sched, capture_rng_state(), {})
    pre = load_pretrained("runs/pre")          # RUN dir, step dir or pretrained_model dir
    logits, _ = pre.model(inputs, tokens, token_valid)
"""

from __future__ import annotations

import json
import logging
import os
import random
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file, save_model

from motionlm import __version__
from motionlm.config import (
    ConfigError,
    atomic_write_text,
    from_dict,
    os_error_text,
    read_json,
    to_dict,
)
from motionlm.features import FeatureConfig

log = logging.getLogger(__name__)

FORMAT = "motionlm-checkpoint"
FORMAT_VERSION = 1
PRETRAINED = "pretrained_model"
TRAINING_STATE = "training_state"
CHECKPOINTS = "checkpoints"
LAST = "last"


class CheckpointError(ValueError):
    """A checkpoint is missing, incomplete or inconsistent. The message names the file."""


@dataclass(frozen=True)
class Pretrained:
    """A loaded model directory: the model in eval mode plus what it was trained with."""

    model: torch.nn.Module  # motionlm.model.MotionLM
    tokenizer: Any  # motionlm.tokenizer.MotionTokenizer
    features: FeatureConfig
    model_cfg: Any  # motionlm.model.ModelConfig
    train_info: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None  # the pretrained_model directory it came from


def _unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The bare model under DistributedDataParallel / torch.compile wrappers."""
    while True:
        inner = getattr(model, "module", None) or getattr(model, "_orig_mod", None)
        if not isinstance(inner, torch.nn.Module):
            return model
        model = inner


def _model_cfg(model: torch.nn.Module) -> Any:
    cfg = getattr(model, "cfg", None)
    if cfg is None:
        raise CheckpointError(
            f"{type(model).__name__} has no `cfg` attribute: cannot save its configuration"
        )
    return cfg


# ----------------------------------------------------------------------------- writing


def _write_pretrained_files(
    target: Path,
    model: torch.nn.Module,
    tokenizer: Any,
    features: FeatureConfig,
    extra: dict[str, Any] | None,
) -> None:
    """Write the three files of a pretrained_model dir into `target` (which must exist)."""
    model = _unwrap(model)
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "motionlm_version": __version__,
        "model": to_dict(_model_cfg(model)),
        "tokenizer": tokenizer.to_dict(),
        "features": to_dict(features),
        "train_info": dict(extra or {}),
    }
    (target / "config.json").write_text(json.dumps(meta, indent=2) + "\n")
    save_model(model, str(target / "model.safetensors"))
    tensors = {k: v.detach().cpu().contiguous() for k, v in dict(tokenizer.tensors()).items()}
    save_file(tensors, str(target / "tokenizer.safetensors"), metadata={"kind": tokenizer.kind})


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_dir(target: Path, fill: Callable[[Path], None]) -> Path:
    """Create `target` by filling a temp dir next to it and renaming it into place."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp"))
    try:
        fill(tmp)
        _fsync_dir(tmp)
        if target.exists():
            # os.replace cannot overwrite a non-empty directory: move the old one aside first.
            old = target.with_name(f".{target.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(target, old)
            os.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, target)
        _fsync_dir(target.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def save_pretrained(
    directory: str | os.PathLike,
    model: torch.nn.Module,
    tokenizer: Any,
    features: FeatureConfig,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a `pretrained_model` directory atomically. `extra` goes into config.json's train_info."""
    return _atomic_dir(
        Path(directory), lambda d: _write_pretrained_files(d, model, tokenizer, features, extra)
    )


def capture_rng_state() -> dict[str, Any]:
    """Python, numpy and torch (CPU and CUDA) RNG states as tensors / lists of ints."""
    py_version, py_state, py_gauss = random.getstate()
    np_kind, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()  # noqa: NPY002 (the global state)
    state: dict[str, Any] = {
        "python": {"version": py_version, "state": list(py_state), "gauss": py_gauss},
        "numpy": {
            "kind": str(np_kind),
            "keys": torch.from_numpy(np.asarray(np_keys, dtype=np.int64)),
            "pos": int(np_pos),
            "has_gauss": int(np_has_gauss),
            "gauss": float(np_gauss),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of `capture_rng_state`."""
    py = state["python"]
    random.setstate((py["version"], tuple(py["state"]), py["gauss"]))
    n = state["numpy"]
    np.random.set_state(  # noqa: NPY002
        (n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"])
    )
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(
    run_dir: str | os.PathLike,
    step: int,
    model: torch.nn.Module,
    tokenizer: Any,
    features: FeatureConfig,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    rng_state: dict[str, Any],
    extra: dict[str, Any] | None = None,
    keep_last: int | None = None,
) -> Path:
    """Write RUN/checkpoints/<step:06d>/ atomically, then point `last` at it.

    `extra` holds primitives (epoch, sample position, train_info); it is stored both in
    training_state/state.pt and (as `train_info`) in the pretrained_model config.json.
    `keep_last=N` deletes all but the newest N step dirs afterwards (None keeps all).
    """
    run = Path(run_dir)
    ckpts = run / CHECKPOINTS
    name = f"{int(step):06d}"
    extra = dict(extra or {})

    def fill(d: Path) -> None:
        (d / PRETRAINED).mkdir()
        _write_pretrained_files(d / PRETRAINED, model, tokenizer, features, {**extra, "step": step})
        (d / TRAINING_STATE).mkdir()
        state = {
            "format_version": FORMAT_VERSION,
            "step": int(step),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict() if scheduler is not None else {},
            "rng": rng_state,
            "extra": extra,
        }
        torch.save(state, d / TRAINING_STATE / "state.pt")

    out = _atomic_dir(ckpts / name, fill)
    atomic_write_text(ckpts / LAST, name + "\n")
    if keep_last is not None and keep_last > 0:
        _prune(ckpts, keep_last, protect=name)
    log.info("saved checkpoint %s", out)
    return out


def _step_dirs(ckpts: Path) -> list[Path]:
    return sorted(p for p in ckpts.iterdir() if p.is_dir() and p.name.isdigit())


def _prune(ckpts: Path, keep_last: int, protect: str) -> None:
    dirs = _step_dirs(ckpts)
    for p in dirs[:-keep_last]:
        if p.name != protect:
            shutil.rmtree(p, ignore_errors=True)


# ----------------------------------------------------------------------------- reading


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """The step dir (holding pretrained_model/ and training_state/) or pretrained_model dir.

    Accepts a RUN dir (follows checkpoints/last), a step dir or a pretrained_model dir.
    """
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"checkpoint path {p} does not exist")
    if (p / CHECKPOINTS).is_dir():
        last = p / CHECKPOINTS / LAST
        if not last.exists():
            raise CheckpointError(f"{p}: missing file {last} (no completed checkpoint in this run)")
        try:
            name = last.read_bytes().decode("utf-8").strip()
        except OSError as e:
            raise CheckpointError(f"{last} {os_error_text(e)}") from None
        except UnicodeDecodeError:
            raise CheckpointError(
                f"{last} is not a text file naming a step dir (e.g. 000300)"
            ) from None
        if not name:
            raise CheckpointError(f"{last} is empty (it names the newest step dir, e.g. 000300)")
        step = p / CHECKPOINTS / name
        if not (step / PRETRAINED).is_dir():
            raise CheckpointError(f"{last} names {step.name!r}, which is not a checkpoint dir")
        return step
    if (p / PRETRAINED).is_dir():
        return p
    if (p / "model.safetensors").is_file() or _is_pretrained_config(p / "config.json"):
        return p
    raise CheckpointError(
        f"{p} is not a checkpoint: expected a run dir with {CHECKPOINTS}/, a step dir with "
        f"{PRETRAINED}/, or a {PRETRAINED} dir with config.json and model.safetensors"
    )


def _is_pretrained_config(path: Path) -> bool:
    try:
        return json.loads(path.read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def pretrained_dir(path: str | os.PathLike) -> Path:
    p = resolve_checkpoint(path)
    return p / PRETRAINED if (p / PRETRAINED).is_dir() else p


def read_pretrained_config(path: str | os.PathLike) -> dict[str, Any]:
    """The validated config.json of a pretrained_model dir (format and version checked)."""
    d = pretrained_dir(path)
    f = d / "config.json"
    if not f.exists():
        raise CheckpointError(f"{d}: missing file {f.name}")
    meta = read_json(f, "checkpoint config", CheckpointError)
    if not isinstance(meta, dict):
        raise CheckpointError(f"{f}: expected a JSON object, got {type(meta).__name__}")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{f}: key 'format' must be {FORMAT!r}, got {meta.get('format')!r}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{f}: key 'format_version' is {meta.get('format_version')!r}, this motionlm "
            f"({__version__}) reads version {FORMAT_VERSION}"
        )
    for key in ("model", "tokenizer", "features"):
        if not isinstance(meta.get(key), dict):
            raise CheckpointError(f"{f}: missing key {key!r}")
    return meta


def load_pretrained(path: str | os.PathLike, device: str | torch.device = "cpu") -> Pretrained:
    """Rebuild model, tokenizer and feature config from a checkpoint (strict weights)."""
    from motionlm.model import ModelConfig, MotionLM
    from motionlm.tokenizer import build_tokenizer

    d = pretrained_dir(path)
    meta = read_pretrained_config(d)
    for fname in ("model.safetensors", "tokenizer.safetensors"):
        if not (d / fname).exists():
            raise CheckpointError(f"{d}: missing file {fname}")
        if not (d / fname).is_file():
            raise CheckpointError(f"{d / fname} is not a regular file")
    try:
        # Checkpoints written before ModelConfig.fuse_tokens / neighbour_mlp / lead_features /
        # lane_features existed lack them.
        model_cfg = from_dict(
            ModelConfig,
            {
                "fuse_tokens": False,
                "neighbour_mlp": False,
                "lead_features": False,
                "lane_features": False,
                "lane_geometry": "band",
                **meta["model"],
            },
            _prefix="model.",
        )
        # ... and FeatureConfig.map_kinds: they were trained on the legacy map encoding.
        features = from_dict(
            FeatureConfig,
            {"map_kinds": "v1", "agent_types": False, **meta["features"]},
            _prefix="features.",
        )
    except (ConfigError, TypeError) as e:
        raise CheckpointError(f"{d / 'config.json'}: {e}") from None
    tok_file = d / "tokenizer.safetensors"
    try:
        _check_readable(tok_file)
        tok_tensors = load_file(str(tok_file))
    except (SafetensorError, OSError) as e:
        raise CheckpointError(_unreadable_safetensors(tok_file, e)) from None
    try:
        tokenizer = build_tokenizer(meta["tokenizer"], tok_tensors or None)
    except ValueError as e:
        raise CheckpointError(f"{d / 'tokenizer.safetensors'}: {e}") from None
    vocab = getattr(model_cfg, "vocab_size", None)
    if vocab is not None and vocab != tokenizer.vocab_size:
        raise CheckpointError(
            f"{d / 'config.json'}: vocab mismatch: model.vocab_size={vocab} but the tokenizer "
            f"({tokenizer.kind}) has {tokenizer.vocab_size} tokens"
        )
    model = MotionLM(model_cfg)
    load_weights(model, d / "model.safetensors")
    model.to(device).eval()
    return Pretrained(
        model=model,
        tokenizer=tokenizer,
        features=features,
        model_cfg=model_cfg,
        train_info=dict(meta.get("train_info", {})),
        path=d,
    )


def load_weights(model: torch.nn.Module, file: str | os.PathLike) -> None:
    """Strictly load a model.safetensors (missing / unexpected / mis-shaped keys are errors)."""
    from safetensors.torch import load_model

    try:
        _check_readable(file)
        missing, unexpected = load_model(_unwrap(model), str(file), strict=True)
    except (SafetensorError, OSError) as e:  # not a safetensors file (at all, or any more)
        raise CheckpointError(_unreadable_safetensors(file, e)) from None
    except RuntimeError as e:
        raise CheckpointError(
            f"{file}: weights do not match the model config: {_one_line(e)}"
        ) from None
    if missing or unexpected:  # defensive: strict=True already raises on these
        raise CheckpointError(f"{file}: missing keys {missing}, unexpected keys {unexpected}")


def _one_line(e: BaseException) -> str:
    """An exception's message on one line (torch's and safetensors' can span several)."""
    return " ".join(str(e).split()) or type(e).__name__


def _check_readable(file: str | os.PathLike) -> None:
    """Raise the OSError of opening `file` (safetensors reports EACCES as a missing file)."""
    open(file, "rb").close()


def _unreadable_safetensors(file: str | os.PathLike, e: BaseException) -> str:
    if isinstance(e, OSError) and Path(file).is_dir():
        return f"{file} is a directory, not a safetensors file"
    if isinstance(e, OSError):
        return f"{file} {os_error_text(e)}"
    # SafetensorError: "Error while deserializing header: header too small", ...
    why = _one_line(e).removeprefix("Error while deserializing header: ")
    return f"{file} is not a readable safetensors file ({why}): truncated or replaced?"


def load_training_state(path: str | os.PathLike) -> dict[str, Any]:
    """training_state/state.pt of a RUN or step dir, loaded with weights_only=True."""
    import pickle

    step_dir = resolve_checkpoint(path)
    f = step_dir / TRAINING_STATE / "state.pt"
    if not f.exists():
        raise CheckpointError(f"{step_dir}: missing file {TRAINING_STATE}/state.pt")
    if not f.is_file():
        raise CheckpointError(f"{f} is not a regular file")
    try:
        _check_readable(f)
    except OSError as e:
        raise CheckpointError(f"{f} {os_error_text(e)}") from None
    try:
        state = torch.load(f, map_location="cpu", weights_only=True)
    except EOFError:
        raise CheckpointError(f"{f} is empty or cut short (not a torch.save file)") from None
    except RuntimeError as e:  # torch's zip reader: "failed finding central directory", ...
        raise CheckpointError(
            f"{f} is not a complete torch.save archive ({_one_line(e)[:80]}): truncated or "
            "replaced?"
        ) from None
    except (pickle.UnpicklingError, OSError):  # OSError: torch's seek in a non-archive
        raise CheckpointError(
            f"{f} is not a torch.save file of tensors and primitives (weights_only load "
            "failed): truncated or replaced?"
        ) from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{f}: expected a dict, got {type(state).__name__}")
    if state.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{f}: key 'format_version' is {state.get('format_version')!r}, expected {FORMAT_VERSION}"
        )
    if isinstance(state.get("step"), bool) or not isinstance(state.get("step"), int):
        raise CheckpointError(f"{f}: key 'step' must be an integer, got {state.get('step')!r}")
    for key in ("optimizer", "scheduler", "rng"):
        if not isinstance(state.get(key), dict):
            raise CheckpointError(f"{f}: key {key!r} must be a dict")
    return state


def check_dataset_compatible(pre: Pretrained, dataset_dt: float, where: str) -> None:
    """Refuse a dataset whose step dt differs from the checkpoint's features / tokenizer."""
    if abs(float(dataset_dt) - pre.features.dt) > 1e-6:
        raise CheckpointError(
            f"{where}: dataset dt={dataset_dt} does not match the checkpoint's features.dt="
            f"{pre.features.dt} ({pre.path})"
        )
    check = getattr(pre.tokenizer, "check_compatible", None)
    if check is not None:
        check(pre.tokenizer.to_dict(), float(dataset_dt))
