#!/usr/bin/env bash
# The robot models (issue 12), end to end: the robot dataset and the paper's set-up through the
# same front end, merged; the classifier and the |turn| network on both; reports; and the "robot"
# bundle, run on a 5-deg sector with CLEAN. Every step resumes where an interrupted run stopped
# (dataset chunks, training checkpoints), so it may span sessions. Needs the [train] extra.
# On the 2-core development machine: robot dataset 17 min, paper3d 5 min, merge 1 min,
# each classifier 14-35 min (20 epochs of 84k cochleograms; two of them, averaged), |turn| 9 min.
# Both networks take each echo's context (direction, range, SNR; the classifier also its
# plane-wave fraction) and a cosine schedule.
set -euo pipefail
DATA=${DATA:-data}
RUNS=${RUNS:-runs-robot}
LIMIT_CLS=${LIMIT_CLS:-90}   # minutes per network (a safety net: 20 epochs take less)
LIMIT_ORI=${LIMIT_ORI:-60}
mkdir -p "$DATA" "$RUNS"
echomark dataset build --config robot --out "$DATA/robot.h5" --workers 2
echomark dataset build --config paper3d --out "$DATA/paper3d.h5" --workers 2
[ -e "$DATA/robot+paper.h5" ] || echomark dataset merge --out "$DATA/robot+paper.h5" "$DATA/robot.h5" "$DATA/paper3d.h5"
D="$DATA/robot+paper.h5"
# the classifier is an ensemble of two networks trained alike from seeds 0 and 1 (docs/robot.md, "Seeds and ensembles")
for seed in 0 1; do
  echomark train --data "$D" --task classify --out "$RUNS/classify-seed$seed" --context plane-wave --lr-schedule cosine \
    --epochs 20 --seed "$seed" --time-limit-min "$LIMIT_CLS"
  echomark calibrate --data "$D" --model "$RUNS/classify-seed$seed"
done
echomark ensemble "$RUNS/classify-seed0" "$RUNS/classify-seed1" --out "$RUNS/classify" --data "$D"
echomark train --data "$D" --task orient --orientation unsigned --out "$RUNS/orient" --context \
  --lr-schedule cosine --epochs 20 --time-limit-min "$LIMIT_ORI"
for run in classify-seed0 classify-seed1 classify orient; do
  echomark evaluate --data "$D" --model "$RUNS/$run" --out "$RUNS/$run/report-test"
  echomark evaluate --data "$DATA/robot.h5" --model "$RUNS/$run" --out "$RUNS/$run/report-robot"
  echomark evaluate --data "$DATA/paper3d.h5" --model "$RUNS/$run" --out "$RUNS/$run/report-paper3d"
done
python scripts/bundle_models.py "$RUNS" robot sector:70:40:5 clean --min-plane-wave-fraction 0.5 --diffuse-min-confidence 0.9
# the issue-12 table: old (paper) and new (robot) models on fresh scenes
python benchmarks/conditions.py --scenes 200 --out benchmarks/results/conditions-paper.json
python benchmarks/conditions.py --scenes 200 --model robot --plot docs/figures/found-robot.png \
  --out benchmarks/results/conditions-robot.json
python benchmarks/conditions.py --scenes 200 --model robot --sensor-height --only paper --only target --only robot \
  --out benchmarks/results/conditions-robot-height.json
