"""CAT-K: closed-loop fine-tuning of the token model against logged driving (a DAgger variant).

Teacher forcing only ever shows the model logged token histories; at test time it conditions on
its own. CAT-K (Zhang et al., CVPR 2025) closes the gap cheaply, without a simulator or an
expert: for every training window the model rolls *itself* out from the logged start, but is
kept near the log, and learns to recover from where it actually went.

Per window and step t = 0..T-1 (no grad, all modeled agents at once):

1. logits of step t given the rolled-out tokens of steps < t;
2. the model's top-K tokens (K = 32 by default) per agent; each candidate's next position from
   the rolled-out state (`tokenizer.candidates_xy`); the candidate nearest the logged next
   position is taken and fed back (so the rollout visits the model's own states, but only
   states the model itself considers likely, and stays close to the log);
3. the *recovery* target: the token over the whole vocabulary that from the rolled-out state
   best reaches the logged next position (`tokenizer.best_token`).

Then an ordinary teacher-forced forward with the rolled-out tokens as inputs and the recovery
tokens as targets, plain cross-entropy (label smoothing 0). Only attention layers and the token
head are trained (`freeze_for_catk`), the scene encoder is frozen, lr about 5e-5.

The training loop calls the transform once per batch::

    transform = CatkTransform(CatkConfig(top_k=32))
    train(cfg, data_dir, out_dir, init=ckpt, mode="finetune", batch_transform=transform)
    # inside: input_tokens, target_tokens, target_valid = transform(model, tokenizer, batch)

`catk_rollout` is the algorithm on its own (any `step_logits` callable and tokenizer), which is
what the tests exercise with small fakes and with the real Verlet tokenizer.
"""

from __future__ import annotations

import fnmatch
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from motionlm.tokenizer.base import StartState

log = logging.getLogger(__name__)


class CatkError(ValueError):
    """Bad CAT-K configuration or batch (names the field)."""


@dataclass(frozen=True)
class CatkConfig:
    """CAT-K fine-tuning settings (the values of the CAT-K paper where they transfer)."""

    top_k: int = 32  # candidates per step: CAT-16/32/64 scored 0.7604/0.7616/0.7602 realism
    # Parameters trained (fnmatch patterns on `named_parameters` names); the rest is frozen.
    # Default: the decoder's self- and cross-attention layers and the token head (MotionLM
    # names: decoder.layers.N.{self,cross}_attn.*, decoder.head.*).
    trainable: tuple[str, ...] = ("decoder.*attn.*", "decoder.head.*", "head.*")
    freeze: bool = True  # apply `trainable` on the transform's first call
    lr: float = 5e-5  # the paper's fine-tune lr (pre-train 5e-4)

    def __post_init__(self) -> None:
        if self.top_k < 1:
            raise CatkError(f"CatkConfig.top_k must be >= 1, got {self.top_k}")
        if not self.trainable:
            raise CatkError("CatkConfig.trainable: at least one parameter pattern")


@dataclass(frozen=True)
class CatkRollout:
    """Rolled-out inputs and recovery targets for one batch."""

    inputs: torch.Tensor  # (B, A, T) int64: the tokens the rollout fed back (0 where invalid)
    targets: torch.Tensor  # (B, A, T) int64: recovery tokens (0 where invalid)
    valid: torch.Tensor  # (B, A, T) bool: the logged future exists there
    rolled_xy: torch.Tensor  # (B, A, T, 2): where the rollout went (start's frame)
    target_xy: torch.Tensor  # (B, A, T, 2): where each recovery token lands from the rollout


StepLogits = Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor]
"""(t, tokens (B, A, T), token_valid (B, A, T)) -> logits (B, A, V) of step t, which may use
only tokens of steps < t (the entries at >= t are placeholders)."""


@torch.no_grad()
def catk_rollout(
    step_logits: StepLogits,
    tokenizer: Any,
    start: StartState,  # (B, A) leading shape
    future_xy: torch.Tensor,  # (B, A, T, 2) logged positions at the token rate, start's frame
    future_valid: torch.Tensor,  # (B, A, T) bool
    top_k: int = 32,
) -> CatkRollout:
    """The CAT-K rollout (see the module docstring). Loops over T only, never over agents."""
    if future_xy.dim() != 4 or future_xy.shape[-1] != 2:
        raise CatkError(f"catk: future_xy must be (B, A, T, 2), got {tuple(future_xy.shape)}")
    B, A, T, _ = future_xy.shape
    if future_valid.shape != (B, A, T):
        raise CatkError(
            f"catk: future_valid {tuple(future_valid.shape)} must be {(B, A, T)} like future_xy"
        )
    valid = torch.cumprod(future_valid.to(torch.int64), dim=-1).bool()  # (B, A, T)
    future_xy = future_xy.to(start.xy.dtype)
    k = min(int(top_k), int(tokenizer.vocab_size))
    inputs = torch.zeros(B, A, T, dtype=torch.int64, device=future_xy.device)
    targets = torch.zeros_like(inputs)
    rolled = torch.zeros_like(future_xy)
    target_xy = torch.zeros_like(future_xy)
    state = tokenizer.init_state(start)
    for t in range(T):
        logits = step_logits(t, inputs, valid & (torch.arange(T, device=valid.device) < t))
        if logits.shape[:2] != (B, A):
            raise CatkError(f"catk: step logits {tuple(logits.shape)} must be (B, A, V)")
        goal = future_xy[:, :, t]  # (B, A, 2)
        cand = tokenizer.candidates_xy(state)  # (B, A, V, 2)
        top = logits.topk(k, dim=-1).indices  # (B, A, K)
        top_xy = cand.gather(2, top[..., None].expand(B, A, k, 2))  # (B, A, K, 2)
        pick = (top_xy - goal[:, :, None]).norm(dim=-1).argmin(-1)  # (B, A)
        chosen = top.gather(2, pick[..., None])[..., 0]  # (B, A)
        best = tokenizer.best_token(state, goal)  # (B, A)
        v = valid[:, :, t]
        chosen = torch.where(v, chosen, torch.zeros_like(chosen))
        best = torch.where(v, best, torch.zeros_like(best))
        target_xy[:, :, t] = cand.gather(2, best[..., None, None].expand(B, A, 1, 2))[:, :, 0]
        inputs[:, :, t] = chosen
        targets[:, :, t] = best
        state = tokenizer.step(state, chosen, v)
        rolled[:, :, t] = state.xy
    return CatkRollout(inputs, targets, valid, rolled, target_xy)


def freeze_for_catk(model: torch.nn.Module, cfg: CatkConfig) -> tuple[int, int]:
    """Set requires_grad from `cfg.trainable` patterns. Returns (trainable, total) parameters.

    No parameter matching -> CatkError listing a few names (the patterns are wrong for this
    model, and silently training nothing would look like a converged run).
    """
    trainable = total = 0
    names = []
    for name, p in model.named_parameters():
        on = any(fnmatch.fnmatch(name, pat) for pat in cfg.trainable)
        p.requires_grad_(on)
        total += p.numel()
        trainable += p.numel() if on else 0
        names.append(name)
    if trainable == 0:
        raise CatkError(
            f"CatkConfig.trainable {list(cfg.trainable)} matches no parameter; names look like "
            f"{names[:6]}"
        )
    log.info("CAT-K trains %d of %d parameters (%.1f%%)", trainable, total, 100 * trainable / total)
    return trainable, total


def _tensor(x: Any, device: torch.device) -> torch.Tensor:
    return x.to(device) if isinstance(x, torch.Tensor) else torch.as_tensor(x, device=device)


def model_step_logits(model: Any, inputs: Any) -> StepLogits:
    """A `StepLogits` for a MotionLM: the encoder once, then one KV-cached decoder step per call
    (`MotionLM.encode` / `decode_step`). Models without them get a full teacher-forced forward
    per step (same logits, T times the work).

    The cached path masks whole agents (start_valid) but not single invalid input steps;
    those only occur after an agent's logged future ends, where no target is trained anyway.
    """
    if hasattr(model, "encode") and hasattr(model, "decode_step"):
        cache: dict[str, Any] = {}

        def cached(t: int, tokens: torch.Tensor, token_valid: torch.Tensor) -> torch.Tensor:
            B, A = tokens.shape[:2]
            if t == 0:
                memory, memory_valid, agent_emb = model.encode(inputs)
                k, v = model.decoder.empty_cache(B, tokens.device, memory.dtype)
                cache.update(
                    memory=memory, memory_valid=memory_valid, agent_emb=agent_emb, k=k, v=v
                )
                prev = torch.full((B, A), model.bos_id, dtype=torch.long, device=tokens.device)
            else:
                prev = tokens[:, :, t - 1]
            logits, cache["k"], cache["v"] = model.decode_step(
                prev,
                t,
                cache["agent_emb"],
                cache["memory"],
                cache["memory_valid"],
                cache["k"],
                cache["v"],
                inputs.start_valid[:, :A],
            )
            return logits

        return cached

    def full(t: int, tokens: torch.Tensor, token_valid: torch.Tensor) -> torch.Tensor:
        logits, _ = model(inputs, tokens, token_valid)
        return logits[:, :, t]

    return full


class CatkTransform:
    """The training loop's `batch_transform`: (model, tokenizer, batch) -> (inputs, targets,
    target_valid), all (B, A, T). The model is put in eval mode for the rollout (no dropout)
    and its mode restored afterwards.

    Freezing: on the first call (``cfg.freeze``) every parameter outside ``cfg.trainable`` gets
    ``requires_grad=False``. The loop built its optimizer before, but AdamW skips parameters
    whose gradient is None (weight decay included), so frozen parameters stay bit-identical
    to the loaded checkpoint; this keeps CAT-K a pure batch transform of the shared loop.
    """

    def __init__(self, cfg: CatkConfig | None = None) -> None:
        self.cfg = cfg or CatkConfig()
        self.last: CatkRollout | None = None
        self.frozen: tuple[int, int] | None = None

    def __call__(
        self, model: Any, tokenizer: Any, batch: dict[str, Any]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        from motionlm.model import ModelInputs

        for key in ("future_xy", "future_valid", "start_xy", "start_heading", "prev_xy"):
            if key not in batch:
                raise CatkError(f"catk: batch has no field {key!r} (needs stack_windows output)")
        if self.cfg.freeze and self.frozen is None:
            self.frozen = freeze_for_catk(getattr(model, "module", model), self.cfg)
        device = next(model.parameters()).device
        fxy = _tensor(batch["future_xy"], device).float()  # (B, A, T, 2)
        A = fxy.shape[1]
        fvalid = _tensor(batch["future_valid"], device).bool()
        start = StartState(
            xy=_tensor(batch["start_xy"], device).float()[:, :A],
            heading=_tensor(batch["start_heading"], device).float()[:, :A],
            prev_xy=_tensor(batch["prev_xy"], device).float()[:, :A],
        )
        if "start_valid" in batch:
            fvalid = fvalid & _tensor(batch["start_valid"], device).bool()[:, :A, None]
        inputs = ModelInputs.from_batch(batch, device)
        was_training = model.training
        model.eval()
        try:
            roll = catk_rollout(
                model_step_logits(model, inputs), tokenizer, start, fxy, fvalid, self.cfg.top_k
            )
        finally:
            model.train(was_training)
        self.last = roll
        return roll.inputs, roll.targets, roll.valid


def batch_transform_for(train_cfg: Any) -> CatkTransform | None:
    """The CAT-K transform a `TrainConfig` asks for (``catk=True``, ``catk_top_k``), else None.

    train(cfg, data, out, init=..., mode="finetune", batch_transform=batch_transform_for(cfg))
    """
    if not getattr(train_cfg, "catk", False):
        return None
    return CatkTransform(CatkConfig(top_k=int(getattr(train_cfg, "catk_top_k", 32))))
