#!/usr/bin/env bash
# Does a distillation round want its learning rate decayed over the length it really
# runs? The `full` preset ends a round by val (when this ran: patience 5 scores, 0.25% gain)
# but decays the rate over its 4,000-iteration cap, so a round that stops at ~600 trains
# near the peak rate throughout. This runs the same progressive distillation chain
# (128 -> 2, the small model its own teacher: cheap, and the round recipe CPD shares)
# once per cap in ITERS (the rate decays over the cap; the stop rule is the preset's),
# then scores every variant's K = 4 and K = 2 students on the same WINDOWS val windows.
# The rule, fixed before any result: the shorter cap replaces the preset's for the chains
# not yet started when its K = 2 val score (minADE + minFDE, mean of 3 seeds) is at least
# 1% lower and its K = 4 score not more than 1% higher; otherwise the preset stays.
# val only: the test split is never read. One torch thread; results in
# RESULTS/round_schedule/ (each run's round reports, its val scores) and a table:
#   CDDM_DATA_ROOT=... nohup scripts/round_schedule_ab.sh > runs/round_ab.log 2>&1 &
#   python -m tools.report.round_schedule results/full/round_schedule
# The body is one brace group, read whole before it runs: a long job's bash instance
# is not derailed by this file being edited under it (bash reads a script as it goes).
{
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
PY="${PY:-.venv/bin/python}"
PRESET="${PRESET:-full}"
SCENE="${SCENE:-all}"
TEACHER="${TEACHER:-registry/pedestrian/r00-student-k128}"  # the small model to distil
ITERS="${ITERS:-4000 800}"
WINDOWS="${WINDOWS:-1024}"
RUNS="${RUNS:-runs/round_schedule}"
RESULTS="${RESULTS:-results/full/round_schedule}"
THREADS="${THREADS:-1}"
: "${CDDM_DATA_ROOT:?set CDDM_DATA_ROOT to the ETH-UCY root}"
export OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS"
mkdir -p "$RESULTS"
stamp() { date -u +%H:%M:%S; }
for it in $ITERS; do
  run="$RUNS/cap$it"; res="$RESULTS/cap$it"; mkdir -p "$res"
  echo "$(stamp) pd, rate decayed over $it iterations"
  "$CDDM" distill --scene "$SCENE" --preset "$PRESET" --no-progress --teacher "$TEACHER" \
    --method pd --lam 0 --target exact --iterations "$it" --out "$run" > /dev/null
  cp "$run/config.json" "$res/config.json"  # what it ran with: the report reads its stop rule
  for rep in "$run"/round*/report.json; do
    cp "$rep" "$res/$(basename "$(dirname "$rep")").json"
  done
  for k in 4 2; do
    out="$res/val-k$k.json"
    [ -f "$out" ] && continue
    ck=$("$PY" -m tools.rounds "$run" --role student --steps "$k")
    "$CDDM" evaluate --scene "$SCENE" --checkpoint "$ck" --steps card --split val \
      --max-windows "$WINDOWS" --out "$out" > /dev/null
  done
done
echo "$(stamp) done"
exit
}
