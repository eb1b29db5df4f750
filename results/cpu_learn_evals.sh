#!/usr/bin/env bash
# Evaluations of a policy that did learn (another session's cpu_learn run, copied so it is not touched).
set -u
cd /work/main
R=experiments/cpu_learn_eval
for args in "train 1 gt" "ood 1 gt" "train 3 gt" "train 1 detector" "ood 1 detector" "ood 2 detector" "ood 3 detector"; do
  set -- $args
  echo "[$(date +%T)] gcrl eval $R --objects $1 --n-objects $2 --mask-source $3 --episodes 50"
  .venv/bin/gcrl eval $R --objects $1 --n-objects $2 --mask-source $3 --episodes 50 --out $R/eval/$1-n$2-$3-sto-50 2>&1 | grep -v "^eval: "
done
echo "[$(date +%T)] done"
