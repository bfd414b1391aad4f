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
MGPP=${MGPP:-.venv/bin/mgpp}
DATA=${DATA:-data/ten}
RUNS=${RUNS:-runs/ablation}
# Optimizer steps per run: the same training minutes for every method (peract2's step costs ~0.8x the
# Gaussian methods', so it gets 1.2x the steps, as in ten_task.sh)
STEPS=${STEPS:-4000}
steps_for() { case $1 in peract2) echo $((STEPS * 6 / 5)) ;; *) echo "$STEPS" ;; esac; }
TASKS=(sweep_to_dustpan handover_item push_box)
dirs=(); task_flags=()
for t in "${TASKS[@]}"; do dirs+=("$DATA/$t"); task_flags+=(--task "bimanual_$t"); done

case ${1:-} in
  train)
    method=$2 seed=$3 out="$RUNS/${2}_s$3"
    resume=(); [ -e "$out/checkpoints/last" ] && resume=(--resume)
    "$MGPP" train --method "$method" --seed "$seed" --data "${dirs[@]}" --steps "$(steps_for "$method")" --colour-swap \
      --save-every 500 --out "$out" --no-progress "${resume[@]}" ;;
  eval)
    "$MGPP" eval --checkpoint "$RUNS/${2}_s$3" "${task_flags[@]}" --split test --episodes 25 --workers "${WORKERS:-2}" \
      --no-progress --out "docs/evals/ablation/${2}_s$3" ;;
  table)
    "$MGPP" table docs/evals/ablation/* --out docs/results_ablation.md \
      --title "Ablation: sweep_to_dustpan, handover_item, push_box" ;;
  *) sed -n 2,12p "$0"; exit 2 ;;
esac
