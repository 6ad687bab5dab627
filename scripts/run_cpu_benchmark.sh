#!/usr/bin/env bash
# The `cpu` preset over the five ETH-UCY scenes: pretrain teacher (H=256) and
# student (H=16, frozen teacher encoder) on train, select on val, then
# evaluate on test. Resumable: finished steps are skipped, interrupted
# training resumes from its state/. Run it in the background:
#   nohup scripts/run_cpu_benchmark.sh > runs/cpu_benchmark.log 2>&1 &
# Results: results/cpu/{scene}/{teacher,student}{.json,_train.json,_card.json,_log.jsonl},
# every evaluation recorded in results/cpu/manifest.jsonl (run "pretrain");
# then `python -m tools.report` regenerates docs/results.md.
# The body is one brace group, read whole before it runs: a long job's bash instance
# is not derailed by this file being edited under it (bash reads a script as it goes).
{
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
PY="${PY:-.venv/bin/python}"
MANIFEST="results/cpu/manifest.jsonl"
SCENES="${SCENES:-eth hotel zara1 zara2 univ}"
STUDENT_WINDOWS="${STUDENT_WINDOWS:-512}"   # test windows per scene for H=16 (all if fewer)
TEACHER_WINDOWS="${TEACHER_WINDOWS:-128}"   # H=256 at K=128 costs ~1 s per step for 128x20 here
: "${CDDM_DATA_ROOT:?set CDDM_DATA_ROOT to the ETH-UCY root}"

stamp() { date -u +%H:%M:%S; }
mkdir -p results/cpu
"$PY" -m cddm.eval.machine results/cpu/machine.json > /dev/null
keep() {  # copy a finished run's summary, log and best card next to the results
  local run="$1" res="$2" role="$3"
  cp "$run/$role/summary.json" "$res/${role}_train.json"
  cp "$run/$role/log.jsonl" "$res/${role}_log.jsonl"
  cp "$run/$role/best/card.json" "$res/${role}_card.json"
}
for scene in $SCENES; do
  run="runs/cpu/$scene"; res="results/cpu/$scene"
  mkdir -p "$res"
  if [ ! -f "$run/student/summary.json" ]; then
    echo "$(stamp) pretrain $scene"
    "$CDDM" pretrain --scene "$scene" --preset cpu --out "$run" --no-progress
  fi
  [ -f "$res/student_card.json" ] || { keep "$run" "$res" teacher; keep "$run" "$res" student; }
  if [ ! -f "$res/student.json" ]; then
    echo "$(stamp) evaluate student $scene"
    "$CDDM" evaluate --scene "$scene" --checkpoint "$run/student/best" \
      --max-windows "$STUDENT_WINDOWS" --manifest "$MANIFEST" --run pretrain \
      --out "$res/student.json" > /dev/null
  fi
done
for scene in $SCENES; do
  run="runs/cpu/$scene"; res="results/cpu/$scene"
  if [ ! -f "$res/teacher.json" ]; then
    echo "$(stamp) evaluate teacher $scene"
    "$CDDM" evaluate --scene "$scene" --checkpoint "$run/teacher/best" \
      --max-windows "$TEACHER_WINDOWS" --precision bf16 --manifest "$MANIFEST" --run pretrain \
      --out "$res/teacher.json" > /dev/null
  fi
done
echo "$(stamp) done"
exit
}
