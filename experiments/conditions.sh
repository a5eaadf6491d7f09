#!/usr/bin/env bash
# The condition suite table: BC on the stock recipe, BC on a covering collection, a DAgger
# round driven on the suite's conditions, each scored on the default suite with the expert and
# constant velocity beside them.
#   bash experiments/conditions.sh [EPISODES]   (held-out seeds per condition; default 100)
# Needs the stock recipe's data/highway500 and runs/pre, runs/ft (experiments/reproduce.sh).
# Steps already done (their output exists) are skipped, so a rerun continues where it stopped
# (an interrupted suite evaluation keeps its finished cells).
set -euo pipefail
EP=${1:-100}
M=${MOTIONLM:-.venv/bin/motionlm}
export OMP_NUM_THREADS=1
D=data/highway500
C=data/cover240
S=runs/suite$EP
log() { echo "[$(date +%T)] $*"; }

[ -d runs/ft/checkpoints ] || { echo "run experiments/reproduce.sh first (runs/ft)"; exit 1; }
[ -d $C/shards ] || { log collect; $M collect --suite cover --scenes 240 --out $C --workers 2 --seed 0; }
$M data verify $C
[ -d runs/ft-cover/checkpoints ] || { log finetune; $M finetune --init runs/pre --data $D --data $C --out runs/ft-cover max_steps=800; }
[ -f runs/dagger-suite/rounds/000/DONE ] || { log dagger; $M dagger --init runs/ft-cover --data $D --data $C --suite default --out runs/dagger-suite --rounds 1 --episodes 36 --beta0 0 seed=350000 top_p=0.5 train_steps=600 eval_episodes=0 --rollout-workers 2; }
DG=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['checkpoint'])" runs/dagger-suite/rounds/000/DONE)

for m in runs/ft runs/ft-cover "$DG"; do
  log "suite $m"
  $M eval --suite default --model "$m" --baselines expert,constant-velocity --episodes "$EP" --out "$S/$(basename "$(dirname "$(dirname "$m")")")-$(basename "$m")" --workers 2 > /dev/null
done
