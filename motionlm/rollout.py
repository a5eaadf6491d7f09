"""Sampled joint futures of the modeled agents, decoded to waypoints in the window frame.

    gen = torch.Generator(device=model.device).manual_seed(seed)
    pred = predict(model, tokenizer, stack_windows(windows), num_rollouts=16, generator=gen,
                   top_p=0.95)
    pred.xy        # (B, R, A, T, 2) window frame, metres
    modes = aggregate_modes(pred.xy[0], pred.agent_valid[0], num_modes=6)

The start state of every modeled agent is its window pose (start_xy, start_heading, prev_xy of
the first A agents), so the tokenizer decodes each rollout from where the agent is now.
The result is `motionlm.runtime.Prediction`, the class the exported runtime returns too (it
lives there because the runtime cannot import torch); it unpacks as (tokens, xy, heading).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from motionlm.model import ModelInputError, ModelInputs, MotionLM
from motionlm.runtime import Prediction

log = logging.getLogger(__name__)


def start_state(batch: Mapping[str, Any], num_modeled: int, num_rollouts: int):
    """The tokenizer StartState of the modeled agents repeated over rollouts: (B, R, A, ...)."""
    from motionlm.tokenizer import StartState

    for key in ("start_xy", "start_heading", "prev_xy"):
        if key not in batch:
            raise ModelInputError(f"predict: batch has no key {key!r}")

    def rep(key: str) -> torch.Tensor:
        v = torch.as_tensor(
            np.asarray(batch[key]) if not torch.is_tensor(batch[key]) else batch[key]
        )
        v = v[:, :num_modeled].to(torch.float32).cpu()  # (B, A, ...)
        return v[:, None].expand(v.shape[0], num_rollouts, *v.shape[1:]).contiguous()

    return StartState(xy=rep("start_xy"), heading=rep("start_heading"), prev_xy=rep("prev_xy"))


def predict(
    model: MotionLM,
    tokenizer: Any,
    batch: Mapping[str, Any],
    num_rollouts: int,
    generator: torch.Generator | Sequence[torch.Generator],
    temperature: float = 1.0,
    top_k: int = 0,
    top_p: float = 1.0,
    use_cache: bool = True,
    num_steps: int | None = None,
) -> Prediction:
    """Sample `num_rollouts` joint futures per scene of a `stack_windows` batch and decode
    them with `tokenizer` -> Prediction in the window frame. `generator` (one, or one per
    scene: `MotionLM.sample`) must live on the model's device; `num_steps` samples only the
    first tokens (shorter plans). Raises ModelInputError if the tokenizer's vocabulary is not
    the model's."""
    cfg = model.cfg
    cfg.check_vocab(tokenizer.vocab_size)
    inputs = ModelInputs.from_batch(dict(batch), model.device)
    tokens = model.sample(
        inputs,
        num_rollouts,
        generator,
        temperature=temperature,
        top_k=top_k,
        top_p=top_p,
        use_cache=use_cache,
        num_steps=num_steps,
    )  # (B, R, A, T)
    tokens = tokens.cpu()
    start = start_state(batch, cfg.num_modeled, num_rollouts)
    with torch.no_grad():
        xy, heading = tokenizer.decode(tokens, start)  # (B, R, A, T, 2), (B, R, A, T)
    agent_valid = inputs.start_valid[:, : cfg.num_modeled].cpu().numpy()
    return Prediction(
        tokens=tokens.numpy().astype(np.int64),
        xy=xy.float().numpy(),
        heading=heading.float().numpy(),
        agent_valid=agent_valid,
    )
