"""Device selection and mixed precision: CUDA when present (bf16 autocast), else CPU fp32."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


def pick_device(name: str = "auto") -> torch.device:
    """`auto` -> cuda if available, else cpu. Anything else is passed to torch.device."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {name!r} requested but CUDA is not available")
    return dev


@contextlib.contextmanager
def autocast(device: torch.device, enabled: bool = True) -> Iterator[None]:
    """bf16 autocast on CUDA; a no-op on CPU (fp32 keeps CPU runs bit-reproducible)."""
    if enabled and device.type == "cuda":
        with torch.autocast("cuda", dtype=torch.bfloat16):
            yield
    else:
        yield
