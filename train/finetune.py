"""Fine-tuning runs: a pre-trained model trained further on good driving.

    from motionlm.train.finetune import finetune
    result = finetune("runs/pre", "data/highway", "runs/ft", overrides=["lr=1e-4"])
    result = finetune("runs/pre", "data/highway", "runs/ft", catk=True)     # closed loop

    torchrun --nproc_per_node 2 -m motionlm.train.finetune --init runs/pre --data ... --out ...

The model, tokenizer and feature config come from the checkpoint (strictly loaded; a dataset
whose dt differs is refused). Windows are centred on "good" agents only, as the config key
`good_driving` (`motionlm.selection.GoodDrivingConfig`) selects them: by default ("auto") the
driver label in `good_labels` and never crashed / off road in simulated scenes, and in real
logs (every driver "logged") the log rules: a vehicle that drives smoothly, never overlaps
another box and stays on a lane (`good_driving.mode=rules|label` forces one), the loss is on the centre agent (slot 0, the
policy) unless `loss_agents=all`, at the lower fine-tuning lr (default 3e-4; the encoder at
`encoder_lr_scale` of it, `freeze_encoder=true` freezes it instead). The config resolves as
pre-training's does (`motionlm.train.pretrain.resolve_config`) over `finetune_base`. The
command line is `motionlm finetune` (motionlm/cli/finetune.py).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from motionlm.train.pretrain import resolve_config


def finetune_base(catk: bool = False):
    """The defaults a fine-tuning run's config starts from (before any file or override)."""
    from motionlm.train.loop import TrainConfig

    base = TrainConfig.finetune_defaults()
    if catk:
        # CAT-K's fine-tuning settings: lr 5e-5, no label smoothing (see motionlm.train.catk).
        base = replace(base, catk=True, lr=5e-5, label_smoothing=0.0)
    return base


def finetune(
    init: str | os.PathLike,
    data: str | os.PathLike | Sequence[str | os.PathLike],
    out: str | os.PathLike,
    config_file: str | os.PathLike | None = None,
    overrides: Sequence[str] = (),
    resume: bool = False,
    catk: bool = False,
):
    """Fine-tune the checkpoint `init` (a run, step or pretrained_model dir) into run `out`."""
    from motionlm.train.loop import train

    cfg = resolve_config(finetune_base(catk), config_file, overrides, Path(out), resume, "finetune")
    return train(cfg, data, out, init=init, resume=resume, mode="finetune")
