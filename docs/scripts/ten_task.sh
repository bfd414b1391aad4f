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
MGPP=${MGPP:-.venv/bin/mgpp}
DATA=${DATA:-data/ten}
RUNS=${RUNS:-runs/ten_task}
# Optimizer steps per run: the same training minutes for every method. peract2's step costs ~0.8x the
# Gaussian methods' (docs/training.md, "Step time": 0.47 s against 0.57-0.60 s), so it gets 1.2x the steps.
STEPS=${STEPS:-12000}
steps_for() { case $1 in peract2) echo $((STEPS * 6 / 5)) ;; *) echo "$STEPS" ;; esac; }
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
    method=$2 seed=$3 out="$RUNS/${2}_s$3"
    resume=(); [ -e "$out/checkpoints/last" ] && resume=(--resume)
    "$MGPP" train --method "$method" --seed "$seed" --data "${dirs[@]}" --steps "$(steps_for "$method")" --colour-swap \
      --save-every 500 --out "$out" --no-progress "${resume[@]}" ;;
  eval)
    "$MGPP" eval --checkpoint "$RUNS/${2}_s$3" "${task_flags[@]}" --split test --episodes 25 --workers "${WORKERS:-2}" \
      --no-progress --out "docs/evals/ten_task/${2}_s$3" ;;
  table)  # rewrites docs/results.md: update the README's results table from it (tests/docs/test_readme.py)
    "$MGPP" table docs/evals/ten_task/* --out docs/results.md --title "Ten tasks, one multi-task agent per method" ;;
  *) sed -n 2,9p "$0"; exit 2 ;;
esac
