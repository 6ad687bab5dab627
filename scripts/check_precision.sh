#!/usr/bin/env bash
# Measures what bf16 autocast sampling changes in the metrics: the eth H=256
# teacher on a fixed val subset at K = 8 and 32, fp32 vs bf16, same seeds.
# (Val, not test: this is a check of the evaluation tool, not a result.)
# The body is one brace group, read whole before it runs: a long job's bash instance
# is not derailed by this file being edited under it (bash reads a script as it goes).
{
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
: "${CDDM_DATA_ROOT:?set CDDM_DATA_ROOT to the ETH-UCY root}"
scene="${SCENE:-eth}"
for p in fp32 bf16; do
  out="results/cpu/$scene/teacher_val_$p.json"
  [ -f "$out" ] || "$CDDM" evaluate --scene "$scene" --split val \
    --checkpoint "runs/cpu/$scene/teacher/best" --steps 32,8 --seeds 0,1,2 \
    --max-windows 128 --precision "$p" --out "$out" > /dev/null
done
exit
}
