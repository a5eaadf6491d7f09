"""Backends: a graph is a GraphFn, a callable from input arrays to output arrays by name.

`onnx_graph_fn` wraps an onnxruntime session (CPU provider, sequential; see
`onnx_session_options`). onnxruntime is imported when a session is made, so the rest of the
runtime imports without it. `motionlm.export.load_pt2` provides GraphFns of torch.export
programs instead.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from motionlm.runtime.spec import ExportError, GraphSpec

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
