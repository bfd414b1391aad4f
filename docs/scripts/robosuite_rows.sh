#!/usr/bin/env bash
# Two rows judged by code from outside this project (issue 45, item 7): robosuite's TwoArmLift and
# TwoArmHandover, whose success conditions robosuite's authors wrote. One single-task agent per method
# and task, the ten-task recipe (its flags, the same training minutes per method), the test split.
#
#   bash docs/scripts/robosuite_rows.sh collect              # 50 demos per task (seeds 0-...)
#   bash docs/scripts/robosuite_rows.sh train METHOD TASK    # runs/robosuite/METHOD_TASK (--resume when it exists)
#   bash docs/scripts/robosuite_rows.sh eval METHOD TASK     # test split, 25 episodes (WORKERS=2 processes)
#   bash docs/scripts/robosuite_rows.sh table                # docs/results_robosuite.md
#
# TASK: two_arm_lift or two_arm_handover; METHOD: peract2 or mgpp.
set -euo pipefail
MGPP=${MGPP:-.venv/bin/mgpp}
DATA=${DATA:-data/robosuite}
RUNS=${RUNS:-runs/robosuite}
STEPS=${STEPS:-4500}  # the Gaussian method's steps; peract2 gets 1.2x, the same minutes (ten_task.sh)
steps_for() { case $1 in peract2) echo $((STEPS * 6 / 5)) ;; *) echo "$STEPS" ;; esac; }

case ${1:-} in
  collect)
    for t in two_arm_lift two_arm_handover; do
      "$MGPP" collect --task "robosuite_$t" --episodes 50 --out "$DATA/$t" --workers 2
    done ;;
  train)
    method=$2 task=$3 out="$RUNS/${2}_$3"
    resume=(); [ -e "$out/checkpoints/last" ] && resume=(--resume)
    "$MGPP" train --method "$method" --data "$DATA/$task" --steps "$(steps_for "$method")" --colour-swap \
      --save-every 500 --out "$out" --no-progress "${resume[@]}" ;;
  eval)
    "$MGPP" eval --checkpoint "$RUNS/${2}_$3" --task "robosuite_$3" --split test --episodes 25 \
      --workers "${WORKERS:-2}" --no-progress --out "docs/evals/robosuite/${2}_$3" ;;
  table)  # one table per task: a method's row holds one training seed here
    for t in two_arm_lift two_arm_handover; do
      "$MGPP" table docs/evals/robosuite/*_"$t" --out "docs/results_robosuite_$t.md" --title "robosuite $t"
    done ;;
  *) sed -n 2,11p "$0"; exit 2 ;;
esac
