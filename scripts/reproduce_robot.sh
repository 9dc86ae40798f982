#!/usr/bin/env bash
# The robot models (issue 12), end to end: the robot dataset, its classifier and orientation
# network, reports, and the "robot" bundle. Every step resumes where an interrupted run stopped
# (dataset chunks, training checkpoints), so it may span sessions. Needs the [train] extra.
# On the 2-core development machine: dataset 17 min, classifier 15 min (20 epochs), |turn| network
# 3 min. Both networks take each echo's context (direction, range, SNR) and a cosine schedule.
set -euo pipefail
DATA=${DATA:-data}
RUNS=${RUNS:-runs-robot}
LIMIT_CLS=${LIMIT_CLS:-60}   # minutes per network (a safety net: 20 epochs take less)
LIMIT_ORI=${LIMIT_ORI:-60}
mkdir -p "$DATA" "$RUNS"
echomark dataset build --config robot --out "$DATA/robot.h5" --workers 2
echomark train --data "$DATA/robot.h5" --task classify --out "$RUNS/classify" --context --lr-schedule cosine \
  --epochs 20 --time-limit-min "$LIMIT_CLS"
echomark train --data "$DATA/robot.h5" --task orient --orientation unsigned --out "$RUNS/orient" --context \
  --lr-schedule cosine --epochs 20 --time-limit-min "$LIMIT_ORI"
echomark calibrate --data "$DATA/robot.h5" --model "$RUNS/classify"
for run in classify orient; do
  echomark evaluate --data "$DATA/robot.h5" --model "$RUNS/$run" --out "$RUNS/$run/report-test"
done
python scripts/bundle_models.py "$RUNS" robot sector:70:40:5
# the issue-12 table: old (paper) and new (robot) models on fresh scenes
python benchmarks/conditions.py --scenes 200 --out benchmarks/results/conditions-paper.json
python benchmarks/conditions.py --scenes 200 --model robot --plot docs/figures/found-robot.png \
  --out benchmarks/results/conditions-robot.json
