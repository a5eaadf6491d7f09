"""The export format: what export.json says, how it is parsed and checked against the files.

An export directory holds `export.json` (SPEC_FILE), the graph files it names and the
tokenizer's .npy tensors. `read_spec(dir)` parses export.json (`parse_spec`), refuses other
formats and format versions, checks that every file it uses is listed and (with `verify`)
that every listed file's sha256 matches, and logs a warning when the packages that run the
export differ from the ones that made it (`motionlm.runtime.versions`).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from motionlm import __version__
from motionlm.features import FeatureConfig
from motionlm.runtime.versions import log_version_mismatches

EXPORT_FORMAT = "motionlm-export"
# 2: one cross K/V and cache tensor per decoder layer (cross_k_i, k_cache_i, new_k_i, ...)
# instead of stacked (layers, ...) ones; 3: the decoder step takes the scene tensors per scene
# and R rollouts of each. Keys added within a version are optional (quantization_details,
# created_with's package versions): exports without them load.
FORMAT_VERSION = 3
SPEC_FILE = "export.json"
GRAPH_NAMES: tuple[str, ...] = ("encoder", "decoder_step")
# Optional weight quantisations of ONNX exports (export.json key "quantization"): "int8" =
# onnxruntime dynamic quantisation of the decoder step's constant-weight MatMuls except the
# logits head (int8 weights per output column in [-64, 64], activations uint8 per tensor,
# quantised per call; embedding tables, attention and the encoder stay float32), which
# onnxruntime's own kernels run; no extra runtime dependency. What an export quantised is in
# its "quantization_details" (see motionlm.export.int8_plan).
QUANTIZATIONS: tuple[str, ...] = ("int8",)


def cross_names(layers: int) -> tuple[str, ...]:
    """cross_k_0 .. cross_k_{n-1}, cross_v_0 .. : encoder outputs, decoder-step inputs."""
    return (*(f"cross_k_{i}" for i in range(layers)), *(f"cross_v_{i}" for i in range(layers)))


def cache_names(layers: int) -> tuple[str, ...]:
    """k_cache_0 .., v_cache_0 ..: the decoder step's self-attention cache inputs."""
    return (*(f"k_cache_{i}" for i in range(layers)), *(f"v_cache_{i}" for i in range(layers)))


def new_cache_names(layers: int) -> tuple[str, ...]:
    """new_k_0 .., new_v_0 ..: the grown caches the decoder step returns."""
    return (*(f"new_k_{i}" for i in range(layers)), *(f"new_v_{i}" for i in range(layers)))


DTYPES: dict[str, np.dtype] = {
    "float32": np.dtype(np.float32),
    "int64": np.dtype(np.int64),
    "bool": np.dtype(np.bool_),
}


class ExportError(ValueError):
    """An export directory is missing, malformed, of another version, or fails its checksums."""


class InputSpecError(ExportError):
    """An input array does not match the export spec; the message names the graph and input."""


# --------------------------------------------------------------------------------------------
# The spec: what export.json says about every graph


@dataclass(frozen=True)
class TensorSpec:
    """One graph input or output: dims are ints (fixed) or names (symbolic, e.g. "B", "S")."""

    name: str
    dtype: str  # a key of DTYPES
    shape: tuple[int | str, ...]

    @staticmethod
    def from_json(d: Mapping[str, Any], where: str) -> TensorSpec:
        try:
            name, dtype, shape = d["name"], d["dtype"], d["shape"]
        except (KeyError, TypeError):
            raise ExportError(
                f"{where}: a tensor entry needs name, dtype and shape: {d!r}"
            ) from None
        if dtype not in DTYPES:
            raise ExportError(f"{where}: tensor {name!r} has unknown dtype {dtype!r}")
        return TensorSpec(str(name), str(dtype), tuple(shape))

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}


@dataclass(frozen=True)
class GraphSpec:
    """One exported graph: its file and its ordered inputs and outputs."""

    name: str
    file: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    @staticmethod
    def from_json(name: str, d: Mapping[str, Any], where: str) -> GraphSpec:
        w = f"{where}: graphs.{name}"
        if not isinstance(d, Mapping) or "file" not in d:
            raise ExportError(f"{w} needs a 'file' entry")
        return GraphSpec(
            name=name,
            file=str(d["file"]),
            inputs=tuple(TensorSpec.from_json(t, f"{w}.inputs") for t in d.get("inputs", ())),
            outputs=tuple(TensorSpec.from_json(t, f"{w}.outputs") for t in d.get("outputs", ())),
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "file": self.file,
            "inputs": [t.to_json() for t in self.inputs],
            "outputs": [t.to_json() for t in self.outputs],
        }

    def output(self, name: str) -> TensorSpec:
        for t in self.outputs:
            if t.name == name:
                return t
        raise ExportError(f"graph {self.name!r} has no output {name!r}")


@dataclass(frozen=True)
class DecodingSpec:
    """What the sampling loop needs to know about the decoder."""

    vocab_size: int  # V: logits width
    bos_token: int  # step token fed at t = 0
    num_layers: int  # L of the KV cache (L, B, H, S, dh)
    num_heads: int  # H
    head_dim: int  # dh
    num_modeled: int  # A
    future_tokens: int  # T


@dataclass(frozen=True)
class ExportSpec:
    """The parsed export.json."""

    backend: str  # "onnx" | "pt2"
    motionlm_version: str
    graphs: dict[str, GraphSpec]
    decoding: DecodingSpec
    model_config: dict[str, Any]
    tokenizer_config: dict[str, Any]
    tokenizer_tensors: dict[str, str]  # name -> .npy file relative to the export dir
    feature_config: FeatureConfig
    files: dict[str, str]  # relative path -> sha256 hex
    raw: dict[str, Any] = field(repr=False, compare=False)
    quantization: str | None = None  # None (float32 graphs) or "int8" (see motionlm.export)
    # What was quantised (export.json "quantization_details"; None: float, or an int8 export
    # written before the key existed): op_types, per graph quantized_nodes / float_nodes.
    quantization_details: dict[str, Any] | None = field(default=None, repr=False)
    created_with: dict[str, Any] = field(default_factory=dict, repr=False)


def parse_spec(data: Mapping[str, Any], where: str = SPEC_FILE) -> ExportSpec:
    """Validate the export.json mapping; raises ExportError naming the key."""
    if not isinstance(data, Mapping):
        raise ExportError(f"{where}: expected a JSON object")
    if data.get("format") != EXPORT_FORMAT:
        raise ExportError(
            f"{where}: key 'format' is {data.get('format')!r}, expected {EXPORT_FORMAT!r}"
        )
    version = data.get("format_version")
    if version != FORMAT_VERSION:
        raise ExportError(
            f"{where}: format_version {version!r} is not supported by this runtime "
            f"(motionlm {__version__} reads format_version {FORMAT_VERSION}); re-export the "
            "checkpoint with this version of motionlm"
        )
    for key in ("backend", "graphs", "decoding", "feature_config", "files", "tokenizer"):
        if key not in data:
            raise ExportError(f"{where}: missing key {key!r}")
    graphs = data["graphs"]
    if not isinstance(graphs, Mapping):
        raise ExportError(f"{where}: key 'graphs' must be an object")
    missing = [g for g in GRAPH_NAMES if g not in graphs]
    if missing:
        raise ExportError(f"{where}: graphs is missing {missing}")
    try:
        decoding = DecodingSpec(**{k: int(v) for k, v in data["decoding"].items()})
    except (TypeError, ValueError) as e:
        raise ExportError(f"{where}: key 'decoding' is malformed: {e}") from None
    try:
        fcfg = FeatureConfig(**data["feature_config"])
    except (TypeError, ValueError) as e:
        raise ExportError(f"{where}: key 'feature_config' is malformed: {e}") from None
    files = data["files"]
    if not isinstance(files, Mapping):
        raise ExportError(f"{where}: key 'files' must be an object of path -> sha256")
    tok = data["tokenizer"]
    quant = data.get("quantization")
    if quant not in (None, *QUANTIZATIONS):
        raise ExportError(
            f"{where}: key 'quantization' is {quant!r}, expected null or one of {QUANTIZATIONS}"
        )
    if quant is not None and data["backend"] != "onnx":
        raise ExportError(f"{where}: quantization {quant!r} needs backend 'onnx'")
    details = data.get("quantization_details")
    if details is not None and not isinstance(details, Mapping):
        raise ExportError(f"{where}: key 'quantization_details' must be an object")
    if details is not None and quant is None:
        raise ExportError(f"{where}: 'quantization_details' without a 'quantization'")
    created = data.get("created_with", {})
    if not isinstance(created, Mapping):
        raise ExportError(f"{where}: key 'created_with' must be an object")
    return ExportSpec(
        backend=str(data["backend"]),
        motionlm_version=str(data.get("motionlm_version", "?")),
        graphs={g: GraphSpec.from_json(g, graphs[g], where) for g in GRAPH_NAMES},
        decoding=decoding,
        model_config=dict(data.get("model_config", {})),
        tokenizer_config=dict(tok.get("config", {})),
        tokenizer_tensors=dict(tok.get("tensors", {})),
        feature_config=fcfg,
        files={str(k): str(v["sha256"] if isinstance(v, Mapping) else v) for k, v in files.items()},
        raw=dict(data),
        quantization=quant,
        quantization_details=None if details is None else dict(details),
        created_with=dict(created),
    )


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_spec(export_dir: str | Path, verify: bool = True) -> ExportSpec:
    """Read and check DIR/export.json (and, with verify, every listed file's sha256). Logs
    one warning line when the export was made with other versions of the packages that run
    it (RUNTIME_PACKAGES: onnxruntime, onnx, numpy for ONNX) than the installed ones."""
    d = Path(export_dir)
    if not d.is_dir():
        raise ExportError(f"{d} is not a directory (expected a motionlm export directory)")
    p = d / SPEC_FILE
    if p.exists() and not p.is_file():
        raise ExportError(f"{p} is not a regular file (expected the export's JSON spec)")
    if not p.is_file():
        raise ExportError(
            f"{d} is not a motionlm export: no {SPEC_FILE} (create one with `motionlm export "
            "--model CKPT --format onnx --out DIR`)"
        )
    try:
        data = json.loads(p.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise ExportError(f"{p} is not valid JSON: not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise ExportError(f"{p} is not valid JSON: {e}") from None
    except OSError as e:
        raise ExportError(f"{p} cannot be read: {e.strerror or e}") from None
    spec = parse_spec(data, str(p))
    needed = {g.file for g in spec.graphs.values()} | set(spec.tokenizer_tensors.values())
    unlisted = sorted(needed - set(spec.files))
    if unlisted:
        raise ExportError(f"{p}: files {unlisted} are used but not listed under 'files'")
    for rel, digest in spec.files.items():
        f = d / rel
        if f.exists() and not f.is_file():
            raise ExportError(f"{f} is not a regular file ({p} lists it as a file)")
        if not f.is_file():
            raise ExportError(f"{p}: listed file {rel!r} is missing from {d}")
        try:
            got = sha256_file(f) if verify else digest
        except OSError as e:
            raise ExportError(f"{f} cannot be read: {e.strerror or e}") from None
        if got != digest:
            raise ExportError(
                f"{f}: sha256 does not match {SPEC_FILE} (the file was changed or truncated "
                "after export)"
            )
    log_version_mismatches(spec, str(d))
    return spec
