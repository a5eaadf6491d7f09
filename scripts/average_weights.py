"""Average the weights of checkpoints of one model (a "soup"), e.g. two DAgger rounds.

    python scripts/average_weights.py OUT CKPT [CKPT ...]

All checkpoints must share the model config, tokenizer and features (the first one's are
written with the mean of the floating-point tensors). Session 8: DAgger v10 rounds 1 + 2 ->
0.44 collision / 0.04 off-road (round 1 0.26 / 0.18, round 2 0.44 / 0.24); not a win.
"""

from __future__ import annotations

import sys

import torch

from motionlm.checkpoint import load_pretrained, save_pretrained


def main() -> None:
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    out, paths = sys.argv[1], sys.argv[2:]
    pres = [load_pretrained(p) for p in paths]
    first = pres[0]
    for p, pre in zip(paths[1:], pres[1:]):
        if pre.model_cfg != first.model_cfg or pre.tokenizer.to_dict() != first.tokenizer.to_dict():
            raise SystemExit(f"{p}: model config or tokenizer differs from {paths[0]}")
        if pre.features != first.features:
            raise SystemExit(f"{p}: feature config differs from {paths[0]}")
    states = [pre.model.state_dict() for pre in pres]
    avg = {
        k: torch.stack([s[k].float() for s in states]).mean(0).to(v.dtype)
        if v.is_floating_point()
        else v
        for k, v in states[0].items()
    }
    first.model.load_state_dict(avg)
    print(save_pretrained(out, first.model, first.tokenizer, first.features))


if __name__ == "__main__":
    main()
