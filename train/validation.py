"""Held-out validation during training: teacher-forced NLL / accuracy on fixed batches and
sampled minADE / minFDE of the centre agent against constant velocity.

    nll, roll = val_batches(val_index, val_data, tokenizer, cfg, features)   # once per run
    metrics = validate(model, tokenizer, nll, roll, cfg, features, device, step)
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from motionlm.device import autocast
from motionlm.features import WINDOW_FIELDS, FeatureConfig
from motionlm.train.data import WindowData, WindowIndex, encode_batch
from motionlm.train.step import centre_weight, model_inputs, to_device, token_loss

if TYPE_CHECKING:
    from motionlm.train.loop import TrainConfig


def constant_velocity(batch: dict[str, torch.Tensor], T: int, token_dt: float) -> torch.Tensor:
    """(B, A, T, 2) constant-velocity futures of the modeled agents from start / prev position."""
    A = batch["future_xy"].shape[1]
    start = batch["start_xy"][:, :A].double()
    step = start - batch["prev_xy"][:, :A].double()  # displacement per token step
    k = torch.arange(1, T + 1, dtype=torch.float64)
    return (start[:, :, None] + step[:, :, None] * k[None, None, :, None]).float()


@torch.no_grad()
def validate(
    model: torch.nn.Module,
    tokenizer: Any,
    batches: list[dict[str, torch.Tensor]],
    rollout_batches: list[dict[str, torch.Tensor]],
    cfg: TrainConfig,
    features: FeatureConfig,
    device: torch.device,
    step: int,
) -> dict[str, float]:
    """Teacher-forced NLL / accuracy, and minADE/minFDE @ horizon of K aggregated modes."""
    was_training = model.training
    model.eval()
    out: dict[str, float] = {}
    tot = cnt = cor = 0.0
    c_tot = c_cnt = 0.0
    for b in batches:
        b = to_device(b, device)
        with autocast(device):
            logits, _ = model(model_inputs(b, device), b["tokens"], b["token_valid"])
        s, n, c = token_loss(logits, b["tokens"], b["token_valid"])
        tot, cnt, cor = tot + float(s), cnt + float(n), cor + float(c)
        B, A = b["tokens"].shape[:2]
        cs, cn, _ = token_loss(logits, b["tokens"], b["token_valid"], centre_weight(B, A, device))
        c_tot, c_cnt = c_tot + float(cs), c_cnt + float(cn)
    if cnt:
        out.update(val_nll=tot / cnt, val_acc=cor / cnt, val_nll_centre=c_tot / max(c_cnt, 1.0))
    if rollout_batches:
        out.update(_rollout_metrics(model, tokenizer, rollout_batches, cfg, features, device, step))
    model.train(was_training)
    return out


def _rollout_metrics(
    model: torch.nn.Module,
    tokenizer: Any,
    batches: list[dict[str, torch.Tensor]],
    cfg: TrainConfig,
    features: FeatureConfig,
    device: torch.device,
    step: int,
) -> dict[str, float]:
    from motionlm.aggregate import aggregate_modes
    from motionlm.rollout import predict

    gen = torch.Generator(device=device).manual_seed(cfg.seed * 7919 + 17)
    ade, fde, cv_ade, cv_fde = [], [], [], []
    T = features.future_tokens
    for b in batches:
        np_batch = {k: v.numpy() for k, v in b.items() if k in WINDOW_FIELDS}
        with autocast(device):
            pred = predict(model, tokenizer, np_batch, cfg.val_rollouts, gen, top_p=cfg.val_top_p)
        xy = torch.as_tensor(pred.xy).float().cpu()[:, :, 0]  # (B, R, T, 2) centre agent
        gt = b["future_xy"][:, 0].float()  # (B, T, 2)
        for i in range(xy.shape[0]):
            modes = aggregate_modes(
                xy[i][:, None].numpy(), np.ones(1, bool), num_modes=cfg.val_modes
            )
            mxy = torch.as_tensor(modes.xy[:, 0]).float()  # (K, T, 2)
            d = torch.linalg.norm(mxy - gt[i][None], dim=-1)  # (K, T)
            keep = torch.as_tensor(modes.prob) > 0
            d = d[keep] if bool(keep.any()) else d
            ade.append(float(d.mean(-1).min()))
            fde.append(float(d[:, -1].min()))
        cv = constant_velocity(b, T, features.token_dt)[:, 0]  # (B, T, 2)
        dcv = torch.linalg.norm(cv - gt, dim=-1)
        cv_ade += dcv.mean(-1).tolist()
        cv_fde += dcv[:, -1].tolist()
    h = T * features.token_dt
    return {
        f"minADE@{h:g}s": float(np.mean(ade)),
        f"minFDE@{h:g}s": float(np.mean(fde)),
        f"cv_ADE@{h:g}s": float(np.mean(cv_ade)),
        f"cv_FDE@{h:g}s": float(np.mean(cv_fde)),
        "val_rollout_windows": float(len(ade)),
    }


def val_batches(
    index: WindowIndex,
    data: WindowData,
    tokenizer: Any,
    cfg: TrainConfig,
    features: FeatureConfig,
) -> tuple[list[dict], list[dict]]:
    """Fixed held-out batches: a seeded subset for NLL and full-horizon centre windows for ADE."""
    if len(index) == 0:
        return [], []
    g = torch.Generator().manual_seed(cfg.seed + 12345)
    order = torch.randperm(len(index), generator=g).numpy()
    nll_rows = order[: cfg.val_windows]
    bs = max(cfg.batch_size, 1)
    nll = []
    for lo in range(0, len(nll_rows), bs):
        b = data[nll_rows[lo : lo + bs].tolist()]
        if "tokens" not in b:
            encode_batch(tokenizer, b, features.num_modeled)
        nll.append(b)
    roll: list[dict] = []
    if cfg.val_rollout_windows > 0:
        picked: list[int] = []
        for lo in range(0, len(order), bs):
            rows = order[lo : lo + bs].tolist()
            full = data.windows(rows)["future_valid"][:, 0].all(-1)
            picked += [r for r, ok in zip(rows, full) if ok]
            if len(picked) >= cfg.val_rollout_windows:
                break
        picked = picked[: cfg.val_rollout_windows]
        rb = max(1, min(bs, 16))
        roll = [data[picked[lo : lo + rb]] for lo in range(0, len(picked), rb)]
    return nll, roll
