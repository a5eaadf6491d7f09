#!/usr/bin/env bash
# The smoothness table: the BC model with the default tracker and with profile speed control,
# the expert beside them, on held-out seeds of the training condition (highway-v0, 30
# vehicles, 40 s), then where the jerk comes from (10 seeds x 20 s, experiments.jerk_split).
#   bash experiments/smoothness.sh [EPISODES] [SEED]
#     EPISODES: held-out episodes (default 50); SEED: the first seed (default 630000; the
#     profile's horizon and time constant were chosen on seeds 600000-600009)
# Needs runs/ft (experiments/reproduce.sh). Wall time on the 2-core CPU: about 11 min per
# model evaluation of 50 episodes, 2 min per jerk split.
set -euo pipefail
EP=${1:-50}
SEED=${2:-630000}
M=${MOTIONLM:-.venv/bin/motionlm}
PY=${PYTHON:-.venv/bin/python}
export OMP_NUM_THREADS=1
S=runs/smooth
[ -d runs/ft/checkpoints ] || { echo "run experiments/reproduce.sh first (runs/ft)"; exit 1; }
[ -f $S/profile/metrics.json ] || $M eval --model runs/ft --episodes "$EP" --seed "$SEED" \
    --workers 2 --longitudinal profile --baselines expert --out $S/profile
[ -f $S/track/metrics.json ] || $M eval --model runs/ft --episodes "$EP" --seed "$SEED" \
    --workers 2 --out $S/track
for spec in expert expert-plan runs/ft; do
    name=$(basename "$spec")
    [ -f $S/split-$name-track.json ] || $PY -m experiments.jerk_split $S/split-$name-track.json "$spec" --episodes 10
    [ "$spec" = expert ] && continue
    [ -f $S/split-$name-profile.json ] || $PY -m experiments.jerk_split $S/split-$name-profile.json "$spec" --episodes 10 --kwargs '{"longitudinal": "profile"}'
done
$PY - "$S" <<'PY'
import json, sys
from pathlib import Path
s = Path(sys.argv[1])
print("| policy | collision | off-road | progress (m) | hard-brake rate | mean abs jerk (m/s^3) |")
print("|---|---|---|---|---|---|")
for name, f in [("expert", "profile/expert"), ("BC, tracker", "track"), ("BC, profile", "profile")]:
    m = json.loads((s / f / "metrics.json").read_text())
    print(f"| {name} | {m['collision_rate']:.2f} | {m['offroad_rate']:.2f} | {m['progress_m']:.0f} "
          f"| {m['hard_brake_rate']:.2f} | {m['mean_abs_jerk']:.2f} |")
PY
