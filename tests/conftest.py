"""Test-session settings.

The suite runs as 2 pytest-xdist processes on a 2-core machine: one torch thread each, or the
OpenMP thread pools oversubscribe the cores and small ops run ~10x slower. Subprocesses
(collector / evaluator workers, torchrun) inherit OMP_NUM_THREADS from the Makefile.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("RERUN_ANALYTICS", "false")

import torch

torch.set_num_threads(1)
