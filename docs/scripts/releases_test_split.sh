#!/usr/bin/env bash
# Every release on the test split (seeds 100000-100049), 50 episodes per task, each with the decoding it
# recommends (its config.json). Resumable: rerun the same command and finished episodes are kept.
#   bash docs/scripts/releases_test_split.sh [OUT=runs/test_split]
set -euo pipefail
OUT=${1:-runs/test_split}
MGPP=${MGPP:-.venv/bin/mgpp}
run() { local name=$1; shift; "$MGPP" eval --checkpoint "checkpoints/$name" --split test --episodes 50 --workers 2 \
  --no-progress --out "$OUT/$name" "$@"; }
run lift_tray_mgpp_aug --task bimanual_lift_tray
run push_box_mgpp --task bimanual_push_box
run dual_push_mgpp --task bimanual_dual_push_buttons
run lift_tray_mgpp --task bimanual_lift_tray
run multitask_mgpp --task bimanual_lift_tray --task bimanual_push_box --task bimanual_dual_push_buttons \
  --task bimanual_handover_item --task bimanual_handover_item_easy
