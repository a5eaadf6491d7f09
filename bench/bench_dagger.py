"""DAgger cost: expert label time per visited state, and its share of a round's rollout time.

    python -m bench.bench_dagger            # full: highway-v0 with 30 vehicles, 3 episodes
    python -m bench.bench_dagger --quick    # 1 short episode

A label is the ego's expert continuation from the visited state (`Expert.continuation`: a
deepcopy of the simulator after `simplify()`, stepped `label_horizon_s` at 10 Hz). Entries:

- label_ms_per_state at the default 4 s horizon, with the 8 s horizon as the baseline
  (ratio = how much the shorter horizon saves);
- label_share_of_rollout: label time / wall time of plain-DAgger rollouts (beta 0.5, every
  replan state labelled) with a randomly initialised default-size model as the learner
  (16 rollouts per replan; timing does not depend on the weights). The fine-tuning and
  evaluation parts of a round scale with `train_steps` / `eval_episodes` and are reported
  per round in RUN/rounds.json (label_time_s, rollout_s, train_s, eval_s).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def _random_checkpoint(directory: Path) -> Path:
    import torch

    from motionlm.checkpoint import save_pretrained
    from motionlm.features import FeatureConfig
    from motionlm.model import ModelConfig, MotionLM
    from motionlm.tokenizer import build_tokenizer

    torch.manual_seed(0)
    feat = FeatureConfig()
    tok = build_tokenizer({"kind": "verlet"})
    model = MotionLM(ModelConfig.for_features(feat, tok.vocab_size))
    out = directory / "pretrained_model"
    save_pretrained(out, model, tok, feat)
    return out


def run(quick: bool) -> list[dict]:
    from motionlm.agent.policy import load_policy
    from motionlm.sim import Expert, make_env
    from motionlm.train.dagger import DaggerConfig, rollout_episode

    vehicles = 20 if quick else 30
    duration = 6 if quick else 20
    episodes = 1 if quick else 3
    env = make_env("highway", {"vehicles_count": vehicles, "duration": duration})
    env.reset(seed=300000)
    expert = Expert(env)
    for _ in range(20):  # move into traffic a little
        expert.step_env(env)
    times: dict[float, float] = {}
    reps = 3 if quick else 8
    for horizon_s in (4.0, 8.0):
        t0 = time.perf_counter()
        for _ in range(reps):
            expert.continuation(env, round(horizon_s * 10))
        times[horizon_s] = (time.perf_counter() - t0) / reps * 1e3
    out = [
        {
            "name": "label_ms_per_state",
            "value": times[4.0],
            "unit": "ms",
            "goal": None,
            "met": None,
            "baseline": times[8.0],
            "ratio": times[8.0] / times[4.0],
            "config": {"horizon_s": 4.0, "baseline_horizon_s": 8.0, "vehicles": vehicles},
        }
    ]
    cfg = DaggerConfig(
        episodes=episodes, env_overrides={"vehicles_count": vehicles, "duration": duration}
    )
    with tempfile.TemporaryDirectory() as tmp:
        learner = load_policy(str(_random_checkpoint(Path(tmp))), num_rollouts=16)
        label_s = wall_s = 0.0
        states = 0
        for i in range(episodes):
            ep = rollout_episode(env, 300100 + i, learner, expert, cfg, 0.5, 0)
            label_s += ep.label_time_s
            wall_s += ep.wall_s
            states += len(ep.labels)
    env.close()
    out.append(
        {
            "name": "label_share_of_rollout",
            "value": label_s / wall_s,
            "unit": "fraction",
            "goal": None,
            "met": None,
            "baseline": None,
            "ratio": None,
            "config": {
                "episodes": episodes,
                "duration_s": duration,
                "vehicles": vehicles,
                "labelled_states": states,
                "label_ms_per_state_in_rollout": 1e3 * label_s / max(states, 1),
                "learner": "random-init default MotionLM, 16 rollouts / replan",
                "beta": 0.5,
            },
        }
    )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    res = run(args.quick)
    print(json.dumps(res, indent=2, default=lambda x: float(np.asarray(x))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
