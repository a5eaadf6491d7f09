"""What a training run reports: RUN/metrics.jsonl, the progress bar and RUN/loss.png.

    metrics = MetricsWriter(run / "metrics.jsonl", enabled=is_rank0, from_step=resumed_at)
    window = TrainWindow()
    window.add(result, wait_s, step_s)               # after every step
    metrics.write(window.record(step, epoch, lr))    # every log_every steps (then resets)
    plot_losses(metrics.history, run / "loss.png")

Only rank 0 writes: the writer is disabled on the other ranks, and so is the bar.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from motionlm.train.step import StepResult


class MetricsWriter:
    """Append-only RUN/metrics.jsonl (rank 0); truncated to `from_step` when resuming."""

    def __init__(self, path: Path, enabled: bool, from_step: int | None = None) -> None:
        self.path, self.enabled = path, enabled
        self.history: list[dict[str, Any]] = []
        if not enabled:
            return
        if from_step is not None and path.exists():
            keep = []
            for line in path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue
                if rec.get("step", 0) <= from_step:
                    keep.append(rec)
            self.history = keep
            path.write_text("".join(json.dumps(r) + "\n" for r in keep))
        elif path.exists():
            path.unlink()

    def write(self, rec: dict[str, Any]) -> None:
        if not self.enabled:
            return
        self.history.append(rec)
        with self.path.open("a") as f:
            f.write(json.dumps(rec) + "\n")


class TrainWindow:
    """Step results since the last "train" record: mean loss and throughput over the steps'
    own time (validation and saving excluded)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.loss = self.tokens = self.wait_s = self.time_s = 0.0
        self.steps = 0
        self.last: StepResult | None = None

    def add(self, result: StepResult, wait_s: float, step_s: float) -> None:
        """One step: `wait_s` spent waiting for the batch, `step_s` in total (wait included)."""
        self.loss += result.loss
        self.tokens += result.tokens
        self.wait_s += wait_s
        self.time_s += step_s
        self.steps += 1
        self.last = result

    def record(self, step: int, epoch: int, lr: float) -> dict[str, Any]:
        """The "train" record of metrics.jsonl for the window ending at `step`; then resets."""
        assert self.last is not None, "record() of an empty window"
        t = max(self.time_s, 1e-9)
        rec = {
            "kind": "train",
            "step": step,
            "epoch": epoch,
            "loss": self.loss / self.steps,
            "lr": lr,
            "grad_norm": float(self.last.grad_norm),
            "tokens_per_s": self.tokens / t,
            "steps_per_s": self.steps / t,
            "data_wait_share": self.wait_s / t,
        }
        self.reset()
        return rec


class ProgressBar:
    """tqdm bar over the run's steps showing the last loss; a no-op when disabled."""

    def __init__(self, enabled: bool, total: int, initial: int, desc: str) -> None:
        self._bar = None
        if enabled:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True)

    def update(self, loss: float) -> None:
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix(loss=f"{loss:.3f}")

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def plot_losses(history: list[dict[str, Any]], path: Path) -> None:
    """Train loss and validation NLL against step, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = [(r["step"], r["loss"]) for r in history if r.get("kind") == "train"]
    va = [(r["step"], r["val_nll"]) for r in history if r.get("kind") == "val" and "val_nll" in r]
    fig, ax = plt.subplots(figsize=(6, 4))
    if tr:
        ax.plot(*zip(*tr), label="train loss", lw=1)
    if va:
        ax.plot(*zip(*va), "o-", label="val NLL")
    ax.set_xlabel("step")
    ax.set_ylabel("cross-entropy (nats / token)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
