"""One optimisation step of the training loop, and the token loss it minimises.

    step = TrainStep(model, net, opt, sched, tokenizer, settings, device)
    result = step(batch)   # forward, loss, backward, clip, optimizer + scheduler step

`token_loss` is the next-token cross-entropy on its own (validation uses it too). Under DDP the
loss is normalised by the *global* number of target tokens, so gradients equal those of a
single-process step over the whole global batch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F

from motionlm.device import autocast
from motionlm.features import WINDOW_FIELDS
from motionlm.model import ModelInputs
from motionlm.train.data import encode_batch

BatchTransform = Callable[
    [torch.nn.Module, Any, dict], tuple[torch.Tensor, torch.Tensor, torch.Tensor]
]
"""(model, tokenizer, batch) -> (input_tokens, target_tokens, target_valid)."""


def token_loss(
    logits: torch.Tensor,  # (B, A, T, V)
    targets: torch.Tensor,  # (B, A, T) int64
    valid: torch.Tensor,  # (B, A, T) bool
    agent_weight: torch.Tensor | None = None,  # (B, A)
    label_smoothing: float = 0.0,
    step_weight: torch.Tensor | None = None,  # (T,)
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(sum of weighted CE over valid targets, weight sum, correct argmax count)."""
    V = logits.shape[-1]
    ce = F.cross_entropy(
        logits.float().reshape(-1, V),
        targets.reshape(-1).clamp(0, V - 1),
        reduction="none",
        label_smoothing=label_smoothing,
    ).reshape(targets.shape)
    w = valid.float()
    if agent_weight is not None:
        w = w * agent_weight[..., None]
    if step_weight is not None:
        w = w * step_weight
    correct = ((logits.argmax(-1) == targets).float() * w).sum()
    return (ce * w).sum(), w.sum(), correct


def centre_weight(B: int, A: int, device: torch.device) -> torch.Tensor:
    """(B, A) weights selecting the centre agent (slot 0)."""
    w = torch.zeros(B, A, device=device)
    w[:, 0] = 1.0
    return w


def step_weights(
    halflife_s: float | None, T: int, token_dt: float, device: torch.device | None = None
) -> torch.Tensor | None:
    """(T,) loss weight per future token: 2 ** -(t * token_dt / halflife_s); None = uniform."""
    if halflife_s is None:
        return None
    t = torch.arange(T, dtype=torch.float32, device=device)
    return torch.exp2(-t * token_dt / halflife_s)


def to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def model_inputs(batch: dict[str, torch.Tensor], device: torch.device) -> ModelInputs:
    return ModelInputs.from_batch({k: batch[k] for k in WINDOW_FIELDS if k in batch}, device)


@dataclass(frozen=True)
class StepSettings:
    """What one step needs from the run's config (see TrainConfig for each field)."""

    num_modeled: int
    loss_agents: Literal["all", "centre"] = "all"
    label_smoothing: float = 0.0
    grad_clip: float = 1.0
    token_weight: torch.Tensor | None = None
    """(T,) loss weight per future token (None: uniform), see `step_weights`."""
    world_size: int = 1
    batch_transform: BatchTransform | None = None


@dataclass(frozen=True)
class StepResult:
    loss: float
    """Mean loss per target token over the global batch."""
    tokens: float
    """Global target-token weight (the loss denominator)."""
    grad_norm: torch.Tensor
    """Global gradient norm before clipping (a tensor: reading it synchronises the device)."""


class TrainStep:
    """Forward, loss, backward, gradient clipping, optimizer and scheduler step on one batch.

    `model` is the bare module (gradient clipping, batch transforms); `net` is what the
    forward pass runs through (`model` itself, or its DistributedDataParallel wrapper).
    """

    def __init__(
        self,
        model: torch.nn.Module,
        net: torch.nn.Module,
        opt: torch.optim.Optimizer,
        sched: torch.optim.lr_scheduler.LRScheduler,
        tokenizer: Any,
        settings: StepSettings,
        device: torch.device,
    ) -> None:
        self.model, self.net, self.opt, self.sched = model, net, opt, sched
        self.tokenizer, self.settings, self.device = tokenizer, settings, device

    def __call__(self, batch: dict[str, torch.Tensor]) -> StepResult:
        loss, stats = self.loss(batch)
        grad_norm = self.optimise(loss)
        global_count = stats[1].clamp_min(1.0)
        return StepResult(float(stats[0] / global_count), float(stats[1]), grad_norm)

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(loss to backpropagate, detached [global loss sum, global token count])."""
        s, device = self.settings, self.device
        batch = to_device(batch, device)
        if "tokens" not in batch and s.batch_transform is None:
            encode_batch(self.tokenizer, batch, s.num_modeled)
        inputs = model_inputs(batch, device)
        if s.batch_transform is not None:
            inp_tok, tgt_tok, tgt_valid = s.batch_transform(self.model, self.tokenizer, batch)
        else:
            inp_tok, tgt_tok, tgt_valid = batch["tokens"], batch["tokens"], batch["token_valid"]
        B, A = tgt_tok.shape[:2]
        with autocast(device):
            logits, _ = self.net(inputs, inp_tok, tgt_valid)
        agent_w = None if s.loss_agents == "all" else centre_weight(B, A, device)
        loss_sum, count, _ = token_loss(
            logits, tgt_tok, tgt_valid, agent_w, s.label_smoothing, s.token_weight
        )
        stats = torch.stack([loss_sum.detach(), count.detach()])
        if s.world_size > 1:
            torch.distributed.all_reduce(stats)
        global_count = stats[1].clamp_min(1.0)
        # DDP averages gradients over ranks: scale so the result is sum / global count.
        return loss_sum * s.world_size / global_count, stats

    def optimise(self, loss: torch.Tensor) -> torch.Tensor:
        """Backward, clip (or just measure) the gradient norm, step optimizer and schedule."""
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        params = self.model.parameters
        if self.settings.grad_clip > 0:
            gnorm = torch.nn.utils.clip_grad_norm_(params(), self.settings.grad_clip)
        else:
            gnorm = torch.linalg.vector_norm(
                torch.stack([p.grad.norm() for p in params() if p.grad is not None])
            )
        self.opt.step()
        self.sched.step()
        return gnorm
