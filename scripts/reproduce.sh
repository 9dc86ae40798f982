#!/usr/bin/env bash
# The README's results, end to end: datasets, the three networks, the SVM, reports, bundled models.
# Needs the [train] extra. On the 2-core development machine: datasets ~25 min, training ~70 min
# with the time limits below (the paper's protocol is 100 epochs / patience 20: drop the limits).
set -euo pipefail
DATA=${DATA:-data}
RUNS=${RUNS:-runs}
LIMIT_CLS=${LIMIT_CLS:-30}   # minutes per network
LIMIT_ORI=${LIMIT_ORI:-15}
LIMIT_MT=${LIMIT_MT:-25}
mkdir -p "$DATA" "$RUNS"
echomark dataset build --config paper --out "$DATA/paper.h5" --workers 2
echomark dataset build --config ood --out "$DATA/ood.h5" --workers 2
echomark train --data "$DATA/paper.h5" --task classify --out "$RUNS/classify" --time-limit-min "$LIMIT_CLS"
# the orientation targets are |turn| (the sign is not observable in one echo, see the README)
echomark train --data "$DATA/paper.h5" --task orient --orientation unsigned --out "$RUNS/orient" \
  --time-limit-min "$LIMIT_ORI"
echomark train --data "$DATA/paper.h5" --task multitask --orientation unsigned --out "$RUNS/multitask" \
  --time-limit-min "$LIMIT_MT"
echomark train --data "$DATA/paper.h5" --task multitask --orientation unsigned --orientation-weight 10 \
  --out "$RUNS/multitask-w10" --time-limit-min "$LIMIT_MT"
for run in classify orient multitask multitask-w10; do
  echomark evaluate --data "$DATA/paper.h5" --model "$RUNS/$run" --out "$RUNS/$run/report-test"
  echomark evaluate --data "$DATA/ood.h5" --model "$RUNS/$run" --out "$RUNS/$run/report-ood"
done
echomark baseline --data "$DATA/paper.h5" --test-data "$DATA/ood.h5" --out "$RUNS/svm"
# ship the two networks in the package (what echomark.Detector loads by default)
python scripts/bundle_models.py "$RUNS"
python scripts/results_table.py "$RUNS"
