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
source "$(dirname "$0")/recipe.sh"  # MGPP, steps_for, train_run, eval_test
DATA=${DATA:-data/robosuite}
RUNS=${RUNS:-runs/robosuite}
STEPS=${STEPS:-4500}  # the Gaussian method's optimizer steps per run (peract2: the same minutes, recipe.sh)

case ${1:-} in
  collect)
    for t in two_arm_lift two_arm_handover; do
      "$MGPP" collect --task "robosuite_$t" --episodes 50 --out "$DATA/$t" --workers 2
    done ;;
  train)
    train_run "$2" "$STEPS" "$RUNS/${2}_$3" --data "$DATA/$3" ;;
  eval)
    eval_test "$RUNS/${2}_$3" "docs/evals/robosuite/${2}_$3" --task "robosuite_$3" ;;
  table)  # one table per task: a method's row holds one training seed here
    for t in two_arm_lift two_arm_handover; do
      "$MGPP" table docs/evals/robosuite/*_"$t" --out "docs/results_robosuite_$t.md" --title "robosuite $t"
    done ;;
  *) sed -n 2,11p "$0"; exit 2 ;;
esac
