#!/usr/bin/env bash
# The condition-suite table: BC on the stock recipe, BC continued on a covering collection, one
# DAgger round on reckless drivers, one on the roundabout and a run from it on dense and
# reckless traffic, each scored on the default suite with the checked
# planner and its fallback, the expert and constant velocity beside them, and each paired
# seed by seed with BC (--compare ft).
#   bash experiments/conditions.sh [EPISODES] [CONDITIONS] [SEED]
#     EPISODES: held-out seeds per condition (default 100)
#     CONDITIONS: comma list of the default suite's conditions to score (default: all nine)
#     SEED: the first episode's seed (default 910000, the suite's own; the 100-seed tables of
#       docs/results.md use ranges no run had studied: 920000, 930000, 940000)
# Needs the stock recipe's data/highway500 and runs/pre, runs/ft (experiments/reproduce.sh).
# Steps already done (their output exists) are skipped and a suite evaluation keeps its
# finished cells, so a rerun continues where it stopped. Wall times on the 2-core CPU, shared
# with other jobs: collection 7-45 min, fine-tuning 7-11 min, the DAgger rounds 10-23 min.
set -euo pipefail
EP=${1:-100}
COND=${2:-}
SEED=${3:-910000}
M=${MOTIONLM:-.venv/bin/motionlm}
export OMP_NUM_THREADS=1
D=data/highway500
C=data/cover240
S=runs/suite$EP-$SEED
log() { echo "[$(date +%T)] $*"; }

[ -d runs/ft/checkpoints ] || { echo "run experiments/reproduce.sh first (runs/ft)"; exit 1; }
[ -d $C/shards ] || { log collect; $M collect --suite cover --scenes 240 --out $C --workers 2 --seed 0; }
$M data verify $C
# BC on the covering data: the stock BC fine-tuned on the stock data plus the covering scenes.
[ -d runs/ft-cover/checkpoints ] || { log finetune; $M finetune --init runs/ft --data $D --data $C --out runs/ft-cover max_steps=300 warmup_steps=20 eval_every=150 save_every=150; }
# One DAgger round from BC on reckless drivers, the learner driving (beta 0) with the checked
# planner and its fallback, as it is evaluated below (docs/results.md, "Reckless drivers").
CHECK=(--plan-choice checked --check-brake 6 --check-braking-others)
R=runs/dagger-reckless
[ -f $R/rounds/000/DONE ] || { log dagger; $M dagger --init runs/ft --data $D --suite default --conditions reckless-mix --out $R --rounds 1 --episodes 30 --beta0 0 seed=357000 top_p=0.5 num_rollouts=16 plan_choice=checked check_brake=6 check_braking_others=true train_steps=600 label_share=0.4 eval_episodes=0 --rollout-workers 2; }
DG=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['checkpoint'])" $R/rounds/000/DONE)
ln -sfn "$(cd "$(dirname "$DG")" && pwd)/$(basename "$DG")" $R-r0
$M dagger-probe $R --data $D --out $R/probe

# A DAgger round from BC on the roundabout, then a run from it on dense and reckless traffic that
# keeps the roundabout labels (docs/results.md, "The roundabout").
RB=runs/dagger-roundabout
[ -f $RB/rounds/000/DONE ] || { log dagger roundabout; $M dagger --init runs/ft --data $D --suite default --conditions roundabout --out $RB --rounds 1 --episodes 60 --beta0 0 seed=360000 top_p=0.5 num_rollouts=16 plan_choice=checked check_brake=6 check_braking_others=true train_steps=600 label_share=0.5 eval_episodes=0 --rollout-workers 2; }
ln -sfn "$PWD/$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['checkpoint'])" $RB/rounds/000/DONE)" $RB-r0
MX=runs/dagger-mix
[ -f $MX/rounds/000/DONE ] || { log dagger dense+reckless; $M dagger --init $RB-r0 --data $D --suite default --conditions density-2,reckless-mix --out $MX --rounds 1 --episodes 30 --beta0 0 seed=361000 top_p=0.5 num_rollouts=16 plan_choice=checked check_brake=6 check_braking_others=true train_steps=600 label_share=0.5 eval_episodes=0 "prior_labels=[\"$RB/rounds/000\"]" --rollout-workers 2; }
ln -sfn "$PWD/$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['checkpoint'])" $MX/rounds/000/DONE)" $MX-r0

CF=()
[ -n "$COND" ] && CF=(--conditions "$COND")
log suite
$M eval --suite default "${CF[@]}" --model $MX-r0 \
    --baselines constant-velocity,runs/ft,runs/ft-cover,$R-r0,$RB-r0 \
    "${CHECK[@]}" --compare ft --episodes "$EP" --seed "$SEED" --out "$S" --workers 2
