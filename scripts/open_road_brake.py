"""Open-road braking: does a model slow down with no car ahead, and more so when the ego's
history is exactly constant speed (the signature of constant-velocity rollouts)?

    python scripts/open_road_brake.py CKPT [CKPT ...]

Ego windows of data/highway500 scenes 440-499 (every third scene, t0 = 6 / 12 / 18 s) with no
car ahead within 60 m in the ego's lane; 32 rollouts each (top-p 1, generator seed 0); the
2-s speed change (speed over 1.5-2 s minus the current speed) with the logged history and
with the ego's history replaced by constant velocity. The expert does not brake on an open
road; session 9 found that labels collected by a constant-velocity driver teach it to.
"""

import dataclasses
import sys

import numpy as np
import torch
from gap_probe import open_road_windows

from motionlm.checkpoint import load_pretrained
from motionlm.features import stack_windows
from motionlm.rollout import predict

torch.set_num_threads(1)
pres = {ck: load_pretrained(ck) for ck in sys.argv[1:]}
f = next(iter(pres.values())).features
wins = open_road_windows("data/highway500", f)
print(len(wins), "open-road ego windows")


def const_hist(w):
    af = w.agent_feat.copy()
    H = af.shape[1]
    v = af[0, -1, 4:6]
    for k in range(H):
        af[0, k, 0:2] = af[0, -1, 0:2] - v * (H - 1 - k) * f.dt
        af[0, k, 2:4] = af[0, -1, 2:4]
        af[0, k, 4:6] = v
    return dataclasses.replace(w, agent_feat=af)


for ck, pre in pres.items():
    res = []
    for w in wins:
        v0 = float(np.linalg.norm(w.agent_feat[0, -1, 4:6]))
        r = []
        for ww in (w, const_hist(w)):
            g = torch.Generator().manual_seed(0)
            pred = predict(pre.model, pre.tokenizer, stack_windows([ww]), 32, g, top_p=1.0)
            xy = np.asarray(pred.xy[0][:, 0])
            r.append(float((np.linalg.norm(xy[:, 3] - xy[:, 2], axis=-1) / 0.5).mean() - v0))
        res.append(r)
    res = np.asarray(res)
    print(
        f"{ck[-45:]:45s} 2-s speed change, logged history {res[:, 0].mean():+.2f}, exactly constant history {res[:, 1].mean():+.2f} (share braking > 1 m/s: {(res[:, 0] < -1).mean():.2f} vs {(res[:, 1] < -1).mean():.2f})"
    )
