"""`export_model`: trace, convert, (optionally) quantise and check a checkpoint's graphs, then
write the export directory with its export.json, atomically."""

from __future__ import annotations

import copy
import json
import logging
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from motionlm import __version__
from motionlm.config import to_dict
from motionlm.export.examples import example_batch, example_step
from motionlm.export.graphs import graph_specs
from motionlm.export.parity import (
    _numpy_tensors,
    check_windows,
    decoder_parity,
    encoder_parity,
    rollout_parity,
    token_decode_parity,
)
from motionlm.export.quantize import (
    QUANTIZED_GRAPHS,
    QUANTIZED_MAX_MEAN_TV,
    QuantizationPlan,
    _quantization_details,
    quantize_graph,
)
from motionlm.export.tracing import TracedGraphs, _graph_fns, _onnx_from_program, trace_graphs
from motionlm.features import stack_windows
from motionlm.runtime import (
    EXPORT_FORMAT,
    FORMAT_VERSION,
    QUANTIZATIONS,
    SPEC_FILE,
    ExportError,
    package_versions,
    sha256_file,
)

log = logging.getLogger(__name__)

FORMATS = ("onnx", "pt2")


def _prepare_out(out: Path) -> None:
    if out.exists():
        if not out.is_dir():
            raise ExportError(f"--out {out} exists and is not a directory")
        if any(out.iterdir()) and not (out / SPEC_FILE).is_file():
            raise ExportError(
                f"--out {out} is a non-empty directory that is not a motionlm export; "
                "refusing to overwrite it"
            )


def export_model(
    pre: Any,
    out_dir: str | Path,
    fmt: str = "onnx",
    tolerance: float = 1e-4,
    check: bool = True,
    traced: TracedGraphs | None = None,
    quantize: str | None = None,
    check_data: str | Path | None = None,
) -> Path:
    """Export a `motionlm.checkpoint.Pretrained` to `out_dir` (written atomically).

    fmt "onnx" (torch.onnx dynamo export + onnx.checker, runs under onnxruntime) or "pt2"
    (torch.export.save). With `check`, the written graphs are reloaded and compared with the
    eager model (max abs diff <= tolerance) and the numpy token decode with the tokenizer's.
    `traced` (from `trace_graphs`) reuses torch.export programs across formats.
    `quantize="int8"` (ONNX only) quantises the decoder step's constant-weight MatMuls except
    the logits head (`int8_plan`, `quantize_graph`; export.json "quantization_details" lists
    the quantised nodes and the float ones with the reason); the encoder stays float32. The
    check is then distributional (`rollout_parity`: mean TV <= QUANTIZED_MAX_MEAN_TV); the
    max abs diffs are reported.
    `check_data` (a dataset directory): also run `rollout_parity` on up to 48 logged closing
    windows of it (keys data_*; bound: the TV limit for int8, `tolerance` on the max TV for
    float graphs). Random check inputs miss what real features do to quantised graphs.
    """
    if fmt not in FORMATS:
        raise ExportError(f"--format {fmt!r} is not one of {list(FORMATS)}")
    if quantize is not None:
        if quantize not in QUANTIZATIONS:
            raise ExportError(f"--quantize {quantize!r} is not one of {list(QUANTIZATIONS)}")
        if fmt != "onnx":
            raise ExportError(f"--quantize {quantize} needs --format onnx (got {fmt!r})")
    out = Path(out_dir)
    _prepare_out(out)
    model = pre.model
    if any(p.device.type != "cpu" for p in model.parameters()):
        model = copy.deepcopy(model).cpu()  # export on CPU; leave the caller's model alone
    model = model.eval()
    cfg, features, tokenizer = pre.model_cfg, pre.features, pre.tokenizer
    if cfg.vocab_size != tokenizer.vocab_size:
        raise ExportError(
            f"model vocab_size={cfg.vocab_size} != tokenizer ({tokenizer.kind}) "
            f"vocab_size={tokenizer.vocab_size}"
        )
    specs = graph_specs(cfg, features, fmt)
    if traced is None:
        traced = trace_graphs(model, features)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp-"))
    try:
        t0 = time.perf_counter()
        plans: dict[str, QuantizationPlan] = {}
        for name, ep in (("encoder", traced.encoder), ("decoder_step", traced.decoder_step)):
            path = tmp / specs[name].file
            if fmt == "onnx":
                g = specs[name]
                _onnx_from_program(
                    ep, tuple(t.name for t in g.inputs), tuple(t.name for t in g.outputs), path
                )
            else:
                torch.export.save(ep, str(path))
            if quantize is not None and name in QUANTIZED_GRAPHS:
                plans[name] = quantize_graph(path, quantize)
        log.info("exported %s graphs in %.1f s", fmt, time.perf_counter() - t0)

        tok_dir = tmp / "tokenizer"
        tok_dir.mkdir()
        tensors = {}
        for name, arr in _numpy_tensors(tokenizer).items():
            np.save(tok_dir / f"{name}.npy", arr, allow_pickle=False)
            tensors[name] = f"tokenizer/{name}.npy"

        checks: dict[str, float] = {}
        if check:
            fns = _graph_fns(tmp, fmt, specs)
            checks["encoder_max_abs_diff"] = max(
                encoder_parity(model, fns["encoder"], example_batch(features, cfg, b, p, s))
                for b, p, s in ((1, 3, 1), (3, 5, 2))
            )
            checks["decoder_step_max_abs_diff"] = max(
                decoder_parity(
                    model, fns["decoder_step"], example_step(model, b, a, s, seed=k, rollouts=r)
                )
                for k, (b, a, s, r) in enumerate(
                    (
                        (1, cfg.num_modeled, 0, 1),
                        (2, cfg.num_modeled, 2 * cfg.num_modeled, 3),
                        (3, 1, 5, 2),
                    )
                )
                if a <= cfg.max_agents
            )
            checks["token_decode_max_abs_diff"] = token_decode_parity(
                tokenizer, T=features.future_tokens
            )
            if quantize is not None:
                e2e = rollout_parity(model, fns, example_batch(features, cfg, 4, 5, 3))
                checks.update(e2e)
            if check_data is not None:
                wins = check_windows(pre, check_data)
                checks.update(
                    {
                        f"data_{k}": v
                        for k, v in rollout_parity(model, fns, stack_windows(wins)).items()
                    }
                )
                checks["data_windows"] = float(len(wins))
            log.info("parity: %s", checks)
            # Quantised weights: graph max abs diffs are informative only; the TV bound rules.
            limits = {
                k: tolerance
                for k in checks
                if (quantize is None or k.startswith("token")) and not k.startswith("data_")
            }
            if quantize is not None:
                limits["rollout_mean_tv"] = QUANTIZED_MAX_MEAN_TV
                if check_data is not None:
                    limits["data_rollout_mean_tv"] = QUANTIZED_MAX_MEAN_TV
            elif check_data is not None:
                limits["data_rollout_max_tv"] = tolerance
            bad = {k: checks[k] for k, lim in limits.items() if not checks[k] <= lim}
            if bad:
                raise ExportError(
                    f"exported graphs differ from the eager model by more than {tolerance}"
                    + (f" (mean TV {QUANTIZED_MAX_MEAN_TV} for {quantize})" if quantize else "")
                    + f": {bad}"
                )

        files = sorted(p.relative_to(tmp).as_posix() for p in tmp.rglob("*") if p.is_file())
        spec = {
            "format": EXPORT_FORMAT,
            "format_version": FORMAT_VERSION,
            "motionlm_version": __version__,
            "backend": fmt,
            "quantization": quantize,
            "quantized_graphs": list(QUANTIZED_GRAPHS) if quantize else [],
            **(
                {"quantization_details": _quantization_details(quantize, plans, specs)}
                if quantize
                else {}
            ),
            "created_with": {
                "torch": torch.__version__,
                **package_versions(),
                **(
                    {"onnx_opset": _onnx_opset(tmp / specs["encoder"].file)}
                    if fmt == "onnx"
                    else {}
                ),
            },
            "model_config": to_dict(cfg),
            "tokenizer": {"config": tokenizer.to_dict(), "tensors": tensors},
            "feature_config": to_dict(features),
            "decoding": {
                "vocab_size": cfg.vocab_size,
                "bos_token": int(model.bos_id),
                "num_layers": cfg.dec_layers,
                "num_heads": cfg.num_heads,
                "head_dim": cfg.d_model // cfg.num_heads,
                "num_modeled": cfg.num_modeled,
                "future_tokens": cfg.future_tokens,
            },
            "graphs": {n: g.to_json() for n, g in specs.items()},
            "normalisation": (
                "inputs are the raw motionlm.features window arrays (stack_windows): metres, "
                "m/s and radians in the centre agent's frame at t0; masks are bool; the fixed "
                "input scales are inside the encoder graph. Token ids: 0..V-1 motion tokens, "
                "V = BOS (step 0 input). Decoded waypoints are in the window frame; "
                "motionlm.features.from_frame(xy, origin) maps them to the world frame."
            ),
            "parity": checks,
            "source": str(getattr(pre, "path", "") or ""),
            "files": {
                f: {"sha256": sha256_file(tmp / f), "bytes": (tmp / f).stat().st_size}
                for f in files
            },
        }
        (tmp / SPEC_FILE).write_text(json.dumps(spec, indent=2) + "\n")
        tmp.chmod(0o755)  # mkdtemp makes it private
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("wrote %s export to %s", fmt, out)
    return out


def _onnx_opset(path: Path) -> int:
    import onnx

    m = onnx.load(str(path), load_external_data=False)
    return int(next((o.version for o in m.opset_import if o.domain in ("", "ai.onnx")), 0))
