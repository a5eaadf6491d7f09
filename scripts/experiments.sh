#!/usr/bin/env bash
# The results behind the README tables, end to end on the default configuration.
#   bash scripts/experiments.sh [EPISODES]        (EPISODES held-out seeds per policy; default 30)
#   python scripts/results_table.py runs/v3/eval100   (the closed-loop table)
# (The README's DAgger runs were stopped after round 1 for time; this script runs all three
# rounds, and rounds 0-1 are the same as the README's: beta depends on --rounds, so keep 3.)
# Steps already done (a run directory with checkpoints) are skipped, so a rerun continues.
# Wall times on the 2-core dev machine: collect 50 min, pretrain 9 min, finetune 5 min,
# each DAgger round (12 episodes) 20-25 min under load, CAT-K 5 min, 100-seed evals 3-8 min each.
set -euo pipefail
EP=${1:-30}
M=.venv/bin/motionlm
export OMP_NUM_THREADS=1
D=data/highway500
R=runs/v3
E=$R/eval$EP
mkdir -p logs $R
log() { echo "[$(date +%T)] $*"; }
ev() { [ -f "$E/$1/metrics.json" ] || { log "eval $1"; $M eval --model "$2" --episodes "$EP" --seed 100000 --out "$E/$1" --workers 2 $TP >/dev/null; }; }
# Every row of sessions 1-8 was evaluated with top-p 0.95 (the eval default until session 8;
# now 0.5): the helpers pass it, a row's own --top-p comes later and wins.
TP="--top-p 0.95"
ckpt() { python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['checkpoint'])" "$1/DONE"; }
# Interaction windows (the centre agent brakes >= 3 m/s or moves >= 1.5 m sideways within 3 s)
# are 14-20% of the data; closed-loop safety depends on them, so they are repeated.
OS=oversample_interactions
DAG="--rounds 3 --episodes 12 train_steps=400 eval_episodes=10 eval_workers=1 eval_init=false"

[ -d $D/shards ] || { log collect; $M collect --env highway --scenes 500 --out $D --workers 2 --seed 0 --duration 20; }
[ -d $R/pre/checkpoints ] || { log pretrain; $M pretrain --data $D --out $R/pre max_steps=1500 eval_every=500 save_every=500 $OS=3 > logs/v3_pre.log 2>&1; }
[ -d $R/ft/checkpoints ] || { log finetune; $M finetune --init $R/pre --data $D --out $R/ft max_steps=800 eval_every=400 save_every=400 $OS=4 > logs/v3_ft.log 2>&1; }
[ -f $R/dagger/rounds/002/DONE ] || { log dagger; $M dagger --init $R/ft --data $D --out $R/dagger --beta0 0.5 $DAG "train_overrides=[\"$OS=4\"]" > logs/v3_dagger.log 2>&1; }
[ -f $R/hg/rounds/002/DONE ] || { log hg-dagger; $M dagger --init $R/ft --data $D --out $R/hg --gate ttc,discrepancy $DAG "train_overrides=[\"$OS=4\"]" > logs/v3_hg.log 2>&1; }
[ -d $R/catk/checkpoints ] || { log catk; $M finetune --init $R/pre --data $D --out $R/catk --catk max_steps=300 > logs/v3_catk.log 2>&1; }

# Every policy on the same held-out seeds with the same evaluator.
ev expert expert
ev constant-velocity constant-velocity
ev pretrained $R/pre
ev finetuned $R/ft
for r in 0 1 2; do ev dagger-r$r "$(ckpt $R/dagger/rounds/00$r)"; done
for r in 0 1 2; do ev hg-r$r "$(ckpt $R/hg/rounds/00$r)"; done
ev catk $R/catk
[ -f $E/open_loop_ft/open_loop.json ] || { log open-loop; $M eval --model $R/ft --open-loop --data $D --out $E/open_loop_ft --max-windows 300 > logs/v3_ol_ft.log 2>&1; }
[ -f $E/tokenizer_verlet.json ] || { log tokenizer; $M tokenizer stats --data $D --max-windows 3000 --json $E/tokenizer_verlet.json > logs/v3_tok.log 2>&1; }
# Session 3 rows of the README (SESSION3=1 bash scripts/experiments.sh 100): BC with windows
# from the first second and encoder lr 1.0 (v4), + denser data, HG-DAgger from v4 continuing
# from the previous round vs retraining --init on the aggregate (train_from=init).
if [ "${SESSION3:-0}" = 1 ]; then
  V4="oversample_interactions=4 window_start_step=0 encoder_lr_scale=1.0"
  TO='train_overrides=["oversample_interactions=4","window_start_step=0","encoder_lr_scale=1.0"]'
  HG="--rounds 3 --episodes 12 --gate ttc,discrepancy train_steps=400 eval_episodes=10 eval_workers=2 eval_init=false"
  [ -d data/dense300/shards ] || { log collect dense; $M collect --env highway --scenes 300 --out data/dense300 --workers 2 --seed 400000 --duration 40 --env-config vehicles_density=2; }
  [ -d runs/ft_v4/checkpoints ] || { log ft_v4; $M finetune --init $R/pre --data $D --out runs/ft_v4 max_steps=800 $V4 > logs/ft_v4.log 2>&1; }
  [ -d runs/ft_d1/checkpoints ] || { log ft_d1; $M finetune --init $R/pre --data $D --data data/dense300 --out runs/ft_d1 max_steps=1500 eval_every=1500 save_every=500 $V4 > logs/ft_d1.log 2>&1; }
  [ -f runs/hg_v4/rounds/002/DONE ] || { log hg_v4; $M dagger --init runs/ft_v4 --data $D --out runs/hg_v4 $HG "$TO" > logs/hg_v4.log 2>&1; }
  [ -f runs/hg_v5/rounds/002/DONE ] || { log hg_v5; $M dagger --init runs/ft_v4 --data $D --out runs/hg_v5 $HG train_from=init "$TO" > logs/hg_v5.log 2>&1; }
  ev finetuned-v4 runs/ft_v4
  ev finetuned-d1 runs/ft_d1
  for r in 0 1 2; do ev hg-v4-r$r "$(ckpt runs/hg_v4/rounds/00$r)"; done
  for r in 1 2; do ev hg-v5-r$r "$(ckpt runs/hg_v5/rounds/00$r)"; done
fi
# Session 4 rows (SESSION4=1 bash scripts/experiments.sh 100): the same checkpoints with other
# plan choices (greedy tokens; `checked` = the most likely mode of the rollouts that do not run
# into another car within 3 s), BC with the loss weighted toward the executed first tokens, and
# HG-DAgger whose rollouts drive greedily.
if [ "${SESSION4:-0}" = 1 ]; then
  V4="oversample_interactions=4 window_start_step=0 encoder_lr_scale=1.0"
  TO='train_overrides=["oversample_interactions=4","window_start_step=0","encoder_lr_scale=1.0"]'
  HG="--rounds 2 --episodes 12 --gate ttc,discrepancy train_steps=400 eval_episodes=10 eval_workers=1 eval_init=false"
  evx() { local n=$1 m=$2; shift 2; [ -f "$E/$n/metrics.json" ] || { log "eval $n"; $M eval --model "$m" --episodes "$EP" --seed 100000 --out "$E/$n" --workers 2 $TP "$@" >/dev/null; }; }
  [ -d runs/ft_sw1/checkpoints ] || { log ft_sw1; $M finetune --init $R/pre --data $D --out runs/ft_sw1 max_steps=800 $V4 step_weight_halflife_s=1.0 > logs/ft_sw1.log 2>&1; }
  [ -f runs/hg_g1/rounds/001/DONE ] || { log hg_g1; $M dagger --init runs/ft_v4 --data $D --out runs/hg_g1 $HG plan_choice=greedy "$TO" > logs/hg_g1.log 2>&1; }
  H0="$(ckpt runs/hg_v4/rounds/000)"
  evx hg-v4-r0-greedy "$H0" --plan-choice greedy
  evx hg-v4-r0-checked "$H0" --plan-choice checked
  evx finetuned-v4-greedy runs/ft_v4 --plan-choice greedy
  evx finetuned-v4-checked runs/ft_v4 --plan-choice checked
  evx finetuned-sw1 runs/ft_sw1
  evx finetuned-sw1-greedy runs/ft_sw1 --plan-choice greedy
  for r in 0 1; do evx hg-g1-r$r-greedy "$(ckpt runs/hg_g1/rounds/00$r)" --plan-choice greedy; done
  # The map-kind fix (FeatureConfig.map_kinds=one_hot): pretrain, BC and one HG-DAgger round again.
  [ -d runs/pre_v5/checkpoints ] || { log pre_v5; $M pretrain --data $D --out runs/pre_v5 max_steps=1500 eval_every=500 save_every=500 oversample_interactions=3 > logs/pre_v5.log 2>&1; }
  [ -d runs/ft_v5/checkpoints ] || { log ft_v5; $M finetune --init runs/pre_v5 --data $D --out runs/ft_v5 max_steps=800 $V4 > logs/ft_v5.log 2>&1; }
  [ -f runs/hg_v6/rounds/000/DONE ] || { log hg_v6; $M dagger --init runs/ft_v5 --data $D --out runs/hg_v6 --rounds 1 --episodes 12 --gate ttc,discrepancy train_steps=400 eval_episodes=10 eval_workers=1 eval_init=false "$TO" > logs/hg_v6.log 2>&1; }
  evx finetuned-v5 runs/ft_v5
  evx finetuned-v5-greedy runs/ft_v5 --plan-choice greedy
  evx hg-v6-r0 "$(ckpt runs/hg_v6/rounds/000)"
  evx hg-v6-r0-greedy "$(ckpt runs/hg_v6/rounds/000)" --plan-choice greedy
  # Run-to-run variance: HG-DAgger round 0 of runs/hg_v4 again with training seed 1 (same labels).
  [ -f runs/hg_v4s1/rounds/000/DONE ] || { log hg_v4s1; $M dagger --init runs/ft_v4 --data $D --out runs/hg_v4s1 --rounds 1 --episodes 12 --gate ttc,discrepancy train_steps=400 eval_episodes=10 eval_workers=1 eval_init=false 'train_overrides=["oversample_interactions=4","window_start_step=0","encoder_lr_scale=1.0","seed=1"]' > logs/hg_v4s1.log 2>&1; }
  evx hg-v4s1-r0 "$(ckpt runs/hg_v4s1/rounds/000)"
  evx hg-v4s1-r0-greedy "$(ckpt runs/hg_v4s1/rounds/000)" --plan-choice greedy
  [ -f runs/hg_v4s2/rounds/000/DONE ] || { log hg_v4s2; $M dagger --init runs/ft_v4 --data $D --out runs/hg_v4s2 --rounds 1 --episodes 12 --gate ttc,discrepancy train_steps=400 eval_episodes=10 eval_workers=1 eval_init=false 'train_overrides=["oversample_interactions=4","window_start_step=0","encoder_lr_scale=1.0","seed=2"]' > logs/hg_v4s2.log 2>&1; }
  evx hg-v4s2-r0 "$(ckpt runs/hg_v4s2/rounds/000)"
  evx hg-v4s2-r0-greedy "$(ckpt runs/hg_v4s2/rounds/000)" --plan-choice greedy
fi
# Session 5 rows (SESSION5=1 ...): the BC row's run-to-run spread: the v5 fine-tuning recipe
# again with training seeds 1 and 2 (same data, same pretrained init), and with the dense scenes.
if [ "${SESSION5:-0}" = 1 ]; then
  [ -d data/dense300/shards ] || { log collect dense; $M collect --env highway --scenes 300 --out data/dense300 --workers 2 --seed 400000 --duration 40 --env-config vehicles_density=2; }
  [ -d runs/pre_v5/checkpoints ] || { log pre_v5; $M pretrain --data $D --out runs/pre_v5 max_steps=1500 eval_every=500 save_every=500 oversample_interactions=3 > logs/pre_v5.log 2>&1; }
  V4="oversample_interactions=4 window_start_step=0 encoder_lr_scale=1.0"
  evx() { local n=$1 m=$2; shift 2; [ -f "$E/$n/metrics.json" ] || { log "eval $n"; $M eval --model "$m" --episodes "$EP" --seed 100000 --out "$E/$n" --workers 2 $TP "$@" >/dev/null; }; }
  for s in 1 2; do
    [ -d runs/ft_v5s$s/checkpoints ] || { log ft_v5s$s; $M finetune --init runs/pre_v5 --data $D --out runs/ft_v5s$s max_steps=800 $V4 seed=$s > logs/ft_v5s$s.log 2>&1; }
    evx finetuned-v5s$s runs/ft_v5s$s
  done
  # The dense-traffic scenes added to the fine-tuning data (data/dense300, as in the SESSION3
  # block), as session 3's ft_d1 but from the map-fixed pretraining: seeds 0 and 1.
  for s in 0 1; do
    [ -d runs/ft_v5d$s/checkpoints ] || { log ft_v5d$s; $M finetune --init runs/pre_v5 --data $D --data data/dense300 --out runs/ft_v5d$s max_steps=800 $V4 seed=$s > logs/ft_v5d$s.log 2>&1; }
    evx finetuned-v5d$s runs/ft_v5d$s
  done
fi
# Session 6 rows (SESSION6=1 ...): the pipeline's ceiling (the expert's own plans through the
# plan interface, raw and tokenised), the int8 export in the loop, DAgger / HG-DAgger at 40
# rollout episodes a round from BC v5.
if [ "${SESSION6:-0}" = 1 ]; then
  [ -d runs/pre_v5/checkpoints ] || { log pre_v5; $M pretrain --data $D --out runs/pre_v5 max_steps=1500 eval_every=500 save_every=500 oversample_interactions=3 > logs/pre_v5.log 2>&1; }
  V4="oversample_interactions=4 window_start_step=0 encoder_lr_scale=1.0"
  [ -d runs/ft_v5/checkpoints ] || { log ft_v5; $M finetune --init runs/pre_v5 --data $D --out runs/ft_v5 max_steps=800 $V4 > logs/ft_v5.log 2>&1; }
  evx() { local n=$1 m=$2; shift 2; [ -f "$E/$n/metrics.json" ] || { log "eval $n"; $M eval --model "$m" --episodes "$EP" --seed 100000 --out "$E/$n" --workers 2 $TP "$@" >/dev/null; }; }
  evx expert-plan expert-plan
  evx expert-tokens expert-tokens
  [ -f runs/ft_v5_onnx/export.json ] || $M export --model runs/ft_v5 --format onnx --out runs/ft_v5_onnx
  [ -f runs/ft_v5_int8/export.json ] || $M export --model runs/ft_v5 --format onnx --quantize int8 --out runs/ft_v5_int8
  evx finetuned-v5-onnx-5tok runs/ft_v5_onnx --plan-tokens 5
  evx finetuned-v5-int8-5tok runs/ft_v5_int8 --plan-tokens 5
  TO='train_overrides=["oversample_interactions=4","window_start_step=0","encoder_lr_scale=1.0"]'
  [ -f runs/dg_v6/rounds/002/DONE ] || { log dg_v6; $M dagger --init runs/ft_v5 --data $D --out runs/dg_v6 --rounds 3 --episodes 40 --beta0 0.5 train_steps=600 eval_episodes=10 eval_workers=1 eval_init=false "$TO" > logs/dg_v6.log 2>&1; }
  [ -f runs/hg_v7/rounds/002/DONE ] || { log hg_v7; $M dagger --init runs/ft_v5 --data $D --out runs/hg_v7 --rounds 3 --episodes 40 --gate ttc,discrepancy gate.ttc_threshold=4.0 train_steps=600 eval_episodes=10 eval_workers=1 eval_init=false "$TO" > logs/hg_v7.log 2>&1; }
  # (The README's rounds 0-2 were trained before the label-window fix of this session; a fresh
  # run of this block trains every round with it, so its rounds 0-2 will differ.)
  # A fourth round, run after the label-window fix (rounds may grow on a finished run).
  [ -f runs/dg_v6/rounds/003/DONE ] || { log dg_v6 r3; $M dagger --init runs/ft_v5 --data $D --out runs/dg_v6 --rounds 4 --episodes 40 --beta0 0.5 train_steps=600 eval_episodes=10 eval_workers=1 eval_init=false "$TO" > logs/dg_v6_r3.log 2>&1; }
  for r in 0 1 2 3; do
    if [ -f runs/dg_v6/rounds/00$r/DONE ]; then evx dagger-v6-r$r "$(ckpt runs/dg_v6/rounds/00$r)"; fi
    if [ -f runs/hg_v7/rounds/00$r/DONE ]; then evx hg-v7-r$r "$(ckpt runs/hg_v7/rounds/00$r)"; fi
  done
  # The label-window fix: DAgger v6's round-0 labels and its whole aggregate, retrained from BC v5.
  RL=".venv/bin/python scripts/retrain_labels.py --init runs/ft_v5 --data $D"
  [ -d runs/dg_v6fix/train/checkpoints ] || $RL --out runs/dg_v6fix --rounds runs/dg_v6/rounds/000 --steps 600 > logs/dg_v6fix.log 2>&1
  evx dagger-v6-r0-fixed runs/dg_v6fix/train/checkpoints/000600
  [ -d runs/dg_v6agg/train/checkpoints ] || $RL --out runs/dg_v6agg --rounds runs/dg_v6/rounds/00{0,1,2} --steps 800 > logs/dg_v6agg.log 2>&1
  evx dagger-v6-aggregate-fixed runs/dg_v6agg/train/checkpoints/000800
fi
# Session 7 rows (SESSION7=1 ...): DAgger with the label-window fix from round 0 (the dg_v6
# command on a fresh run directory), the v5 recipe with 2.7x the training steps (pre-training
# 4000, fine-tuning 2400 steps: does the small budget limit closed-loop driving?) and DAgger
# from it, plans decoded from the current velocity (eval flag, then trained so from the start).
if [ "${SESSION7:-0}" = 1 ]; then
  V4="oversample_interactions=4 window_start_step=0 encoder_lr_scale=1.0"
  TO='train_overrides=["oversample_interactions=4","window_start_step=0","encoder_lr_scale=1.0"]'
  evx() { local n=$1 m=$2; shift 2; [ -f "$E/$n/metrics.json" ] || { log "eval $n"; $M eval --model "$m" --episodes "$EP" --seed 100000 --out "$E/$n" --workers 2 $TP "$@" >/dev/null; }; }
  [ -d runs/pre_v5/checkpoints ] || { log pre_v5; $M pretrain --data $D --out runs/pre_v5 max_steps=1500 eval_every=500 save_every=500 oversample_interactions=3 > logs/pre_v5.log 2>&1; }
  [ -d runs/ft_v5/checkpoints ] || { log ft_v5; $M finetune --init runs/pre_v5 --data $D --out runs/ft_v5 max_steps=800 $V4 > logs/ft_v5.log 2>&1; }
  evx finetuned-v5 runs/ft_v5
  evx finetuned-v5-vstart runs/ft_v5 --plan-start velocity
  evx finetuned-v5-5tok runs/ft_v5 --plan-tokens 5
  evx finetuned-v5-3tok runs/ft_v5 --plan-tokens 3
  [ -f runs/dg_v8/rounds/002/DONE ] || { log dg_v8; $M dagger --init runs/ft_v5 --data $D --out runs/dg_v8 --rounds 3 --episodes 40 --beta0 0.5 train_steps=600 eval_episodes=10 eval_workers=1 eval_init=false "$TO" > logs/dg_v8.log 2>&1; }
  for r in 0 1 2; do evx dagger-v8-r$r "$(ckpt runs/dg_v8/rounds/00$r)"; done
  [ -d runs/pre_v5L/checkpoints ] || { log pre_v5L; $M pretrain --data $D --out runs/pre_v5L max_steps=4000 eval_every=1000 save_every=1000 oversample_interactions=3 > logs/pre_v5L.log 2>&1; }
  [ -d runs/ft_v5L/checkpoints ] || { log ft_v5L; $M finetune --init runs/pre_v5L --data $D --out runs/ft_v5L max_steps=2400 eval_every=800 save_every=800 $V4 > logs/ft_v5L.log 2>&1; }
  evx finetuned-v5L runs/ft_v5L
  # DAgger from the longer-trained BC (the v8 command with --init runs/ft_v5L; the README's
  # run was stopped after round 0 for time).
  [ -f runs/dg_v9/rounds/002/DONE ] || { log dg_v9; $M dagger --init runs/ft_v5L --data $D --out runs/dg_v9 --rounds 3 --episodes 40 --beta0 0.5 train_steps=600 eval_episodes=10 eval_workers=1 eval_init=false "$TO" > logs/dg_v9.log 2>&1; }
  for r in 0 1 2; do if [ -f runs/dg_v9/rounds/00$r/DONE ]; then evx dagger-v9-r$r "$(ckpt runs/dg_v9/rounds/00$r)"; fi; done
  # Tokens relative to the current velocity from pre-training on (features.start_delta).
  [ -d runs/pre_v7/checkpoints ] || { log pre_v7; $M pretrain --data $D --out runs/pre_v7 max_steps=1500 eval_every=500 save_every=500 oversample_interactions=3 features.start_delta=velocity > logs/pre_v7.log 2>&1; }
  [ -d runs/ft_v7/checkpoints ] || { log ft_v7; $M finetune --init runs/pre_v7 --data $D --out runs/ft_v7 max_steps=800 $V4 > logs/ft_v7.log 2>&1; }
  evx finetuned-v7 runs/ft_v7
  [ -d runs/ft_v7s1/checkpoints ] || { log ft_v7s1; $M finetune --init runs/pre_v7 --data $D --out runs/ft_v7s1 max_steps=800 $V4 seed=1 > logs/ft_v7s1.log 2>&1; }
  evx finetuned-v7s1 runs/ft_v7s1
  [ -f runs/ft_v7_int8/export.json ] || $M export --model runs/ft_v7 --format onnx --quantize int8 --out runs/ft_v7_int8
  evx finetuned-v7-5tok runs/ft_v7 --plan-tokens 5
  evx finetuned-v7-int8-5tok runs/ft_v7_int8 --plan-tokens 5
  # DAgger from BC v7 (the README's run was stopped after round 1 for time; a fresh run of
  # this block trains all three rounds).
  [ -f runs/dg_v10/rounds/002/DONE ] || { log dg_v10; $M dagger --init runs/ft_v7 --data $D --out runs/dg_v10 --rounds 3 --episodes 40 --beta0 0.5 train_steps=600 eval_episodes=10 eval_workers=1 eval_init=false "$TO" > logs/dg_v10.log 2>&1; }
  for r in 0 1 2; do if [ -f runs/dg_v10/rounds/00$r/DONE ]; then evx dagger-v10-r$r "$(ckpt runs/dg_v10/rounds/00$r)"; fi; done
fi
# Session 8 rows (SESSION8=1, after SESSION7's runs exist): decoder-only int8 (the export
# code since session 8; the session-7 int8 row above was encoder + decoder int8), DAgger v10
# round 2, decoding with top-p 0.5, the checked planner, a weight average of rounds 1 + 2,
# and DAgger from BC v7 with training seed 1 (a 2-round run: its round 1 has beta 0.25, not
# 0.33, so its rollouts differ from dg_v10's too). A fresh run of this block reruns the
# session-7 int8 row with today's decoder-only export.
if [ "${SESSION8:-0}" = 1 ]; then
  TO0='train_overrides=["oversample_interactions=4","window_start_step=0","encoder_lr_scale=1.0"]'
  TO1='train_overrides=["oversample_interactions=4","window_start_step=0","encoder_lr_scale=1.0","seed=1"]'
  evx() { local n=$1 m=$2; shift 2; [ -f "$E/$n/metrics.json" ] || { log "eval $n"; $M eval --model "$m" --episodes "$EP" --seed 100000 --out "$E/$n" --workers 2 $TP "$@" >/dev/null; }; }
  [ -f runs/ft_v7_int8dec/export.json ] || $M export --model runs/ft_v7 --format onnx --quantize int8 --check-data $D --out runs/ft_v7_int8dec
  evx finetuned-v7-int8dec-5tok runs/ft_v7_int8dec --plan-tokens 5
  # the nucleus sweep (eval default since session 8: 0.5)
  for tp in 07 05 03 015; do evx finetuned-v7-topp$tp runs/ft_v7 --top-p "${tp:0:1}.${tp:1}"; done
  evx finetuned-v7-greedy runs/ft_v7 --plan-choice greedy
  for tp in 05 03; do evx finetuned-v7s1-topp$tp runs/ft_v7s1 --top-p "0.${tp:1}"; evx finetuned-v5-topp$tp runs/ft_v5 --top-p "0.${tp:1}"; done
  evx pretrained-v7 runs/pre_v7
  evx pretrained-v7-topp05 runs/pre_v7 --top-p 0.5
  R1="$(ckpt runs/dg_v10/rounds/001)" R2="$(ckpt runs/dg_v10/rounds/002)"
  evx dagger-v10-r1-checked "$R1" --plan-choice checked
  evx dagger-v10-r1-checked-topp05 "$R1" --plan-choice checked --top-p 0.5
  evx dagger-v10-r1-topp05 "$R1" --top-p 0.5
  evx dagger-v10-r1-topp03 "$R1" --top-p 0.3
  [ -f runs/soup_v10_r12/model.safetensors ] || .venv/bin/python scripts/average_weights.py runs/soup_v10_r12 "$R1" "$R2"
  evx dagger-v10-soup-r12 runs/soup_v10_r12
  # round 0 is dg_v10's (copied: trained with seed 0), round 1 is trained with seed 1
  [ -d runs/dg_v10s1/rounds/000 ] || { mkdir -p runs/dg_v10s1/rounds && cp -r runs/dg_v10/rounds/000 runs/dg_v10s1/rounds/; }
  [ -f runs/dg_v10s1/rounds/001/DONE ] || { log dg_v10s1; $M dagger --init runs/ft_v7 --data $D --out runs/dg_v10s1 --rounds 2 --episodes 40 --beta0 0.5 train_steps=600 eval_episodes=10 eval_workers=1 eval_init=false "$TO1" > logs/dg_v10s1.log 2>&1; }
  evx dagger-v10s1-r1 "$(ckpt runs/dg_v10s1/rounds/001)"
  evx dagger-v10s1-r1-topp05 "$(ckpt runs/dg_v10s1/rounds/001)" --top-p 0.5
  evx dagger-v10-r0-topp05 "$(ckpt runs/dg_v10/rounds/000)" --top-p 0.5
  # DAgger whose rollouts (and round evaluations) sample at top-p 0.5, as evaluated
  [ -f runs/dg_v11/rounds/001/DONE ] || { log dg_v11; $M dagger --init runs/ft_v7 --data $D --out runs/dg_v11 --rounds 2 --episodes 40 --beta0 0.5 train_steps=600 eval_episodes=10 eval_workers=1 eval_init=false top_p=0.5 "$TO0" > logs/dg_v11.log 2>&1; }
  for r in 0 1; do evx dagger-v11-r$r "$(ckpt runs/dg_v11/rounds/00$r)" --top-p 0.5; done
  # 100 held-out seeds at the default top-p 0.5 (`python scripts/results_table.py
  # runs/v3/eval100`): seeds 100000-100049 are the rows above, 100050-100099 here, merged.
  # (with EPISODES=50 only: the first halves are the 50-seed rows)
  E100=runs/v3/eval100
  [ "$EP" = 50 ] && for n in expert constant-velocity; do [ -f $E100/$n/metrics.json ] || $M eval --model $n --episodes 100 --seed 100000 --out $E100/$n --workers 2 >/dev/null; done
  h2() { local n=$1 m=$2; [ -f "$E100/half2/$n/metrics.json" ] || $M eval --model "$m" --episodes 50 --seed 100050 --out "$E100/half2/$n" --workers 2 >/dev/null; [ -f "$E100/$n/metrics.json" ] || .venv/bin/python scripts/merge_evals.py "$E100/$n" "$E/$n" "$E100/half2/$n"; }
  if [ "$EP" = 50 ]; then h2 finetuned-v7-topp05 runs/ft_v7; h2 dagger-v10-r1-topp05 "$R1"; h2 pretrained-v7-topp05 runs/pre_v7; fi
  # BC v7 at its own best nucleus (0.3), 100 seeds (h2 runs the default; this half needs the flag)
  if [ "$EP" = 50 ]; then
    [ -f $E100/half2/finetuned-v7-topp03/metrics.json ] || $M eval --model runs/ft_v7 --episodes 50 --seed 100050 --out $E100/half2/finetuned-v7-topp03 --workers 2 --top-p 0.3 >/dev/null
    [ -f $E100/finetuned-v7-topp03/metrics.json ] || .venv/bin/python scripts/merge_evals.py $E100/finetuned-v7-topp03 $E/finetuned-v7-topp03 $E100/half2/finetuned-v7-topp03
  fi
fi
# Session 9 rows (SESSION9=1, after SESSION8's runs exist; evaluated at the default top-p 0.5).
# BC v7 in the collection's NPC mix (`--mix default`) vs highway-env's stock cars; BC with
# stock-traffic scenes; DAgger-style labels collected by a driver that never brakes.
if [ "${SESSION9:-0}" = 1 ]; then
  TP=""
  evx() { local n=$1 m=$2; shift 2; [ -f "$E/$n/metrics.json" ] || { log "eval $n"; $M eval --model "$m" --episodes "$EP" --seed 100000 --out "$E/$n" --workers 2 $TP "$@" >/dev/null; }; }
  V4="oversample_interactions=4 window_start_step=0 encoder_lr_scale=1.0"
  TO0='train_overrides=["oversample_interactions=4","window_start_step=0","encoder_lr_scale=1.0"]'
  E9=runs/v3/eval${EP}mix
  for n in expert finetuned-v7-topp05; do m=expert; [ $n = expert ] || m=runs/ft_v7; [ -f $E9/$n/metrics.json ] || $M eval --model $m --episodes "$EP" --seed 100000 --out $E9/$n --workers 2 --mix default >/dev/null; done
  [ -d data/stock300/shards ] || { log collect stock300; $M collect --env highway --scenes 300 --out data/stock300 --workers 2 --seed 500000 --duration 40 --mix none; }
  [ -d runs/ft_v12/checkpoints ] || { log ft_v12; $M finetune --init runs/pre_v7 --data $D --data data/stock300 --out runs/ft_v12 max_steps=800 $V4 > logs/ft_v12.log 2>&1; }
  [ -d runs/ft_v12s/checkpoints ] || { log ft_v12s; $M finetune --init runs/pre_v7 --data data/stock300 --out runs/ft_v12s max_steps=800 $V4 > logs/ft_v12s.log 2>&1; }
  evx finetuned-v12-topp05 runs/ft_v12
  evx finetuned-v12s-topp05 runs/ft_v12s
  [ -f runs/dg_cv12/rounds/000/DONE ] || { log dg_cv12; $M dagger --init runs/ft_v7 --data $D --out runs/dg_cv12 --rounds 1 --episodes 60 --beta0 0 seed=300000 rollout_policy=constant-velocity train_steps=600 eval_episodes=0 "$TO0" > logs/dg_cv12.log 2>&1; }
  CV="$(ckpt runs/dg_cv12/rounds/000)"
  evx cv-labels-v12 "$CV"
  evx cv-labels-v12-checked "$CV" --plan-choice checked
  # retrains of BC v7 on label sets (DAgger's fine-tuning, no rollouts; train_from=init)
  rt() { local out=$1 steps=$2; shift 2; [ -d $out/train/checkpoints ] || { log "$out"; .venv/bin/python scripts/retrain_labels.py --init runs/ft_v7 --data $D --out $out --steps $steps "$@" > logs/$(basename $out).log 2>&1; }; }
  rt runs/cv12_share05 600 --rounds runs/dg_cv12/rounds/000 --label-share 0.5 --seed 300000
  evx cv-labels-v12-share05 runs/cv12_share05/train/checkpoints/000600
  V10="runs/dg_v10/rounds/000 runs/dg_v10/rounds/001"
  rt runs/agg_cv12_v10 800 --rounds runs/dg_cv12/rounds/000 $V10
  evx agg-cv12-v10 runs/agg_cv12_v10/train/checkpoints/000800
  # labels of the constant-velocity-labelled model's own rollouts (top-p 0.5, no training)
  [ -f runs/dg_cv12_l1/rounds/000/DONE ] || { log dg_cv12_l1; $M dagger --init "$CV" --data $D --out runs/dg_cv12_l1 --rounds 1 --episodes 40 --beta0 0 seed=310000 top_p=0.5 train_steps=0 eval_episodes=0 "$TO0" > logs/dg_cv12_l1.log 2>&1; }
  rt runs/agg_cv12_l1 800 --rounds runs/dg_cv12/rounds/000 runs/dg_cv12_l1/rounds/000 --seed 310000
  evx agg-cv12-l1 runs/agg_cv12_l1/train/checkpoints/000800
  rt runs/agg_cv12_l1_v10 800 --rounds runs/dg_cv12/rounds/000 runs/dg_cv12_l1/rounds/000 $V10 --seed 310000
  evx agg-cv12-l1-v10 runs/agg_cv12_l1_v10/train/checkpoints/000800
  # DART-style rollouts: the expert with OU acceleration noise; and a CV / expert mixture
  [ -f runs/dg_pe12/rounds/000/DONE ] || { log dg_pe12; $M dagger --init runs/ft_v7 --data $D --out runs/dg_pe12 --rounds 1 --episodes 60 --beta0 0 seed=320000 rollout_policy=perturbed-expert train_steps=600 eval_episodes=0 "$TO0" > logs/dg_pe12.log 2>&1; }
  evx pe-labels-v12 "$(ckpt runs/dg_pe12/rounds/000)"
  [ -f runs/dg_cvmix12/rounds/000/DONE ] || { log dg_cvmix12; $M dagger --init runs/ft_v7 --data $D --out runs/dg_cvmix12 --rounds 1 --episodes 60 --beta0 0.5 seed=330000 rollout_policy=constant-velocity train_steps=600 eval_episodes=0 "$TO0" > logs/dg_cvmix12.log 2>&1; }
  evx cvmix-labels-v12 "$(ckpt runs/dg_cvmix12/rounds/000)"
  # the constant-velocity labels with the ego's past dropped from half the windows / 2000 steps
  rt runs/cv12_hd05 600 --rounds runs/dg_cv12/rounds/000 --seed 300000 oversample_interactions=4 window_start_step=0 encoder_lr_scale=1.0 ego_history_dropout=0.5
  evx cv-labels-v12-hd05 runs/cv12_hd05/train/checkpoints/000600
  rt runs/cv12_long 2000 --rounds runs/dg_cv12/rounds/000 --seed 300000
  evx cv-labels-v12-long runs/cv12_long/train/checkpoints/002000
  if [ "$EP" = 50 ]; then
    E100=runs/v3/eval100
    [ -f $E100/half2/pe-labels-v12/metrics.json ] || $M eval --model "$(ckpt runs/dg_pe12/rounds/000)" --episodes 50 --seed 100050 --out $E100/half2/pe-labels-v12 --workers 2 >/dev/null
    [ -f $E100/pe-labels-v12/metrics.json ] || .venv/bin/python scripts/merge_evals.py $E100/pe-labels-v12 $E/pe-labels-v12 $E100/half2/pe-labels-v12
    evx pe-labels-v12-topp03 "$(ckpt runs/dg_pe12/rounds/000)" --top-p 0.3
    [ -f $E100/half2/pe-labels-v12-topp03/metrics.json ] || $M eval --model "$(ckpt runs/dg_pe12/rounds/000)" --episodes 50 --seed 100050 --out $E100/half2/pe-labels-v12-topp03 --workers 2 --top-p 0.3 >/dev/null
    [ -f $E100/pe-labels-v12-topp03/metrics.json ] || .venv/bin/python scripts/merge_evals.py $E100/pe-labels-v12-topp03 $E/pe-labels-v12-topp03 $E100/half2/pe-labels-v12-topp03
  fi
fi
# Session 10 rows (SESSION10=1; 100 seeds at the default top-p 0.5): explicit lead features
# (v13: model.lane_features=false, the code of that commit) and lead + lane features (v14),
# each pretrained from scratch with the v7 recipe and fine-tuned with v4's; probes first.
if [ "${SESSION10:-0}" = 1 ]; then
  E100=runs/v3/eval100
  ev100() { local n=$1 m=$2; shift 2; [ -f "$E100/$n/metrics.json" ] || { log "eval $n"; $M eval --model "$m" --episodes 100 --seed 100000 --out "$E100/$n" --workers 2 "$@" >/dev/null; }; }
  V4="oversample_interactions=4 window_start_step=0 encoder_lr_scale=1.0"
  TO0='train_overrides=["oversample_interactions=4","window_start_step=0","encoder_lr_scale=1.0"]'
  PRE="max_steps=1500 eval_every=500 save_every=500 oversample_interactions=3 features.start_delta=velocity"
  [ -d runs/pre_v13/checkpoints ] || { log pre_v13; $M pretrain --data $D --out runs/pre_v13 $PRE model.lane_features=false > logs/pre_v13.log 2>&1; }
  [ -d runs/ft_v13/checkpoints ] || { log ft_v13; $M finetune --init runs/pre_v13 --data $D --out runs/ft_v13 max_steps=800 $V4 > logs/ft_v13.log 2>&1; }
  [ -d runs/ft_v13s1/checkpoints ] || { log ft_v13s1; $M finetune --init runs/pre_v13 --data $D --out runs/ft_v13s1 max_steps=800 $V4 seed=1 > logs/ft_v13s1.log 2>&1; }
  [ -d runs/pre_v14/checkpoints ] || { log pre_v14; $M pretrain --data $D --out runs/pre_v14 $PRE > logs/pre_v14.log 2>&1; }
  [ -d runs/ft_v14/checkpoints ] || { log ft_v14; $M finetune --init runs/pre_v14 --data $D --out runs/ft_v14 max_steps=800 $V4 > logs/ft_v14.log 2>&1; }
  .venv/bin/python scripts/gap_probe.py runs/ft_v7 runs/pre_v13 runs/ft_v13 runs/ft_v14 > logs/gap_probe_s10.txt
  .venv/bin/python scripts/lane_probe.py runs/ft_v13 runs/ft_v14 > logs/lane_probe_s10.txt
  ev100 pretrained-v13-topp05 runs/pre_v13
  ev100 finetuned-v13-topp05 runs/ft_v13
  ev100 pretrained-v14-topp05 runs/pre_v14
  ev100 finetuned-v14-topp05 runs/ft_v14
  [ -f "$E/finetuned-v13s1-topp05/metrics.json" ] || $M eval --model runs/ft_v13s1 --episodes "$EP" --seed 100000 --out "$E/finetuned-v13s1-topp05" --workers 2 >/dev/null
  # ChauffeurNet trajectory perturbation on v14; one DAgger round (the learner drives, beta 0)
  [ -d runs/ft_v15/checkpoints ] || { log ft_v15; $M finetune --init runs/pre_v14 --data $D --out runs/ft_v15 max_steps=800 $V4 ego_perturb=0.3 > logs/ft_v15.log 2>&1; }
  .venv/bin/python scripts/lane_probe.py runs/ft_v15 >> logs/lane_probe_s10.txt
  ev100 finetuned-v15-topp05 runs/ft_v15
  [ -d runs/ft_v16/checkpoints ] || { log ft_v16; $M finetune --init runs/pre_v14 --data $D --out runs/ft_v16 max_steps=800 $V4 ego_perturb=0.6 > logs/ft_v16.log 2>&1; }
  .venv/bin/python scripts/lane_probe.py runs/ft_v16 >> logs/lane_probe_s10.txt
  ev100 finetuned-v16-topp05 runs/ft_v16
  [ -f runs/dg_v14/rounds/000/DONE ] || { log dg_v14; $M dagger --init runs/ft_v14 --data $D --out runs/dg_v14 --rounds 1 --episodes 40 --beta0 0 seed=340000 top_p=0.5 train_steps=600 eval_episodes=0 "$TO0" > logs/dg_v14.log 2>&1; }
  ev100 dagger-v14-r0-topp05 "$(ckpt runs/dg_v14/rounds/000)"
  # 100 more seeds for the expert and BC v14
  for n in expert finetuned-v14-topp05; do m=expert; [ $n = expert ] || m=runs/ft_v14; [ -f runs/v3/eval100b/$n/metrics.json ] || $M eval --model $m --episodes 100 --seed 100100 --out runs/v3/eval100b/$n --workers 2 >/dev/null; done
fi
log done
