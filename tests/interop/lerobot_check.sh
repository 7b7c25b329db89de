#!/usr/bin/env bash
# make interop-check: LeRobot's own library against panoptes, both directions.
#   $1: panoptes' python (its venv)   $2: the python of a venv with lerobot from PyPI
set -euo pipefail
PY="$1"; LRPY="$2"
HERE="$(cd "$(dirname "$0")" && pwd)"
WORK="$(mktemp -d)"; trap 'rm -rf "$WORK"' EXIT
export HF_HUB_OFFLINE=1 MUJOCO_GL="${MUJOCO_GL:-egl}"
echo "== 1. panoptes exports, LeRobot loads"
"$PY" -c "
from panoptes.data.synthetic import write_synthetic_dataset
from panoptes.robot import get_robot
write_synthetic_dataset('$WORK/shards', get_robot('robopanoptes'), 2, [15, 10], 32, ['head_tip', 'link4_side1', 'top_down'], dropout=0.1)"
"$PY" -m panoptes.cli.main data export lerobot "$WORK/shards" --out "$WORK/export"
"$LRPY" "$HERE/lerobot_side.py" load "$WORK/export"
echo "== 2. LeRobot writes, panoptes imports"
"$LRPY" "$HERE/lerobot_side.py" write "$WORK/written/ds"
"$PY" -m panoptes.cli.main data validate "$WORK/written/ds"
"$PY" -m panoptes.cli.main data import lerobot "$WORK/written/ds" --out "$WORK/imported"
"$PY" -m panoptes.cli.main data validate "$WORK/imported"
"$PY" -c "
import numpy as np
from panoptes.data.reader import episode_sources, iter_step_chunks
q = np.concatenate([c.joints for s in episode_sources('$WORK/imported') for c in iter_step_chunks(s, s.recorded_cameras)])
want = np.load('$WORK/written/expected_state.npy')
assert np.array_equal(q, want), np.abs(q - want).max()
print('joints imported from the LeRobot-written dataset equal what LeRobot was given:', q.shape)"
echo "interop-check: OK (both directions)"
