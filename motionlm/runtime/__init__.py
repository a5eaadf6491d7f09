"""Run an exported motionlm model with numpy + onnxruntime only (no torch, no highway-env).

An export directory (written by `motionlm export`, see `motionlm.export`) holds two graphs —
the scene encoder and ONE decoder step with an explicit KV cache — the tokenizer's vocabulary
tensors as .npy files, and `export.json`, which states every graph's inputs and outputs (names,
dtypes, symbolic shapes), the model / tokenizer / feature configs and the sha256 of every file.
This package loads it, checks it, and runs the autoregressive sampling loop in numpy::

    from motionlm.features import make_window, stack_windows
    from motionlm.runtime import load_exported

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
(R, A, T))` that the closed-loop policy calls at every replan.

One module per job:

  spec       the export format: export.json parsed and checked (format version, files, sha256)
  versions   package versions recorded at export time vs installed ones
  feeds      input arrays checked against a graph's spec
  sampling   temperature / top-k / top-p sampling from logits (explicit np.random.Generator)
  decoders   the tokenizer decode (tokens -> waypoints) in numpy, Verlet and k-disks
  sessions   onnxruntime sessions as GraphFns
  model      ExportedModel (the sampling loop), Prediction, load_exported, plan_fn_for

Only numpy, onnxruntime and the numpy-only core (`motionlm.scene`, `motionlm.features`,
`motionlm.aggregate`) are imported here; `tests/test_inference_env.py` checks that in a fresh
environment without torch.
"""

from motionlm.runtime.decoders import (
    TOKEN_DECODERS,
    KDisksDecoder,
    VerletDecoder,
    load_tokenizer_tensors,
    make_token_decoder,
    token_decoder_for,
)
from motionlm.runtime.feeds import check_feeds
from motionlm.runtime.model import (
    ExportedModel,
    Prediction,
    StepOutput,
    load_exported,
    plan_fn_for,
)
from motionlm.runtime.sampling import as_generator, filter_logits, sample_tokens
from motionlm.runtime.sessions import GraphFn, onnx_graph_fn, onnx_session_options
from motionlm.runtime.spec import (
    DTYPES,
    EXPORT_FORMAT,
    FORMAT_VERSION,
    GRAPH_NAMES,
    QUANTIZATIONS,
    SPEC_FILE,
    DecodingSpec,
    ExportError,
    ExportSpec,
    GraphSpec,
    InputSpecError,
    TensorSpec,
    cache_names,
    cross_names,
    new_cache_names,
    parse_spec,
    read_spec,
    sha256_file,
)
from motionlm.runtime.versions import (
    RECORDED_PACKAGES,
    RUNTIME_PACKAGES,
    package_version,
    package_versions,
    version_mismatches,
)

__all__ = [
    "DTYPES",
    "EXPORT_FORMAT",
    "FORMAT_VERSION",
    "GRAPH_NAMES",
    "QUANTIZATIONS",
    "RECORDED_PACKAGES",
    "RUNTIME_PACKAGES",
    "SPEC_FILE",
    "TOKEN_DECODERS",
    "DecodingSpec",
    "ExportError",
    "ExportSpec",
    "ExportedModel",
    "GraphFn",
    "GraphSpec",
    "InputSpecError",
    "KDisksDecoder",
    "Prediction",
    "StepOutput",
    "TensorSpec",
    "VerletDecoder",
    "as_generator",
    "cache_names",
    "check_feeds",
    "cross_names",
    "filter_logits",
    "load_exported",
    "load_tokenizer_tensors",
    "make_token_decoder",
    "new_cache_names",
    "onnx_graph_fn",
    "onnx_session_options",
    "package_version",
    "package_versions",
    "parse_spec",
    "plan_fn_for",
    "read_spec",
    "sample_tokens",
    "sha256_file",
    "token_decoder_for",
    "version_mismatches",
]
