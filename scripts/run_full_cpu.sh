#!/usr/bin/env bash
# The `full` preset (the paper's training schedule) for one scene on this CPU:
# teacher H=256 then student H=16 (frozen teacher encoder), selected on val.
# Resumable: run it again and an interrupted model continues from its state/,
# a finished one is skipped. One torch thread by default, so two scenes can
# share the two cores:
#   SCENE=eth nohup scripts/run_full_cpu.sh > runs/full_eth.log 2>&1 &
# Results: results/full/{scene}/{teacher,student}_{train.json,log.jsonl,card.json}
# (what shared the machine is in each summary: threads and load average).
# The body is one brace group, read whole before it runs: a long job's bash instance
# is not derailed by this file being edited under it (bash reads a script as it goes).
{
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
scene="${SCENE:?set SCENE to eth, hotel, univ, zara1, zara2 or all}"
THREADS="${THREADS:-1}"
: "${CDDM_DATA_ROOT:?set CDDM_DATA_ROOT to the ETH-UCY root}"
export OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS"
run="runs/full/$scene"; res="results/full/$scene"
mkdir -p "$res"
stamp() { date -u +%H:%M:%S; }
keep() {  # the run's summary, log and best card next to the results
  local role="$1"
  cp "$run/$role/summary.json" "$res/${role}_train.json"
  cp "$run/$role/log.jsonl" "$res/${role}_log.jsonl"
  cp "$run/$role/best/card.json" "$res/${role}_card.json"
}
echo "$(stamp) teacher $scene"
"$CDDM" train --scene "$scene" --role teacher --preset full --out "$run/teacher" --no-progress
keep teacher
echo "$(stamp) student $scene"
"$CDDM" train --scene "$scene" --role student --preset full --out "$run/student" \
  --encoder-from "$run/teacher/best" --no-progress
keep student
echo "$(stamp) done $scene"
exit
}
