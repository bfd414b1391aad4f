#!/usr/bin/env bash
# The paper's ablation (Table 2) on our benchmark (issue 45): one three-task multi-task agent per method on
# sweep_to_dustpan, handover_item and push_box (the ten-task demos, data/ten), three training seeds each,
# the same recipe and training minutes for every method, the test split. Every stage resumes when rerun.
#
#   bash docs/scripts/ablation.sh train METHOD SEED    # runs/ablation/METHOD_sSEED (--resume when it exists)
#   bash docs/scripts/ablation.sh eval METHOD SEED     # test split, 25 episodes per task (WORKERS=2 processes)
#   bash docs/scripts/ablation.sh table                # the ablation table into docs/results_ablation.md
#
# METHOD: peract2 (the baseline), manigaussian (+ Gaussians and one deformation field), task_gs (+ task-
# oriented Gaussians), mgpp (+ the hierarchical world model). Two runs fit side by side on two cores, each
# pinned to a core with one thread: taskset -c 0|1 env OMP_NUM_THREADS=1 bash docs/scripts/ablation.sh ...
set -euo pipefail
source "$(dirname "$0")/recipe.sh"  # MGPP, steps_for, train_run, eval_test
DATA=${DATA:-data/ten}
RUNS=${RUNS:-runs/ablation}
STEPS=${STEPS:-4000}  # the Gaussian methods' optimizer steps per run (peract2: the same minutes, recipe.sh)
TASKS=(sweep_to_dustpan handover_item push_box)
dirs=(); task_flags=()
for t in "${TASKS[@]}"; do dirs+=("$DATA/$t"); task_flags+=(--task "bimanual_$t"); done

case ${1:-} in
  train)
    train_run "$2" "$STEPS" "$RUNS/${2}_s$3" --seed "$3" --data "${dirs[@]}" ;;
  eval)
    eval_test "$RUNS/${2}_s$3" "docs/evals/ablation/${2}_s$3" "${task_flags[@]}" ;;
  table)
    "$MGPP" table docs/evals/ablation/* --out docs/results_ablation.md \
      --title "Ablation: sweep_to_dustpan, handover_item, push_box" ;;
  *) sed -n 2,12p "$0"; exit 2 ;;
esac
