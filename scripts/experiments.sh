#!/usr/bin/env bash
# The results behind the README tables, end to end on the default configuration.
#   bash scripts/experiments.sh [EPISODES]        (EPISODES held-out seeds per policy; default 30)
#   python scripts/results_table.py runs/eval30   (the closed-loop table)
# Steps already done (a run directory with checkpoints) are skipped, so a rerun continues.
set -euo pipefail
EP=${1:-30}
M=.venv/bin/motionlm
export OMP_NUM_THREADS=1
D=data/highway500
R=runs
E=$R/eval$EP
mkdir -p logs
log() { echo "[$(date +%T)] $*"; }
ev() { [ -f "$E/$1/metrics.json" ] || { log "eval $1"; $M eval --model "$2" --episodes "$EP" --seed 100000 --out "$E/$1" --workers 2 >/dev/null; }; }
ckpt() { python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['checkpoint'])" "$1/DONE"; }

[ -d $D/shards ] || { log collect; $M collect --env highway --scenes 500 --out $D --workers 2 --seed 0 --duration 20; }
[ -d $R/pre500/checkpoints ] || { log pretrain; $M pretrain --data $D --out $R/pre500 max_steps=1200 eval_every=400 save_every=400 > logs/pre500.log 2>&1; }
[ -d $R/ft500/checkpoints ] || { log finetune; $M finetune --init $R/pre500 --data $D --out $R/ft500 > logs/ft500.log 2>&1; }
[ -f $R/dagger500/rounds/001/DONE ] || { log dagger; $M dagger --init $R/ft500 --data $D --rounds 2 --episodes 8 --out $R/dagger500 eval_episodes=$EP eval_workers=2 eval_init=false > logs/dagger500.log 2>&1; }
[ -f $R/hg500/rounds/001/DONE ] || { log hg-dagger; $M dagger --init $R/ft500 --data $D --rounds 2 --episodes 8 --out $R/hg500 --gate ttc,discrepancy eval_episodes=$EP eval_workers=2 eval_init=false > logs/hg500.log 2>&1; }
[ -d $R/catk500/checkpoints ] || { log catk; $M finetune --init $R/pre500 --data $D --out $R/catk500 --catk max_steps=300 > logs/catk500.log 2>&1; }

# Every policy on the same held-out seeds with the same evaluator.
ev expert expert
ev constant-velocity constant-velocity
ev pretrained $R/pre500
ev finetuned $R/ft500
ev dagger-r0 "$(ckpt $R/dagger500/rounds/000)"
ev dagger-r1 "$(ckpt $R/dagger500/rounds/001)"
ev hg-r0 "$(ckpt $R/hg500/rounds/000)"
ev hg-r1 "$(ckpt $R/hg500/rounds/001)"
ev catk $R/catk500
[ -f $E/open_loop_ft/open_loop.json ] || { log open-loop; $M eval --model $R/ft500 --open-loop --data $D --out $E/open_loop_ft --max-windows 300 > logs/ol_ft.log 2>&1; }
[ -f $E/tokenizer_verlet.json ] || { log tokenizer; $M tokenizer stats --data $D --max-windows 3000 --json $E/tokenizer_verlet.json > logs/tok_verlet.log 2>&1; }
log done
