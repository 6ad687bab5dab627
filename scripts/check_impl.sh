#!/usr/bin/env bash
# Does the adopted training step (cddm.model.dropout's native masks) keep the metrics?
# The same short H=256 teacher run (`cpu` preset, EPOCHS epochs, one torch thread) with
# torch's masks and with the native ones, each at two seeds, so the difference between
# the implementations stands beside the difference between seeds. Val only (the best
# epoch's val minADE20 / minFDE20 at K = 8 on the preset's fixed val subset): a check of
# the training tool, not a result. Summaries: results/dropout_check/<impl>-seed<s>.json.
#   CDDM_DATA_ROOT=... nohup scripts/check_dropout.sh > runs/check_dropout.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
SCENE="${SCENE:-eth}"
EPOCHS="${EPOCHS:-3}"
PRESET="${PRESET:-cpu}"
RUNS="${RUNS:-runs/dropout_check}"
RESULTS="${RESULTS:-results/dropout_check}"
THREADS="${THREADS:-1}"
: "${CDDM_DATA_ROOT:?set CDDM_DATA_ROOT to the ETH-UCY root}"
export OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS"
mkdir -p "$RESULTS"
for seed in 0 1; do
  for impl in torch native; do
    out="$RESULTS/$impl-seed$seed.json"
    [ -f "$out" ] && continue
    echo "$(date -u +%H:%M:%S) $impl seed $seed"
    CDDM_DROPOUT="$impl" "$CDDM" train --scene "$SCENE" --role teacher --preset "$PRESET" \
      --epochs "$EPOCHS" --seed "$seed" --out "$RUNS/$impl-seed$seed" --no-progress > /dev/null
    cp "$RUNS/$impl-seed$seed/log.jsonl" "$RESULTS/$impl-seed$seed.log.jsonl"
    cp "$RUNS/$impl-seed$seed/summary.json" "$out"
  done
done
echo "$(date -u +%H:%M:%S) done"
