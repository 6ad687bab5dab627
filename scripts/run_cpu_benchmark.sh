#!/usr/bin/env bash
# The `cpu` preset over the five ETH-UCY scenes: pretrain teacher (H=256) and
# student (H=16, frozen teacher encoder) on train, select on val, then
# evaluate on test. Resumable: finished steps are skipped, interrupted
# training resumes from its state/. Run it in the background:
#   nohup scripts/run_cpu_benchmark.sh > runs/cpu_benchmark.log 2>&1 &
# Results: results/cpu/{scene}/{teacher,student}.json; then `cddm report`.
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
SCENES="${SCENES:-eth hotel zara1 zara2 univ}"
STUDENT_WINDOWS="${STUDENT_WINDOWS:-512}"   # test windows per scene for H=16 (all if fewer)
TEACHER_WINDOWS="${TEACHER_WINDOWS:-128}"   # H=256 at K=128 costs ~1 s per step for 128x20 here
: "${CDDM_DATA_ROOT:?set CDDM_DATA_ROOT to the ETH-UCY root}"

stamp() { date -u +%H:%M:%S; }
for scene in $SCENES; do
  run="runs/cpu/$scene"; res="results/cpu/$scene"
  mkdir -p "$res"
  if [ ! -f "$run/student/summary.json" ]; then
    echo "$(stamp) pretrain $scene"
    "$CDDM" pretrain --scene "$scene" --preset cpu --out "$run" --no-progress
    cp "$run/teacher/summary.json" "$res/teacher_train.json"
    cp "$run/teacher/log.jsonl" "$res/teacher_log.jsonl"
    cp "$run/student/summary.json" "$res/student_train.json"
    cp "$run/student/log.jsonl" "$res/student_log.jsonl"
  fi
  if [ ! -f "$res/student.json" ]; then
    echo "$(stamp) evaluate student $scene"
    "$CDDM" evaluate --scene "$scene" --checkpoint "$run/student/best" \
      --max-windows "$STUDENT_WINDOWS" --out "$res/student.json" > /dev/null
  fi
done
for scene in $SCENES; do
  run="runs/cpu/$scene"; res="results/cpu/$scene"
  if [ ! -f "$res/teacher.json" ]; then
    echo "$(stamp) evaluate teacher $scene"
    "$CDDM" evaluate --scene "$scene" --checkpoint "$run/teacher/best" \
      --max-windows "$TEACHER_WINDOWS" --precision bf16 --out "$res/teacher.json" > /dev/null
  fi
done
echo "$(stamp) done"
