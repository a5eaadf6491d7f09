"""Input checks: arrays for a graph, checked against its export.json spec before any backend
sees them (the error names the graph, the input and the axis)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from motionlm.runtime.spec import DTYPES, GraphSpec, InputSpecError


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
