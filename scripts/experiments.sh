#!/usr/bin/env bash
# The results behind the README tables, end to end on the default configuration.
#   bash scripts/experiments.sh [EPISODES]        (EPISODES held-out seeds per policy; default 30)
# Needs data/highway500 (motionlm collect --env highway --scenes 500 --out data/highway500
# --workers 2 --seed 0 --duration 20) and runs/pre500 (motionlm pretrain --data data/highway500
# --out runs/pre500 max_steps=1200 eval_every=400 save_every=400).
set -euo pipefail
EP=${1:-30}
M=.venv/bin/motionlm
export OMP_NUM_THREADS=1
D=data/highway500
R=runs
E=$R/eval$EP
log() { echo "[$(date +%T)] $*"; }
ev() { log "eval $1"; $M eval --model "$2" --episodes "$EP" --seed 100000 --out "$E/$1" --workers 2 >/dev/null; }

[ -d $R/ft500/checkpoints ] || { log finetune; $M finetune --init $R/pre500 --data $D --out $R/ft500 > logs/ft500.log 2>&1; }
ev expert expert
ev constant-velocity constant-velocity
ev pretrained $R/pre500
ev finetuned $R/ft500
log dagger; $M dagger --init $R/ft500 --data $D --rounds 2 --episodes 8 --out $R/dagger500 eval_episodes=$EP eval_workers=2 eval_init=false > logs/dagger500.log 2>&1
log hg-dagger; $M dagger --init $R/ft500 --data $D --rounds 2 --episodes 8 --out $R/hg500 --gate ttc,discrepancy eval_episodes=$EP eval_workers=2 eval_init=false > logs/hg500.log 2>&1
log catk; $M finetune --init $R/pre500 --data $D --out $R/catk500 --catk max_steps=300 > logs/catk500.log 2>&1
ev catk $R/catk500
log open-loop; $M eval --model $R/ft500 --open-loop --data $D --out $E/open_loop_ft --max-windows 300 > logs/ol_ft.log 2>&1
$M eval --model $R/pre500 --open-loop --data $D --out $E/open_loop_pre --max-windows 300 > logs/ol_pre.log 2>&1
log tokenizer; $M tokenizer stats --data $D --max-windows 3000 --json $E/tokenizer_verlet.json > logs/tok_verlet.log 2>&1
log done
