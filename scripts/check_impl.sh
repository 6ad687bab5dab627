#!/usr/bin/env bash
# Does an adopted piece of the training step keep the metrics? The same short run with
# torch's implementation and with the native one, each at two seeds, so the difference
# between the implementations stands beside the difference between seeds. Val only (the
# best epoch's val minADE20 / minFDE20 at K = 8 on the preset's fixed val subset): a check
# of the training tool, not a result. Summaries: results/<KIND>_check/<impl>-seed<s>.json.
#   KIND=dropout  cddm.model.dropout's masks (CDDM_DROPOUT): an H=256 teacher, `cpu`
#                 preset, 3 epochs
#   KIND=trunk    cddm.model.trunk's layers (CDDM_TRUNK, with the native masks): an H=16
#                 student on TEACHER's frozen encoder, `full` preset, 6 epochs
#   CDDM_DATA_ROOT=... KIND=trunk nohup scripts/check_impl.sh > runs/check_trunk.log 2>&1 &
# The body is one brace group, read whole before it runs: a long job's bash instance
# is not derailed by this file being edited under it (bash reads a script as it goes).
{
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
KIND="${KIND:-dropout}"
SCENE="${SCENE:-eth}"
THREADS="${THREADS:-1}"
RUNS="${RUNS:-runs/${KIND}_check}"
RESULTS="${RESULTS:-results/${KIND}_check}"
: "${CDDM_DATA_ROOT:?set CDDM_DATA_ROOT to the ETH-UCY root}"
case "$KIND" in
  dropout) env_var=CDDM_DROPOUT; role=(--role teacher); PRESET="${PRESET:-cpu}"
           EPOCHS="${EPOCHS:-3}" ;;
  trunk) env_var=CDDM_TRUNK; PRESET="${PRESET:-full}"; EPOCHS="${EPOCHS:-6}"
         TEACHER="${TEACHER:-runs/full/$SCENE/teacher/best}"
         [ -f "$TEACHER/card.json" ] || { echo "no teacher at $TEACHER (set TEACHER)" >&2; exit 2; }
         role=(--role student --encoder-from "$TEACHER") ;;
  *) echo "KIND must be dropout or trunk, got $KIND" >&2; exit 2 ;;
esac
export OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS"
mkdir -p "$RESULTS"
for seed in 0 1; do
  for impl in torch native; do
    out="$RESULTS/$impl-seed$seed.json"
    [ -f "$out" ] && continue
    echo "$(date -u +%H:%M:%S) $KIND $impl seed $seed"
    env "$env_var=$impl" "$CDDM" train --scene "$SCENE" "${role[@]}" --preset "$PRESET" \
      --epochs "$EPOCHS" --seed "$seed" --out "$RUNS/$impl-seed$seed" --no-progress > /dev/null
    cp "$RUNS/$impl-seed$seed/log.jsonl" "$RESULTS/$impl-seed$seed.log.jsonl"
    cp "$RUNS/$impl-seed$seed/summary.json" "$out"
  done
done
echo "$(date -u +%H:%M:%S) done"
exit
}
