"""Open loop: is the chosen ego plan (mode of 16) faster than the rollouts or the log?

    python scripts/speed_bias.py [RUN] [DATA]    # default runs/ft_v5 on data/highway500

Windows every 4 s of the recorded ego in scenes 440-499 (held out from training), 16 rollouts
with top-p 0.95, the ego's 6 modes as the policy aggregates them; the 2-s speed is the distance
to the fourth token (2 s) over 2 s.
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from motionlm.aggregate import aggregate_modes
from motionlm.checkpoint import load_pretrained
from motionlm.dataset import Dataset
from motionlm.features import make_window, stack_windows
from motionlm.rollout import predict


def main(run: str = "runs/ft_v5", data: str = "data/highway500") -> None:
    torch.set_num_threads(1)
    pre = load_pretrained(run)
    ds = Dataset(data)
    gen = torch.Generator().manual_seed(0)
    rows = []
    for i in range(440, min(500, len(ds))):
        sc = ds[i]
        tr = sc.tracks
        for t0 in range(20, tr.num_steps - 25, 40):
            w = make_window(sc, t0, sc.ego, pre.features)
            if not w.future_valid[0, :4].all():
                continue
            p = predict(pre.model, pre.tokenizer, stack_windows([w]), 16, gen, top_p=0.95)
            ego = np.asarray(p.xy[0])[:, 0]  # (R, T, 2) window frame
            start = np.asarray(w.start_xy[0])
            v_roll = np.linalg.norm(ego[:, 3] - start, axis=-1) / 2.0
            modes = aggregate_modes(ego[:, None].astype(np.float32), w.start_valid[:1], 6)
            v_mode = float(np.linalg.norm(modes.xy[0, 0, 3] - start) / 2.0)
            v_log = float(np.linalg.norm(tr.xy[sc.ego, t0 + 20] - tr.xy[sc.ego, t0]) / 2.0)
            rows.append((v_log, float(v_roll.mean()), v_mode))
    r = np.array(rows)
    se = np.sqrt(len(r))
    print(f"windows {len(r)}")
    print(
        f"mean 2-s speed (m/s): logged {r[:, 0].mean():.2f}, rollouts {r[:, 1].mean():.2f}, "
        f"chosen mode {r[:, 2].mean():.2f}"
    )
    d_mode, d_roll = r[:, 2] - r[:, 1], r[:, 1] - r[:, 0]
    print(f"mode - rollout mean: {d_mode.mean():.2f} +- {d_mode.std() / se:.2f}")
    print(f"rollout mean - logged: {d_roll.mean():.2f} +- {d_roll.std() / se:.2f}")


if __name__ == "__main__":
    main(*sys.argv[1:])
