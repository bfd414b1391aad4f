# The recipe every results table's runs share, sourced by ten_task.sh, ablation.sh and robosuite_rows.sh:
# one place for the training flags and the evaluation protocol, so every method and table gets the same.
MGPP=${MGPP:-.venv/bin/mgpp}

# Optimizer steps of METHOD for the Gaussian methods' STEPS: the same training minutes. peract2's step costs
# ~0.8x the Gaussian methods' (docs/training.md, "Step time": 0.47 s against 0.57-0.60 s in fp32, 0.44 against
# 0.55 s at --precision bf16), so 1.2x the steps.
steps_for() { case $1 in peract2) echo $(($2 * 6 / 5)) ;; *) echo "$2" ;; esac; }

# train_run METHOD STEPS OUT FLAGS...: `mgpp train` with the recipe (FLAGS: --seed, --data), resumed
# (--resume) when OUT already holds a checkpoint. bf16 (PRECISION=fp32 on a CPU without bf16 instructions):
# ~1.5x the steps a minute on the AVX512-BF16 host, as accurate as fp32 at equal steps within a training
# seed pair's spread (docs/experiments.md, "bfloat16 training")
train_run() {
  local method=$1 steps=$2 out=$3
  shift 3
  local resume=()
  [ -e "$out/checkpoints/last" ] && resume=(--resume)
  "$MGPP" train --method "$method" "$@" --steps "$(steps_for "$method" "$steps")" --colour-swap \
    --precision "${PRECISION:-bf16}" --save-every 500 --out "$out" --no-progress "${resume[@]}"
}

# eval_test CHECKPOINT OUT TASK_FLAGS...: the test split, 25 episodes per task, WORKERS processes (default 2)
eval_test() {
  local checkpoint=$1 out=$2
  shift 2
  "$MGPP" eval --checkpoint "$checkpoint" "$@" --split test --episodes 25 --workers "${WORKERS:-2}" \
    --no-progress --out "$out"
}
