"""Run an exported motionlm model with numpy + onnxruntime only (no torch, no highway-env).

An export directory (written by `motionlm export`, see `motionlm.export`) holds two graphs —
the scene encoder and ONE decoder step with an explicit KV cache — the tokenizer's vocabulary
tensors as .npy files, and `export.json`, which states every graph's inputs and outputs (names,
dtypes, symbolic shapes), the model / tokenizer / feature configs and the sha256 of every file.
This module loads it, checks it, and runs the autoregressive sampling loop in numpy::

    from motionlm.features import make_window, stack_windows
    from motionlm.inference import load_exported

    model = load_exported("runs/export")           # checks export.json, versions, sha256
    batch = stack_windows([make_window(scene, t0, centre, model.feature_config)])
    pred = model.predict(batch, num_rollouts=16, seed=0, top_p=0.95)
    pred.tokens.shape, pred.xy.shape               # (B, R, A, T), (B, R, A, T, 2), window frame
    modes = model.joint_futures(scene, t0, centre, num_rollouts=32, num_modes=6, seed=0)
    modes.xy.shape, modes.prob                     # (K, A, T, 2) world frame, (K,) sums to 1

    greedy = model.predict(batch, num_rollouts=1, greedy=True)  # deterministic, = eager argmax

One step by hand: `scene = model.encode(batch)`, then `out = model.decode_step(prev_tokens, t,
scene, k_cache, v_cache)` with one (B, H, S, dh) cache array per decoder layer (empty, S = 0,
at t = 0); `out.logits` (B, A, V), and `out.k` / `out.v` are the caches grown by A positions.

Closed loop: `plan_fn_for(model, ...)` gives the `plan_fn(batch) -> (xy (R, A, T, 2), tokens
(R, A, T))` that `motionlm.eval.policy` calls at every replan.

Tokenizer decode (tokens -> waypoints) is implemented here in numpy (`VerletDecoder`,
`KDisksDecoder`) rather than exported as a third graph. The tokenizer's torch `decode` validates
its inputs with data-dependent checks (finite values, token range) that torch.export cannot
trace, and its arithmetic is tiny (an index walk on a grid, or a rotation walk over a (V, 3)
table, T steps over the whole batch at once), so numpy is both simpler and faster than an ONNX
call. It mirrors the torch arithmetic in float32 and reads the exported vocabulary tensors;
`motionlm export` refuses to write an export whose numpy decode differs from `tokenizer.decode`
(tests/test_export.py checks both kinds).

Sampling (temperature, top-k, nucleus top-p) runs in numpy with an explicit
`np.random.Generator`: the same seed gives the same tokens; the random stream differs from
torch's, so only greedy decoding is token-identical to the eager model.

Only numpy, onnxruntime and the numpy-only core (`motionlm.scene`, `motionlm.features`,
`motionlm.aggregate`) are imported here; `tests/test_inference_env.py` checks that in a fresh
environment without torch.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from motionlm import __version__
from motionlm.features import FeatureConfig, from_frame, make_window, stack_windows
from motionlm.scene import Scene

if TYPE_CHECKING:
    from motionlm.aggregate import Modes

log = logging.getLogger(__name__)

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
# Packages whose versions export.json "created_with" records (None: not installed), and the
# ones a runtime compares with its own when it reads an export, per backend.
RECORDED_PACKAGES: tuple[str, ...] = ("onnx", "onnxscript", "onnxruntime", "numpy")
RUNTIME_PACKAGES: dict[str, tuple[str, ...]] = {
    "onnx": ("onnxruntime", "onnx", "numpy"),
    "pt2": ("torch", "numpy"),
}
# Distributions that provide an importable package (onnxruntime has per-accelerator builds).
_DISTRIBUTIONS: dict[str, tuple[str, ...]] = {
    "onnxruntime": (
        "onnxruntime",
        "onnxruntime-gpu",
        "onnxruntime-directml",
        "onnxruntime-openvino",
    ),
}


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


def package_version(name: str) -> str | None:
    """The installed version of package `name` (importlib.metadata; None if absent)."""
    from importlib.metadata import PackageNotFoundError, version

    for dist in _DISTRIBUTIONS.get(name, (name,)):
        try:
            return version(dist)
        except PackageNotFoundError:
            continue
    return None


def package_versions(names: Sequence[str] = RECORDED_PACKAGES) -> dict[str, str | None]:
    """{package: installed version or None}: what export.json "created_with" records."""
    return {n: package_version(n) for n in names}


def version_mismatches(spec: ExportSpec) -> dict[str, tuple[str, str]]:
    """{package: (version the export was made with, installed version)} for the packages
    of RUNTIME_PACKAGES[spec.backend] that differ. A package the export did not record (made
    before the key existed) or that is absent on either side is not compared."""
    out = {}
    for name in RUNTIME_PACKAGES.get(spec.backend, ()):
        made, here = spec.created_with.get(name), package_version(name)
        if made is not None and here is not None and str(made) != here:
            out[name] = (str(made), here)
    return out


def _log_version_mismatches(spec: ExportSpec, where: str) -> None:
    unrecorded = [n for n in RUNTIME_PACKAGES.get(spec.backend, ()) if n not in spec.created_with]
    if unrecorded:
        log.debug("%s records no %s versions (an older export)", where, ", ".join(unrecorded))
    diff = version_mismatches(spec)
    if diff:
        made = ", ".join(f"{n} {a}" for n, (a, _) in diff.items())
        here = ", ".join(f"{n} {b}" for n, (_, b) in diff.items())
        log.warning(
            "%s was made with %s; installed: %s (its parity checks ran with the former)",
            where,
            made,
            here,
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
    _log_version_mismatches(spec, str(d))
    return spec


# --------------------------------------------------------------------------------------------
# Input checking against the spec (before any backend sees the arrays)


def check_feeds(
    graph: GraphSpec, feeds: Mapping[str, Any], dims: dict[str, int] | None = None
) -> dict[str, np.ndarray]:
    """Arrays for `graph`'s inputs, cast to the spec dtype; symbolic dims must agree.

    Floats of another width are cast to float32 and integers to int64; a value of the wrong
    kind (a float mask, a bool feature), a wrong rank or a wrong fixed / inconsistent symbolic
    dim raises InputSpecError naming the graph, the input and the axis. `dims` collects the
    symbol bindings (pass a dict to see them).
    """
    dims = {} if dims is None else dims
    out: dict[str, np.ndarray] = {}
    for spec in graph.inputs:
        where = f"graph {graph.name!r} input {spec.name!r}"
        if spec.name not in feeds:
            raise InputSpecError(f"{where} is missing (have {sorted(feeds)})")
        arr = np.asarray(feeds[spec.name])
        want = DTYPES[spec.dtype]
        kind_ok = {
            "f": arr.dtype.kind == "f",
            "i": arr.dtype.kind in "iu",
            "b": arr.dtype.kind == "b",
        }[want.kind]
        if not kind_ok:
            raise InputSpecError(f"{where} has dtype {arr.dtype}, expected {spec.dtype}")
        if arr.ndim != len(spec.shape):
            raise InputSpecError(
                f"{where} has shape {arr.shape}, expected rank {len(spec.shape)} "
                f"({', '.join(map(str, spec.shape))})"
            )
        for axis, (n, sym) in enumerate(zip(arr.shape, spec.shape)):
            if isinstance(sym, int):
                if n != sym:
                    raise InputSpecError(
                        f"{where} has shape {arr.shape}: axis {axis} must be {sym}, got {n}"
                    )
            elif dims.setdefault(sym, n) != n:
                raise InputSpecError(
                    f"{where} has shape {arr.shape}: axis {axis} ({sym}) is {n} but {sym} "
                    f"is {dims[sym]} in the other inputs"
                )
        out[spec.name] = np.asarray(arr, dtype=want, order="C")  # keeps 0-d arrays 0-d
    return out


# --------------------------------------------------------------------------------------------
# Sampling from logits (numpy)


# Tokens per block of the blocked inverse-CDF search when V has no divisor near sqrt(V).
_SEARCH_BLOCK = 32


@functools.lru_cache(maxsize=64)
def _search_block(V: int) -> int:
    """Block size of the blocked search for V tokens: a divisor of V in 8..64 nearest sqrt(V)
    (no padding copy per call; 589 = 19 x 31), else _SEARCH_BLOCK with padding."""
    divisors = [b for b in range(8, 65) if V % b == 0 and V // b > 1]
    if not divisors:
        return _SEARCH_BLOCK
    return min(divisors, key=lambda b: abs(b * b - V))


@functools.lru_cache(maxsize=16)
def _ones(n: int, dtype: Any) -> np.ndarray:
    """A read-only vector of n ones (row sums as matrix-vector products)."""
    v = np.ones(n, dtype)
    v.flags.writeable = False
    return v


def _first_above(
    w: np.ndarray, target: np.ndarray, inclusive: bool = False, relative: bool = False
) -> np.ndarray:
    """(N, V) non-negative weights, (N, 1) targets -> (N, 1) int64: the first index i with
    sum(w[:, :i+1]) > target (>= target with `inclusive`), clamped to V - 1. `relative`:
    the targets are fractions of each row's total (no separate pass to sum the row).

    A blocked search instead of a full cumsum (numpy's cumsum is a slow scalar loop): sum
    blocks of ~sqrt(V), cumsum the block sums, then cumsum only inside the block that holds
    the crossing. Same result as the full cumsum up to float32 summation order.
    """
    N, V = w.shape
    bs = _search_block(V)
    nb = -(-V // bs)
    if nb * bs != V:
        w = np.concatenate([w, np.zeros((N, nb * bs - V), w.dtype)], axis=1)
    wb = w.reshape(N, nb, bs)
    bsum = wb @ _ones(bs, w.dtype)  # (N, nb); a matrix-vector product: 5x faster than .sum
    bcum = np.cumsum(bsum, axis=-1)
    if relative:
        target = target * bcum[:, -1:]
    below = np.less if inclusive else np.less_equal  # "not yet crossed"
    blk = np.minimum(below(bcum, target).sum(axis=-1), nb - 1)  # (N,)
    rows = np.arange(N)  # plain fancy indexing: take_along_axis costs 3x more at this size
    inner = np.cumsum(wb[rows, blk], axis=-1)  # (N, bs)
    inner += (bcum[rows, blk] - bsum[rows, blk])[:, None]  # + mass of the earlier blocks
    j = below(inner, target).sum(axis=-1)
    return np.minimum(blk * bs + np.minimum(j, bs - 1), V - 1).astype(np.int64)[:, None]


def _check_sampling(temperature: float, top_k: int, top_p: float) -> None:
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0 for sampling, got {temperature}")
    if not 0.0 < top_p <= 1.0:
        raise ValueError(f"top_p must be in (0, 1], got {top_p}")
    if top_k < 0:
        raise ValueError(f"top_k must be >= 0, got {top_k}")


def _weights(logits: np.ndarray, temperature: float, top_k: int) -> np.ndarray:
    """(N, V) logits -> (N, V) float32 unnormalised weights exp(z - max) after temperature
    and top-k (max weight 1; tokens outside the top k weigh 0)."""
    z = np.array(logits, np.float32)  # (N, V), a copy: worked on in place below
    if temperature != 1.0:
        z /= np.float32(temperature)
    V = z.shape[-1]
    if 0 < top_k < V:
        kth = np.partition(z, V - top_k, axis=-1)[:, V - top_k : V - top_k + 1]  # (N, 1)
        z[z < kth] = -np.inf
    z -= z.max(axis=-1, keepdims=True)
    return np.exp(z, out=z)


def _nucleus_weights(
    logits: np.ndarray, temperature: float, top_k: int, top_p: float
) -> np.ndarray:
    """(N, V) logits -> (N, V) float32 *unnormalised* weights after temperature, top-k, top-p.

    One exp and one ascending sort per call, no row divided: the dropped tokens are the
    least likely ones whose inclusive mass stays below (1 - top_p) * row total, so the cut
    (the least likely kept weight) is the first sorted weight at which that mass is reached.
    The same set as "the smallest most-likely-first prefix with mass > top_p", up to float32
    summation order, without reversing the sorted array.
    """
    _check_sampling(temperature, top_k, top_p)
    w = _weights(logits, temperature, top_k)
    return _top_p_filter(w, top_p) if top_p < 1.0 else w


def _top_p_filter(w: np.ndarray, top_p: float) -> np.ndarray:
    """Zero, in place, the weights outside each row's top-p nucleus (see _nucleus_weights)."""
    wa = np.sort(w, axis=-1)  # (N, V) ascending
    drop = np.full((len(wa), 1), 1.0 - top_p, np.float32)  # of each row's total
    first = _first_above(wa, drop, inclusive=True, relative=True)  # first kept position
    cut = wa[np.arange(len(wa)), first[:, 0]][:, None]  # least likely kept weight (N, 1)
    w *= w >= cut  # float32; 5x faster than np.where on a random mask
    return w


# top_p at or above this: sample the nucleus by rejection (no sort); below, filter by a sort.
# Each round accepts a row with probability >= top_p.
_REJECTION_MIN_TOP_P = 0.8
_REJECTION_ROUNDS = 32


def _draw_nucleus(w: np.ndarray, top_p: float, rng: np.random.Generator) -> np.ndarray:
    """(N, V) weights (temperature and top-k applied) -> (N,) int64 tokens of the top-p nucleus,
    without sorting: propose a token from all of w (inverse CDF), keep it iff it is in the
    nucleus, else propose again for that row. Token i is in the nucleus iff the mass of the
    tokens no heavier than it, sum(w[w <= w_i]), reaches (1 - top_p) * total: the same set
    (ties included) as `_nucleus_weights`, whose cut is the first ascending weight where that
    mass is reached. Accepted proposals are distributed as w restricted to the nucleus,
    exactly the filtered distribution; each round costs a search and one masked sum instead
    of a sort (~40 % of the sampler at 64 x 589). Rows still rejected after
    _REJECTION_ROUNDS rounds (probability <= (1 - top_p) ** 32) fall back to the sort."""
    N = w.shape[0]
    drop = np.float32(1.0 - top_p) * (w @ _ones(w.shape[1], w.dtype))  # (N,)
    tok = np.empty(N, np.int64)
    todo = np.arange(N)
    for _ in range(_REJECTION_ROUNDS):
        ww = w if len(todo) == N else w[todo]
        cand = _first_above(ww, rng.random((len(todo), 1), dtype=np.float32), relative=True)
        wc = ww[np.arange(len(todo)), cand[:, 0]][:, None]  # (n, 1) proposed weight
        # mass no heavier than the proposal; a row-wise dot with a float mask is 2x faster
        # than multiplying by the bool mask and summing
        ok = np.einsum("ij,ij->i", ww, (ww <= wc).astype(np.float32)) >= drop[todo]
        tok[todo[ok]] = cand[ok, 0]
        todo = todo[~ok]
        if not len(todo):
            return tok
    wr = _top_p_filter(w[todo], top_p)  # the sort-based filter for what is left
    tok[todo] = _draw(wr, rng.random((len(todo), 1), dtype=np.float32))
    return tok


def filter_logits(
    logits: np.ndarray, temperature: float = 1.0, top_k: int = 0, top_p: float = 1.0
) -> np.ndarray:
    """(N, V) logits -> (N, V) float32 probabilities after temperature, top-k and top-p.

    top_k keeps the k largest logits (0 = all); top_p keeps the smallest set of most likely
    tokens whose mass reaches top_p (the most likely token is always kept; tokens tied with
    the least likely kept one are kept too). A sort of the probabilities finds each row's cut;
    there is no argsort / scatter back.
    """
    w = _nucleus_weights(logits, temperature, top_k, top_p)
    return w / w.sum(axis=-1, keepdims=True)


def _draw(w: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(N, V) unnormalised weights, (N, 1) uniforms in [0, 1) -> (N,) int64: one inverse-CDF
    draw per row, the first token whose cumulative weight exceeds u * row total: never a
    zero-weight token (its cumulative step is flat)."""
    return _first_above(w, u, relative=True)[:, 0]


def sample_tokens(
    logits: np.ndarray,
    rng: np.random.Generator,
    temperature: float = 1.0,
    top_k: int = 0,
    top_p: float = 1.0,
    greedy: bool = False,
    repeats: int = 1,
) -> np.ndarray:
    """(..., V) logits -> (...) int64 tokens; greedy (or temperature 0) takes the argmax.

    `repeats` = R > 1 draws R tokens per row from one filtering of it: logits (B, ..., V) ->
    tokens (B * R, ...), row b's draws at b*R .. b*R+R-1 (the first step of R rollouts, whose
    logits are all the same): the same tokens as sampling np.repeat(logits, R, axis=0).

    Inverse-CDF sampling on unnormalised weights (one uniform per row and try); top_p >= 0.8
    by rejection from the whole softmax (`_draw_nucleus`, no sort), smaller top_p from the
    sorted filter. The sampler is ~1/5 of an onnxruntime replan, so it avoids every pass over
    the (N, V) array it can (N = 64 rows, V = 589).
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    logits = np.asarray(logits)
    if repeats > 1 and logits.ndim < 2:
        raise ValueError(f"repeats > 1 needs logits (B, ..., V), got shape {logits.shape}")
    V = logits.shape[-1]
    flat = logits.reshape(-1, V)  # (N, V)
    shape = logits.shape[:-1] if repeats == 1 else (logits.shape[0] * repeats, *logits.shape[1:-1])
    if greedy or temperature == 0:
        tok = flat.argmax(axis=-1).astype(np.int64)  # (N,)
        if repeats > 1:
            tok = np.repeat(tok.reshape(logits.shape[0], -1), repeats, axis=0)
        return tok.reshape(shape)
    _check_sampling(temperature, top_k, top_p)
    rejection = _REJECTION_MIN_TOP_P <= top_p < 1.0
    # Filtered once per row; with repeats, the weights are repeated (not the work).
    w = _weights(flat, temperature, top_k)
    if top_p < 1.0 and not rejection:
        w = _top_p_filter(w, top_p)
    if repeats > 1:
        w = np.repeat(w.reshape(logits.shape[0], -1, V), repeats, axis=0).reshape(-1, V)
    if rejection:
        return _draw_nucleus(w, top_p, rng).reshape(shape)
    return _draw(w, rng.random((w.shape[0], 1), dtype=np.float32)).reshape(shape)


def as_generator(seed: int | np.random.Generator | None) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)


# --------------------------------------------------------------------------------------------
# Tokenizer decode in numpy (mirrors motionlm.tokenizer's float32 arithmetic)


def _wrap32(a: np.ndarray) -> np.ndarray:
    """Wrap float32 angles to (-pi, pi] exactly as the torch tokenizer does."""
    w = np.remainder(a + np.float32(np.pi), np.float32(2 * np.pi)) - np.float32(np.pi)
    return np.where(w <= -np.float32(np.pi), w + np.float32(2 * np.pi), w)


def _rotate(v: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def _rotate_back(v: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)


@dataclass(frozen=True)
class VerletDecoder:
    """Verlet-wrapped delta tokens -> waypoints (see motionlm.tokenizer.verlet).

    A token (cx + hx) * bins_y + (cy + hy) moves the delta index by (cx, cy) on the grid
    `centres` (bins_x = verlet_bins along x, bins_y = verlet_bins_lateral or verlet_bins along
    y, h = (bins - 1) / 2); the position walks by the delta in the agent's t0 frame; the heading
    is the step's direction, held for steps shorter than heading_min_step.

    The initial delta index rounds (start.xy - start.prev_xy) to the grid; on an exact half-bin
    tie (a grid without a zero bin, like the "motionlm" preset, and exactly zero lateral motion)
    torch and numpy may round to adjacent bins because their sin / cos differ in the last bit.
    The default grid has a zero bin, so this never happens there.
    """

    centres: np.ndarray  # (delta_bins,) float32 grid of per-axis deltas (agent t0 frame)
    delta_min: float
    bin_width: float
    bins_x: int  # change bins along x (verlet_bins)
    bins_y: int  # change bins along y (verlet_bins_lateral, default verlet_bins)
    heading_min_step: float

    @staticmethod
    def from_config(cfg: Mapping[str, Any], tensors: Mapping[str, np.ndarray]) -> VerletDecoder:
        try:
            lo, hi, n = float(cfg["delta_min"]), float(cfg["delta_max"]), int(cfg["delta_bins"])
            bx, hmin = int(cfg["verlet_bins"]), float(cfg["heading_min_step"])
            by = int(cfg.get("verlet_bins_lateral") or bx)
        except KeyError as e:
            raise ExportError(f"tokenizer config (verlet) has no key {e}") from None
        if "delta_centres" not in tensors:
            raise ExportError("tokenizer tensors (verlet) have no 'delta_centres'")
        centres = np.asarray(tensors["delta_centres"], np.float32)
        if centres.shape != (n,):
            raise ExportError(
                f"tokenizer tensor 'delta_centres' has shape {centres.shape}, config says ({n},)"
            )
        return VerletDecoder(centres, lo, (hi - lo) / (n - 1), bx, by, hmin)

    @property
    def vocab_size(self) -> int:
        return self.bins_x * self.bins_y

    def decode(
        self,
        tokens: np.ndarray,
        start_xy: np.ndarray,
        start_heading: np.ndarray,
        prev_xy: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """tokens (..., T) -> xy (..., T, 2), heading (..., T); start state (..., 2) / (...)."""
        xy0 = start_xy.astype(np.float32)
        h0 = start_heading.astype(np.float32)
        c, s = np.cos(h0), np.sin(h0)
        n, hx, hy = len(self.centres), (self.bins_x - 1) // 2, (self.bins_y - 1) // 2
        d0 = _rotate_back(xy0 - prev_xy.astype(np.float32), c, s)  # (..., 2) agent t0 frame
        idx = np.clip(np.round((d0.astype(np.float64) - self.delta_min) / self.bin_width), 0, n - 1)
        idx = idx.astype(np.int64)
        change = np.stack([tokens // self.bins_y - hx, tokens % self.bins_y - hy], -1)
        yaw0 = np.arctan2(s, c)
        T = tokens.shape[-1]
        # The walk of the delta index is clamped to the grid at every step. When the unclamped
        # walk never leaves the grid (almost always) it is the clamped one; otherwise the
        # clamps are applied step by step (integers, T tiny steps). The rest is vectorised
        # over T with the loop's float32 arithmetic (cumsum adds in order).
        walk = idx[..., None, :] + np.cumsum(change, axis=-2)  # (..., T, 2)
        if walk.size and (walk.min() < 0 or walk.max() > n - 1):
            for k in range(T):
                idx = np.clip(idx + change[..., k, :], 0, n - 1)
                walk[..., k, :] = idx
        delta = self.centres[walk]  # (..., T, 2)
        local = np.cumsum(delta, axis=-2, dtype=np.float32)
        moving = np.sqrt((delta * delta).sum(-1)) >= np.float32(self.heading_min_step)
        # Heading of the last moving step so far (0 before the first): a forward fill.
        last = np.maximum.accumulate(np.where(moving, np.arange(T), -1), axis=-1)  # (..., T)
        ang = np.arctan2(delta[..., 1], delta[..., 0])  # (..., T)
        lh = np.where(last >= 0, np.take_along_axis(ang, np.maximum(last, 0), -1), 0)
        lh = lh.astype(np.float32)
        xy = xy0[..., None, :] + _rotate(local, c[..., None], s[..., None])
        heading = _wrap32(yaw0[..., None] + lh)
        return xy, heading


@dataclass(frozen=True)
class KDisksDecoder:
    """k-disks tokens -> waypoints: each token is (dx, dy, dheading) in the current frame."""

    vocab: np.ndarray  # (V, 3) float32

    @staticmethod
    def from_config(cfg: Mapping[str, Any], tensors: Mapping[str, np.ndarray]) -> KDisksDecoder:
        if "vocab" not in tensors:
            raise ExportError("tokenizer tensors (kdisks) have no 'vocab'")
        vocab = np.ascontiguousarray(tensors["vocab"], np.float32)
        if vocab.ndim != 2 or vocab.shape[1] != 3:
            raise ExportError(f"tokenizer tensor 'vocab' must be (V, 3), got {vocab.shape}")
        want = cfg.get("vocab_sha256")
        if want is not None and hashlib.sha256(vocab.tobytes()).hexdigest() != want:
            raise ExportError("tokenizer tensor 'vocab' does not match the config's vocab_sha256")
        return KDisksDecoder(vocab)

    @property
    def vocab_size(self) -> int:
        return int(self.vocab.shape[0])

    def decode(
        self,
        tokens: np.ndarray,
        start_xy: np.ndarray,
        start_heading: np.ndarray,
        prev_xy: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """tokens (..., T) -> xy (..., T, 2), heading (..., T); prev_xy is not needed."""
        xy0 = start_xy.astype(np.float32)
        h0 = start_heading.astype(np.float32)
        c, s = np.cos(h0), np.sin(h0)
        yaw0 = np.arctan2(s, c)
        a = self.vocab[tokens]  # (..., T, 3)
        local = np.zeros_like(xy0)
        lh = np.zeros_like(h0)
        xy = np.empty((*tokens.shape, 2), np.float32)
        heading = np.empty(tokens.shape, np.float32)
        for k in range(tokens.shape[-1]):
            local = local + _rotate(a[..., k, :2], np.cos(lh), np.sin(lh))
            lh = lh + a[..., k, 2]
            xy[..., k, :] = xy0 + _rotate(local, c, s)
            heading[..., k] = _wrap32(yaw0 + lh)
        return xy, heading


TOKEN_DECODERS: dict[str, Any] = {"verlet": VerletDecoder, "kdisks": KDisksDecoder}


def make_token_decoder(
    cfg: Mapping[str, Any], tensors: Mapping[str, np.ndarray]
) -> VerletDecoder | KDisksDecoder:
    """The numpy decoder for a tokenizer `to_dict()` config and its tensors (numpy arrays)."""
    kind = cfg.get("kind")
    if kind not in TOKEN_DECODERS:
        raise ExportError(
            f"tokenizer config key 'kind': {kind!r} has no numpy decoder (known: "
            f"{sorted(TOKEN_DECODERS)})"
        )
    dec = TOKEN_DECODERS[kind].from_config(cfg, tensors)
    if "vocab_size" in cfg and int(cfg["vocab_size"]) != dec.vocab_size:
        raise ExportError(
            f"tokenizer config says vocab_size={cfg['vocab_size']}, its tensors give "
            f"{dec.vocab_size}"
        )
    return dec


# --------------------------------------------------------------------------------------------
# Backends: a graph is a callable from input arrays to output arrays

GraphFn = Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]]


def onnx_session_options(threads: int = 1) -> Any:
    """Session options for small-batch CPU inference: sequential, `threads` intra-op threads.

    The graphs are many small ops (one step is ~230 nodes on a few hundred rows), so one
    thread is the fastest setting on a 2-core machine (bench_export: 67 ms per replan at 1
    thread vs 273 ms at 2 spinning threads on the shared dev box). With threads > 1 the pool
    threads do not spin between ops (110 ms instead of 273 ms there): spinning threads steal
    the cores from the simulator and the other processes.
    """
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    if threads != 1:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return so


def onnx_graph_fn(path: Path, spec: GraphSpec, threads: int = 1) -> GraphFn:
    """An onnxruntime session wrapped as a GraphFn (CPU provider)."""
    try:
        import onnxruntime as ort
    except ImportError:  # pragma: no cover - depends on the environment
        raise ExportError(
            "running an ONNX export needs onnxruntime: pip install onnxruntime "
            "(or motionlm[export])"
        ) from None
    sess = ort.InferenceSession(
        str(path), sess_options=onnx_session_options(threads), providers=["CPUExecutionProvider"]
    )
    have = {i.name for i in sess.get_inputs()}
    want = {t.name for t in spec.inputs}
    if have != want:
        raise ExportError(
            f"{path}: graph inputs {sorted(have)} do not match export.json {sorted(want)}"
        )
    names = [t.name for t in spec.outputs]

    def run(feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return dict(zip(names, sess.run(names, feeds)))

    return run


# --------------------------------------------------------------------------------------------
# The model


@dataclass(frozen=True)
class StepOutput:
    """One decoder step's results."""

    logits: np.ndarray  # (B, A, V) float32
    k: tuple[np.ndarray, ...]  # per layer (B, H, S + A, dh): the grown self-attention cache
    v: tuple[np.ndarray, ...]


@dataclass(frozen=True)
class Prediction:
    """Sampled futures in the window frame; unpacks as (tokens, xy, heading)."""

    tokens: np.ndarray  # (B, R, A, T) int64
    xy: np.ndarray  # (B, R, A, T, 2) float32
    heading: np.ndarray  # (B, R, A, T) float32

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter((self.tokens, self.xy, self.heading))


class ExportedModel:
    """An exported motionlm model: encoder + decoder step + tokenizer decode behind GraphFns.

    Build it with `load_exported(dir)` (onnxruntime) or `motionlm.export.load_pt2(dir)`
    (torch.export programs, same loop).
    """

    def __init__(
        self,
        spec: ExportSpec,
        graphs: Mapping[str, GraphFn],
        token_decoder: VerletDecoder | KDisksDecoder,
        path: Path | None = None,
    ):
        self.spec = spec
        self.path = path
        self._graphs = dict(graphs)
        self.token_decoder = token_decoder
        if token_decoder.vocab_size != spec.decoding.vocab_size:
            raise ExportError(
                f"tokenizer has {token_decoder.vocab_size} tokens but the decoder's "
                f"vocab_size is {spec.decoding.vocab_size}"
            )
        enc, dec = spec.graphs["encoder"], spec.graphs["decoder_step"]
        enc_out = {t.name for t in enc.outputs}
        n = spec.decoding.num_layers
        self._k_in, self._v_in = cache_names(n)[:n], cache_names(n)[n:]
        self._k_out, self._v_out = new_cache_names(n)[:n], new_cache_names(n)[n:]
        dec_in = [t.name for t in dec.inputs]
        for names, where, have in (
            (cache_names(n), "inputs", dec_in),
            (new_cache_names(n), "outputs", [t.name for t in dec.outputs]),
        ):
            missing = [m for m in names if m not in have]
            if missing:
                raise ExportError(
                    f"decoder_step {where} lack {missing} (decoding.num_layers = {n}); "
                    "re-export the model with this version of motionlm"
                )
        # Decoder-step inputs the runtime makes itself; every other one is an encoder output.
        made_here = {"step_tokens", "step", *cache_names(n)}
        self._scene_inputs = [m for m in dec_in if m not in made_here]
        lacking = sorted(set(self._scene_inputs) - enc_out)
        if lacking:
            raise ExportError(f"decoder_step inputs {lacking} are not encoder outputs")
        # Batch axis of each scene tensor: the step takes them per scene (format_version 3).
        self._batch_axis = {}
        for name in self._scene_inputs:
            shape = enc.output(name).shape
            if "B" not in shape:
                raise ExportError(f"encoder output {name!r} has no batch axis 'B': {shape}")
            self._batch_axis[name] = shape.index("B")
        if dec.inputs[dec_in.index("step_tokens")].shape[:2] != ("B", "R"):
            raise ExportError(
                "decoder_step input 'step_tokens' is not (B, R, A) (rollouts per scene); "
                "re-export the model with this version of motionlm"
            )

    # ---- properties

    @property
    def feature_config(self) -> FeatureConfig:
        return self.spec.feature_config

    @property
    def decoding(self) -> DecodingSpec:
        return self.spec.decoding

    def __repr__(self) -> str:
        d = self.decoding
        return (
            f"ExportedModel(backend={self.spec.backend!r}, V={d.vocab_size}, A={d.num_modeled}, "
            f"T={d.future_tokens}, layers={d.num_layers}, "
            + (f"quantization={self.spec.quantization!r}, " if self.spec.quantization else "")
            + f"path={str(self.path)!r})"
        )

    # ---- graph calls (checked against the spec)

    def run_graph(self, name: str, feeds: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """Run one graph after checking its inputs against export.json."""
        g = self.spec.graphs[name]
        return self._graphs[name](check_feeds(g, feeds))

    def encode(self, batch: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """stack_windows dict -> encoder outputs (memory, memory_valid, agent_emb, ...)."""
        return self.run_graph("encoder", batch)

    def decode_step(
        self,
        step_tokens: np.ndarray,
        step: int,
        scene: Mapping[str, np.ndarray],
        k_cache: Sequence[np.ndarray],
        v_cache: Sequence[np.ndarray],
        check: bool = True,
    ) -> StepOutput:
        """One decoder step for B scenes x R rollouts (BR rows, scene-major: scene b's
        rollouts are rows b*R .. b*R+R-1).

        step_tokens (BR, A); `scene`: encoder outputs (per scene, B); k_cache / v_cache: one
        (BR, H, S, dh) array per layer (a stacked (layers, BR, H, S, dh) array works too: its
        rows are per-layer views). -> StepOutput: logits (BR, A, V), k / v grown to
        (BR, H, S + A, dh) per layer. The graph takes (B, R, ...) views of the inputs and
        returns rows.

        `check=False` skips the export.json input check: only for feeds this runtime made
        itself from checked ones (the sampling loop's later steps; ~5% of a replan)."""
        n = self.decoding.num_layers
        if len(k_cache) != n or len(v_cache) != n:
            raise InputSpecError(
                f"decode_step: k_cache / v_cache need {n} layers, got {len(k_cache)} / "
                f"{len(v_cache)}"
            )
        first = self._scene_inputs[0]
        scenes = np.shape(scene[first])[self._batch_axis[first]]
        step_tokens = np.asarray(step_tokens)
        rows = step_tokens.shape[0] if step_tokens.ndim else 0
        if step_tokens.ndim != 2 or scenes == 0 or rows % scenes:
            raise InputSpecError(
                f"decode_step: step_tokens has shape {step_tokens.shape}; expected (B * R, A) "
                f"rows, R rollouts of each of the {scenes} scenes of {first!r}"
            )
        R = rows // scenes

        def split(x: np.ndarray) -> np.ndarray:  # (B * R, ...) -> (B, R, ...), a view
            x = np.asarray(x)
            if x.ndim == 0 or x.shape[0] != rows:
                return x  # the spec check names it
            return x.reshape(scenes, R, *x.shape[1:])

        feeds = {
            "step_tokens": split(step_tokens),
            "step": np.asarray(step, np.int64),
            **{m: split(x) for m, x in zip(self._k_in, k_cache)},
            **{m: split(x) for m, x in zip(self._v_in, v_cache)},
            **{m: scene[m] for m in self._scene_inputs},
        }
        if check:
            out = self.run_graph("decoder_step", feeds)
        else:
            out = self._graphs["decoder_step"](feeds)

        return StepOutput(  # the graph's outputs are rows already
            logits=out["logits"],
            k=tuple(out[m] for m in self._k_out),
            v=tuple(out[m] for m in self._v_out),
        )

    def decode_tokens(
        self,
        tokens: np.ndarray,
        start_xy: np.ndarray,
        start_heading: np.ndarray,
        prev_xy: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Tokens (..., T) + start state (..., 2) / (...) -> xy (..., T, 2), heading (..., T)."""
        tokens = np.asarray(tokens)
        if tokens.dtype.kind not in "iu":
            raise InputSpecError(f"decode_tokens: tokens must be integers, got {tokens.dtype}")
        V = self.token_decoder.vocab_size
        if tokens.size and (tokens.min() < 0 or tokens.max() >= V):
            raise InputSpecError(
                f"decode_tokens: token ids must be in 0..{V - 1}, got {tokens.min()}..{tokens.max()}"
            )
        lead = tokens.shape[:-1]
        for name, arr, tail in (
            ("start_xy", start_xy, (2,)),
            ("start_heading", start_heading, ()),
            ("prev_xy", prev_xy, (2,)),
        ):
            if np.shape(arr) != (*lead, *tail):
                raise InputSpecError(
                    f"decode_tokens: {name} has shape {np.shape(arr)}, expected {(*lead, *tail)}"
                )
        return self.token_decoder.decode(tokens.astype(np.int64), start_xy, start_heading, prev_xy)

    # ---- sampling

    def sample(
        self,
        batch: Mapping[str, np.ndarray],
        num_rollouts: int = 1,
        seed: int | np.random.Generator | None = None,
        temperature: float = 1.0,
        top_k: int = 0,
        top_p: float = 1.0,
        greedy: bool = False,
        num_steps: int | None = None,
    ) -> np.ndarray:
        """Joint autoregressive sampling: tokens (B, R, A, T) int64.

        The scene is encoded once and repeated R times (scene b's rollouts are rows
        b*R .. b*R+R-1); then T decoder steps with the KV cache, all A agents of a step sampled
        at once. `num_steps` < T samples only the first steps (shorter plans).
        """
        if num_rollouts < 1:
            raise ValueError(f"num_rollouts must be >= 1, got {num_rollouts}")
        rng = as_generator(seed)
        d = self.decoding
        T = d.future_tokens if num_steps is None else int(num_steps)
        if not 1 <= T <= d.future_tokens:
            raise ValueError(f"num_steps must be in [1, {d.future_tokens}], got {num_steps}")
        enc = self.encode(batch)
        first = self._scene_inputs[0]
        B = enc[first].shape[self._batch_axis[first]]
        R, A = num_rollouts, d.num_modeled
        # Step 0 is the same for every rollout (BOS tokens, empty cache): run it once per scene
        # and repeat its logits and cache R times (1/T of the decoder's work saved).
        empty = [np.zeros((B, d.num_heads, 0, d.head_dim), np.float32)] * d.num_layers
        prev = np.full((B, A), d.bos_token, np.int64)
        res = self.decode_step(prev, 0, enc, empty, empty)
        out = np.empty((B * R, A, T), np.int64)  # scene-major: scene b's rollouts b*R ..
        # Step 0's logits are filtered once per scene and drawn R times.
        prev = sample_tokens(res.logits, rng, temperature, top_k, top_p, greedy, repeats=R)
        out[:, :, 0] = prev
        if T == 1:
            return out.reshape(B, R, A, T)
        k_cache = [np.repeat(k, R, axis=0) for k in res.k]  # per layer (BR, H, A, dh)
        v_cache = [np.repeat(v, R, axis=0) for v in res.v]
        # Step 1 goes through decode_step's checks; later steps reuse the feeds, replacing
        # the tokens, the step and the caches (the graph's row outputs, viewed (B, R, ...)).
        res = self.decode_step(prev, 1, enc, k_cache, v_cache)
        logits = res.logits
        kv = [x.reshape(B, R, *x.shape[1:]) for x in (*res.k, *res.v)]
        feeds = {m: enc[m] for m in self._scene_inputs}
        run = self._graphs["decoder_step"]
        for t in range(1, T):
            if t > 1:
                feeds["step_tokens"] = prev.reshape(B, R, A)
                feeds["step"] = np.asarray(t, np.int64)
                feeds.update(zip((*self._k_in, *self._v_in), kv))
                o = run(feeds)
                logits = o["logits"]  # (B * R, A, V)
                kv = [o[m].reshape(B, R, *o[m].shape[1:]) for m in (*self._k_out, *self._v_out)]
            prev = sample_tokens(logits, rng, temperature, top_k, top_p, greedy)
            out[:, :, t] = prev
        return out.reshape(B, R, A, T)

    def predict(
        self,
        batch: Mapping[str, np.ndarray],
        num_rollouts: int = 1,
        seed: int | np.random.Generator | None = None,
        temperature: float = 1.0,
        top_k: int = 0,
        top_p: float = 1.0,
        greedy: bool = False,
        num_steps: int | None = None,
    ) -> Prediction:
        """Sample and decode: tokens (B, R, A, T), xy (B, R, A, T, 2), heading (window frame)."""
        tokens = self.sample(
            batch, num_rollouts, seed, temperature, top_k, top_p, greedy, num_steps
        )
        A = self.decoding.num_modeled
        B, R = tokens.shape[:2]

        def start(name: str) -> np.ndarray:
            if name not in batch:
                raise InputSpecError(f"predict: batch has no {name!r} (a stack_windows dict)")
            a = np.asarray(batch[name], np.float32)[:, :A]  # (B, A, ...)
            return np.broadcast_to(a[:, None], (B, R, *a.shape[1:]))

        xy, heading = self.decode_tokens(
            tokens, start("start_xy"), start("start_heading"), start("prev_xy")
        )
        return Prediction(tokens=tokens, xy=xy.astype(np.float32), heading=heading)

    def joint_futures(
        self,
        scene: Scene,
        t0: int,
        centre: int,
        num_rollouts: int = 32,
        num_modes: int = 6,
        seed: int | np.random.Generator | None = None,
        temperature: float = 1.0,
        top_k: int = 0,
        top_p: float = 1.0,
        greedy: bool = False,
        **aggregate_kwargs: Any,
    ) -> Modes:
        """K joint futures of the A modeled agents around `centre` at step t0, world frame.

        Returns `motionlm.aggregate.Modes` with xy (K, A, T, 2) in the scene's world frame,
        prob (K,) (share of rollouts) and assignment (R,).
        """
        from motionlm.aggregate import aggregate_modes  # numpy only; imported when used

        w = make_window(scene, t0, centre, self.feature_config)
        batch = stack_windows([w])
        pred = self.predict(batch, num_rollouts, seed, temperature, top_k, top_p, greedy)
        A = self.decoding.num_modeled
        modes = aggregate_modes(
            pred.xy[0], w.start_valid[:A], num_modes=num_modes, **aggregate_kwargs
        )
        world = from_frame(modes.xy.astype(np.float64), w.origin).astype(np.float32)
        return _replace_xy(modes, world)


def _replace_xy(modes: Modes, xy: np.ndarray) -> Modes:
    import dataclasses

    if dataclasses.is_dataclass(modes):
        return dataclasses.replace(modes, xy=xy)
    return modes._replace(xy=xy)  # type: ignore[attr-defined]  # a NamedTuple Modes


def load_exported(export_dir: str | Path, threads: int = 1, verify: bool = True) -> ExportedModel:
    """Load an ONNX export directory for onnxruntime (checks version, files and sha256)."""
    d = Path(export_dir)
    spec = read_spec(d, verify=verify)
    if spec.backend != "onnx":
        raise ExportError(
            f"{d / SPEC_FILE}: backend is {spec.backend!r}; load_exported runs 'onnx' exports "
            "(load torch.export 'pt2' exports with motionlm.export.load_pt2)"
        )
    graphs = {n: onnx_graph_fn(d / g.file, g, threads) for n, g in spec.graphs.items()}
    log.info("loaded export %s (motionlm %s)", d, spec.motionlm_version)
    return ExportedModel(spec, graphs, token_decoder_for(spec, d), d)


def load_tokenizer_tensors(spec: ExportSpec, export_dir: str | Path) -> dict[str, np.ndarray]:
    """The tokenizer vocabulary tensors saved with the export (.npy files -> numpy arrays)."""
    d = Path(export_dir)
    return {n: np.load(d / f, allow_pickle=False) for n, f in spec.tokenizer_tensors.items()}


def token_decoder_for(spec: ExportSpec, export_dir: str | Path) -> VerletDecoder | KDisksDecoder:
    """The numpy tokenizer decoder of an export."""
    return make_token_decoder(spec.tokenizer_config, load_tokenizer_tensors(spec, export_dir))


# --------------------------------------------------------------------------------------------
# Closed loop


def plan_fn_for(
    model: ExportedModel,
    num_rollouts: int = 16,
    seed: int | np.random.Generator | None = 0,
    temperature: float = 1.0,
    top_k: int = 0,
    top_p: float = 1.0,
    greedy: bool = False,
    num_steps: int | None = None,
) -> Callable[[Mapping[str, np.ndarray]], tuple[np.ndarray, np.ndarray]]:
    """`plan_fn(batch) -> (xy (R, A, T, 2), tokens (R, A, T))` for `motionlm.eval.policy`.

    `batch` is a one-window stack_windows dict (B = 1); futures are in the window frame. One
    numpy Generator is drawn from for every call, so an episode's replans are reproducible
    from `seed`. `num_steps` (the policy's plan_tokens) samples shorter plans.
    """
    rng = as_generator(seed)

    def plan_fn(batch: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        pred = model.predict(batch, num_rollouts, rng, temperature, top_k, top_p, greedy, num_steps)
        return pred.xy[0], pred.tokens[0]

    return plan_fn


__all__ = [
    "EXPORT_FORMAT",
    "FORMAT_VERSION",
    "QUANTIZATIONS",
    "RECORDED_PACKAGES",
    "RUNTIME_PACKAGES",
    "DecodingSpec",
    "ExportError",
    "ExportSpec",
    "ExportedModel",
    "GraphSpec",
    "InputSpecError",
    "KDisksDecoder",
    "Prediction",
    "StepOutput",
    "TensorSpec",
    "VerletDecoder",
    "cache_names",
    "check_feeds",
    "cross_names",
    "filter_logits",
    "load_exported",
    "load_tokenizer_tensors",
    "make_token_decoder",
    "new_cache_names",
    "package_version",
    "package_versions",
    "plan_fn_for",
    "read_spec",
    "sample_tokens",
    "token_decoder_for",
    "version_mismatches",
]
