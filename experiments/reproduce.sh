#!/usr/bin/env bash
# Reproduce the README's results table end to end with the default recipe.
#   bash experiments/reproduce.sh [EPISODES]    (held-out seeds per policy; default 100)
# Steps already done (their output exists) are skipped, so a rerun continues where it stopped.
# Wall times on a 2-core CPU: collect ~50 min, pretrain ~9 min, finetune ~5 min, DAgger round
# ~40 min, each 100-seed evaluation 3-8 min.
set -euo pipefail
EP=${1:-100}
M=${MOTIONLM:-.venv/bin/motionlm}
export OMP_NUM_THREADS=1
D=data/highway500
E=runs/eval$EP
log() { echo "[$(date +%T)] $*"; }
ev() { [ -f "$E/$1/metrics.json" ] || { log "eval $1"; $M eval --model "$2" --episodes "$EP" --seed 100000 --out "$E/$1" --workers 2 > /dev/null; }; }
FT="oversample_interactions=4 window_start_step=0 encoder_lr_scale=1.0"

[ -d $D/shards ] || { log collect; $M collect --env highway --scenes 500 --out $D --workers 2 --seed 0 --duration 20; }
$M data verify $D
[ -d runs/pre/checkpoints ] || { log pretrain; $M pretrain --data $D --out runs/pre max_steps=1500 eval_every=500 save_every=500 oversample_interactions=3 features.start_delta=velocity; }
[ -d runs/ft/checkpoints ] || { log finetune; $M finetune --init runs/pre --data $D --out runs/ft max_steps=800 $FT; }
[ -f runs/dagger/rounds/000/DONE ] || { log dagger; $M dagger --init runs/ft --data $D --out runs/dagger --rounds 1 --episodes 40 --beta0 0 seed=340000 top_p=0.5 train_steps=600 eval_episodes=0 'train_overrides=["oversample_interactions=4","window_start_step=0","encoder_lr_scale=1.0"]'; }
DG=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['checkpoint'])" runs/dagger/rounds/000/DONE)

ev expert expert
ev constant-velocity constant-velocity
ev pretrained runs/pre
ev ft runs/ft
ev dagger "$DG"
.venv/bin/python -m experiments.table "$E" expert constant-velocity pretrained ft dagger
