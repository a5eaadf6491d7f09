"""Fine-tune a checkpoint on good data + the labels of finished DAgger rounds (no rollouts).

    python scripts/retrain_labels.py --init runs/ft_v5 --data data/highway500 --out runs/dg_v6agg \
        --rounds runs/dg_v6/rounds/000 runs/dg_v6/rounds/001 runs/dg_v6/rounds/002 \
        --steps 800 [--label-share 0.3] [--seed 200000] [KEY=VALUE ...]

Exactly the fine-tuning a DAgger round runs (`motionlm.eval.dagger.finetune_round`: labels
pinned to their labelled states, repeated to `--label-share` of the stream), for re-training
on labels collected earlier, e.g. after a change to the training side (session 6: the label
windows fix) or as `train_from=init` on another aggregate. KEY=VALUE are TrainConfig
overrides (default: the v5 recipe). Prints the checkpoint path.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from motionlm.eval.dagger import DaggerConfig, finetune_round

V5 = ("oversample_interactions=4", "window_start_step=0", "encoder_lr_scale=1.0")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--init", required=True)
    ap.add_argument("--data", required=True, action="append")
    ap.add_argument("--out", required=True)
    ap.add_argument("--rounds", required=True, nargs="+")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--label-share", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=200000)
    ap.add_argument("overrides", nargs="*")
    a = ap.parse_args()
    logging.basicConfig(level=logging.INFO)
    cfg = DaggerConfig(
        train_steps=a.steps,
        seed=a.seed,
        label_share=a.label_share,
        train_overrides=tuple(a.overrides) or V5,
    )
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    data = [Path(d) for d in a.data]
    rounds = [Path(r) for r in a.rounds]
    print(finetune_round(out, a.init, rounds, data[0] if len(data) == 1 else data, cfg))


if __name__ == "__main__":
    main()
