"""Package versions: what an export records it was made with, and what runs it here.

export.json "created_with" records the versions of RECORDED_PACKAGES (and torch) at export
time; `read_spec` compares the ones that run an export (RUNTIME_PACKAGES[backend]) with the
installed ones and logs one warning line when they differ: the export's parity checks ran
with the former.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from motionlm.runtime.spec import ExportSpec

log = logging.getLogger(__name__)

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


def log_version_mismatches(spec: ExportSpec, where: str) -> None:
    """One WARNING line naming the packages whose versions differ (`version_mismatches`);
    a DEBUG line naming the runtime packages the export does not record."""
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
