"""Open loop on DAgger labels: does a model brake where the expert's relabel brakes?

    python scripts/label_fit.py ROUND_DIR MODEL [MODEL ...]

ROUND_DIR is a DAgger round (runs/dg_v6/rounds/001): its labelled states were visited by that
round's learner, so they are held out for the checkpoints of earlier rounds and for BC. For
each labelled state the model samples 16 rollouts (top-p 0.95), and the ego's most likely mode
(as the closed-loop policy chooses it) is compared with the expert's continuation: the speed
change over the first 0.5 s (the part the ego executes) and over 2 s (also the mean of the 16
rollouts, and the mode of their first 5 tokens, as `--plan-tokens 5` chooses it), on all labels and on the labels where the expert slows by more than 2 m/s within
2 s ("braking labels"). Run on a round's own labels it measures the fit instead.
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from motionlm.aggregate import aggregate_modes
from motionlm.checkpoint import load_pretrained
from motionlm.eval.dagger import LabelledWindows
from motionlm.features import make_window, stack_windows
from motionlm.rollout import predict


def speed_change(start_xy: np.ndarray, prev_xy: np.ndarray, xy: np.ndarray, k: int) -> float:
    """Mean speed over token k minus the speed over the token before t0 (m/s, token 0.5 s)."""
    v0 = np.linalg.norm(start_xy - prev_xy) / 0.5
    pts = np.concatenate([start_xy[None], xy[:k]])
    return float(np.linalg.norm(pts[-1] - pts[-2]) / 0.5 - v0)


def main(round_dir: str, *models: str) -> None:
    torch.set_num_threads(1)
    pres = {m: load_pretrained(m) for m in models}
    f = next(iter(pres.values())).features
    lw = LabelledWindows(round_dir, f.history_steps)
    idx = np.arange(0, len(lw), max(1, len(lw) // 300))  # ~300 labels
    gen = torch.Generator().manual_seed(0)
    rows: dict[str, list[tuple[float, ...]]] = {m: [] for m in models}
    for j in idx:
        sc = lw[int(j)]
        w = make_window(sc, f.history_steps, sc.ego, f)
        if not w.future_valid[0, :4].all():
            continue
        lab = w.future_xy[0]  # (T, 2) the expert's continuation, window frame
        s, p = w.start_xy[0], w.prev_xy[0]
        l1, l4 = speed_change(s, p, lab, 1), speed_change(s, p, lab, 4)
        batch = stack_windows([w])
        for m, pre in pres.items():
            pred = predict(pre.model, pre.tokenizer, batch, 16, gen, top_p=0.95)
            ego = np.asarray(pred.xy[0])[:, :1]  # (R, 1, T, 2)
            mode = aggregate_modes(ego.astype(np.float32), w.start_valid[:1], 6).xy[0, 0]
            # the mode of the first 5 tokens only (what `--plan-tokens 5` aggregates)
            mode5 = aggregate_modes(ego[:, :, :5].astype(np.float32), w.start_valid[:1], 6)
            roll = np.mean([speed_change(s, p, e[0], 4) for e in ego])
            roll1 = np.mean([speed_change(s, p, e[0], 1) for e in ego])
            rows[m].append(
                (
                    l1,
                    l4,
                    speed_change(s, p, mode, 1),
                    speed_change(s, p, mode, 4),
                    float(roll),
                    float(roll1),
                    speed_change(s, p, mode5.xy[0, 0], 1),
                    speed_change(s, p, mode5.xy[0, 0], 4),
                )
            )
    for m, r in rows.items():
        a = np.array(r)
        brake = a[:, 1] < -2.0
        print(f"{m}: {len(a)} labels, {int(brake.sum())} braking")
        for name, sel in (("all", np.ones(len(a), bool)), ("braking", brake)):
            if sel.any():
                x = a[sel]
                print(
                    f"  {name:8s} dv 0.5 s expert {x[:, 0].mean():+.2f} model {x[:, 2].mean():+.2f}"
                    f" | dv 2 s expert {x[:, 1].mean():+.2f} model {x[:, 3].mean():+.2f}"
                    f" (rollout mean {x[:, 4].mean():+.2f}) m/s"
                )
                print(
                    f"  {'':8s} rollout mean dv 0.5 s {x[:, 5].mean():+.2f}; mode of 5 tokens"
                    f" dv 0.5 s {x[:, 6].mean():+.2f}, 2 s {x[:, 7].mean():+.2f} m/s"
                )


if __name__ == "__main__":
    main(*sys.argv[1:])
