#!/usr/bin/env bash
# The deep value MPC through the whole pipeline, per robot: a dataset of a-f and the constraint
# scenarios g-i, `dmpc train` (f_hat, the tube, V_hat by Algorithm 1 with the sqp planner), then
# `dmpc evaluate --checkpoint` on g-i (3 randomised trials) with every artefact used and its
# ablation rows, the same without V_hat (the default 30-stage plan), and a-f.
# Results in docs/results/deep_value/ROBOT (the datasets and checkpoints stay in runs/deep_value).
# Usage: bash scripts/deep_value_runs.sh [ur5e panda]   (11 min for the UR5e, 16 for the Panda, on 2 cores)
set -euo pipefail
BIN=${BIN:-.venv/bin}
for robot in "${@:-ur5e}"; do
  run=runs/deep_value/$robot
  out=docs/results/deep_value/$robot
  mkdir -p "$out"
  $BIN/dmpc generate --robot "$robot" --out "$run/dataset.zarr" --scenarios a,b,c,d,e,f,g,h,i --episodes 2 \
    --max-duration 4 --workers 2 --overwrite
  $BIN/dmpc train "$run/dataset.zarr" --out "$run/train" --epochs 20 --overwrite | tee "$out/train.log"
  cp "$run/train/metrics_vhat.csv" "$out/"
  $BIN/dmpc evaluate --robot "$robot" --checkpoint "$run/train/fhat.ckpt" --scenarios g,h,i \
    --controllers computed-torque,adaptive,deep-mpc --trials 3 --workers 2 --out "$out/limits" > /dev/null
  $BIN/dmpc evaluate --robot "$robot" --checkpoint "$run/train/fhat.ckpt" --scenarios g,h,i --no-value \
    --controllers deep-mpc --trials 3 --workers 2 --out "$out/limits_no_value" > /dev/null
  $BIN/dmpc evaluate --robot "$robot" --checkpoint "$run/train/fhat.ckpt" --controllers adaptive,deep-mpc \
    --workers 2 --out "$out/evaluate" > /dev/null
done
