#!/usr/bin/env bash
# The paper's main table on our benchmark (issue 45): ten tasks, one multi-task agent per method, the same
# demos, recipe and training minutes for every method, training seeds, the test split. Every stage resumes when rerun.
#
#   bash docs/scripts/ten_task.sh collect              # 50 demos per task (seeds 0-...), ~25 min on 2 cores
#   bash docs/scripts/ten_task.sh replay               # discretized replay of every demo: the ceiling
#   bash docs/scripts/ten_task.sh train METHOD SEED    # runs/ten_task/METHOD_sSEED (--resume when it exists)
#   bash docs/scripts/ten_task.sh eval METHOD SEED     # test split, 25 episodes per task (WORKERS=2 processes)
#   bash docs/scripts/ten_task.sh table                # docs/results.md from the committed eval files
set -euo pipefail
source "$(dirname "$0")/recipe.sh"  # MGPP, steps_for, train_run, eval_test
DATA=${DATA:-data/ten}
RUNS=${RUNS:-runs/ten_task}
STEPS=${STEPS:-24000}  # the Gaussian methods' optimizer steps per run, ~2,400 per task as the five-task release had
# (peract2: the same minutes, recipe.sh); 12,000 (seed-0 runs on the old demos) gave 5-8% on the dev split
TASKS=(lift_tray push_box dual_push_buttons handover_item handover_item_easy straighten_rope
  sweep_to_dustpan pick_laptop put_bottle_in_fridge take_tray_out_of_oven)
dirs=(); task_flags=()
for t in "${TASKS[@]}"; do dirs+=("$DATA/$t"); task_flags+=(--task "bimanual_$t"); done

case ${1:-} in
  collect)
    for t in "${TASKS[@]}"; do "$MGPP" collect --task "bimanual_$t" --episodes 50 --out "$DATA/$t" --workers 2; done ;;
  replay)
    "$MGPP" replay --data "${dirs[@]}" --out evals/replay_ten --discretize --no-progress ;;
  train)
    train_run "$2" "$STEPS" "$RUNS/${2}_s$3" --seed "$3" --data "${dirs[@]}" ;;
  eval)
    eval_test "$RUNS/${2}_s$3" "docs/evals/ten_task/${2}_s$3" "${task_flags[@]}" ;;
  table)  # rewrites docs/results.md: update the README's results table from it (tests/docs/test_readme.py)
    "$MGPP" table docs/evals/ten_task/* --out docs/results.md --title "Ten tasks, one multi-task agent per method" ;;
  *) sed -n 2,9p "$0"; exit 2 ;;
esac
