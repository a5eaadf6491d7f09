"""Motion tokenizers: future waypoints <-> discrete motion tokens.

    from motionlm.tokenizer import StartState, build_tokenizer
    tok = build_tokenizer({"kind": "verlet"})                  # the default (MotionLM)
    tok = build_tokenizer(cfg_dict, tensors)                   # from a checkpoint
    save_tokenizer(tok, "tokenizer.safetensors"); tok = load_tokenizer("tokenizer.safetensors")

Kinds: "verlet" (`VerletTokenizer`, the default) and "kdisks" (`KDisksTokenizer`, fitted with
`fit_kdisks`). The interface is in `motionlm.tokenizer.base`.
"""

from __future__ import annotations

import json
import os
from typing import Any

import torch

from motionlm.tokenizer.base import (
    TOKENIZER_VERSION,
    Encoded,
    MotionTokenizer,
    StartState,
    TokenizerError,
    TokenizerMismatchError,
    TokState,
)
from motionlm.tokenizer.kdisks import KDisksConfig, KDisksTokenizer, fit_kdisks
from motionlm.tokenizer.verlet import VerletConfig, VerletTokenizer

KINDS: dict[str, type[MotionTokenizer]] = {"verlet": VerletTokenizer, "kdisks": KDisksTokenizer}
_META_KEYS = ("kind", "version", "vocab_size")


def build_tokenizer(
    cfg: dict[str, Any] | None = None, tensors: dict[str, torch.Tensor] | None = None
) -> MotionTokenizer:
    """Build a tokenizer from a `to_dict()` mapping (kind defaults to 'verlet') and, for
    k-disks, its `tensors()`. Unknown keys, kinds or versions raise TokenizerError."""
    cfg = dict(cfg or {})
    kind = cfg.get("kind", "verlet")
    if kind not in KINDS:
        raise TokenizerError(f"tokenizer config key 'kind': {kind!r} is not one of {list(KINDS)}")
    version = cfg.get("version", TOKENIZER_VERSION)
    if version != TOKENIZER_VERSION:
        raise TokenizerMismatchError(
            f"tokenizer config key 'version': {version!r}, this code reads {TOKENIZER_VERSION}"
        )
    body = {k: v for k, v in cfg.items() if k not in _META_KEYS}
    tok = KINDS[kind].from_dict(body, tensors)  # type: ignore[attr-defined]
    if "vocab_size" in cfg and cfg["vocab_size"] != tok.vocab_size:
        raise TokenizerMismatchError(
            f"tokenizer config key 'vocab_size': {cfg['vocab_size']} but the {kind} config "
            f"gives {tok.vocab_size} tokens"
        )
    return tok


def save_tokenizer(tok: MotionTokenizer, path: str | os.PathLike) -> None:
    """Write `tensors()` to a safetensors file with `to_dict()` as JSON metadata ('config')."""
    from safetensors.torch import save_file

    tensors = {k: v.contiguous() for k, v in tok.tensors().items()}
    save_file(tensors, str(path), metadata={"config": json.dumps(tok.to_dict())})


def load_tokenizer(path: str | os.PathLike) -> MotionTokenizer:
    """Rebuild a tokenizer written by `save_tokenizer`."""
    from safetensors import SafetensorError, safe_open

    if not os.path.exists(path):
        raise TokenizerError(f"tokenizer file {path} does not exist")
    if not os.path.isfile(path):
        raise TokenizerError(f"tokenizer file {path} is not a regular file")
    try:
        open(path, "rb").close()  # safetensors reports EACCES as a missing file
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except PermissionError:
        raise TokenizerError(f"tokenizer file {path} cannot be read (permission denied)") from None
    except (SafetensorError, OSError) as e:
        why = " ".join(str(e).split()).removeprefix("Error while deserializing header: ")
        raise TokenizerError(
            f"tokenizer file {path} is not a readable safetensors file ({why})"
        ) from None
    if "config" not in meta:
        raise TokenizerError(f"tokenizer file {path}: no 'config' metadata (not a tokenizer file)")
    try:
        cfg = json.loads(meta["config"])
    except json.JSONDecodeError as e:
        raise TokenizerError(f"tokenizer file {path}: 'config' metadata is not JSON: {e}") from None
    if not isinstance(cfg, dict):
        raise TokenizerError(f"tokenizer file {path}: 'config' metadata is not a JSON object")
    try:
        return build_tokenizer(cfg, tensors)
    except TokenizerError as e:
        raise type(e)(f"tokenizer file {path}: {e}") from None


__all__ = [
    "KINDS",
    "TOKENIZER_VERSION",
    "Encoded",
    "KDisksConfig",
    "KDisksTokenizer",
    "MotionTokenizer",
    "StartState",
    "TokState",
    "TokenizerError",
    "TokenizerMismatchError",
    "VerletConfig",
    "VerletTokenizer",
    "build_tokenizer",
    "fit_kdisks",
    "load_tokenizer",
    "save_tokenizer",
]
