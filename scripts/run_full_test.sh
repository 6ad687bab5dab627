#!/usr/bin/env bash
# The paper-budget runs on the **test** split, once (issue 11), after the val sweep:
# the CPD configuration chosen on val (`python -m tools.report.sweep RESULTS`, which
# refuses until all eight configurations are complete; or CHOICE="<target> <lambda>"),
# then per leave-one-out scene:
#   baseline  the H=256 teacher at 128 steps (on TEACHER_WINDOWS test windows: 128
#             steps of the large model over every window is days on this CPU)
#   ddim      the pretrained H=16 student at K = 4 and 2
#   pd        every round of PD (H=16), each at its own K
#   cddm      every round of the chosen configuration's student, each at its own K
# recorded in RESULTS/manifest.jsonl under those run names (split test). Then
# REGISTRY/<scene> (registry-benchmark/ by default) receives the chosen
# configuration's student of every round, and the registry is verified; each model's
# seeded answers are recorded for tests/service/test_golden.py (GOLDEN_DIR/<scene>.json).
# Resumable: finished evaluations are skipped, published versions kept.
#   nohup scripts/run_full_test.sh > runs/full_test.log 2>&1 &
# STAGE=baseline: only the baseline (the H=256 teacher at 128 steps) of each scene, and no
# choice: it needs nothing of the val sweep, so the queue runs it per scene wherever a
# slot is free (scripts/full_queue.py), and the whole run later finds it done.
# The body is one brace group, read whole before it runs: a long job's bash instance
# is not derailed by this file being edited under it (bash reads a script as it goes).
{
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
PY="${PY:-.venv/bin/python}"
RUNS="${RUNS:-runs/full}"
RESULTS="${RESULTS:-results/full}"
SCENES="${SCENES:-eth hotel univ zara1 zara2}"
# the teacher at 128 steps: one sampling seed over 768 test windows, at the cost of the
# students' three seeds over a third of them; the error of the mean comes from which
# windows are drawn as much as from the seed, so this estimates the whole split better
TEACHER_WINDOWS="${TEACHER_WINDOWS:-768}"
TEACHER_SEEDS="${TEACHER_SEEDS:-0}"
# and in bf16 where native (auto): 1.8x faster at 128 steps here (2.2 s a window on one
# thread against 4.0 with the fused fp32 sampler), its metrics within 0.001 m of fp32's
# (docs/results.md, "Both ways"); each result records the precision it ran
TEACHER_PRECISION="${TEACHER_PRECISION:-auto}"
REGISTRY="${REGISTRY:-registry-benchmark}"
GOLDEN_DIR="${GOLDEN_DIR:-tests/service/golden/benchmark}"
: "${CDDM_DATA_ROOT:?set CDDM_DATA_ROOT to the ETH-UCY root}"
STAGE="${STAGE:-all}"
case "$STAGE" in all|baseline) ;; *) echo "STAGE must be all or baseline, got $STAGE" >&2; exit 2;; esac
manifest="$RESULTS/manifest.jsonl"
students=()  # every test window unless WINDOWS is set
[ -n "${WINDOWS:-}" ] && students=(--max-windows "$WINDOWS")
if [ "$STAGE" = all ]; then
  choice="${CHOICE:-$("$PY" -m tools.report.sweep "$RESULTS")}"
  read -r target lam <<< "$choice"
  lam=$("$PY" -c "import sys; print(f'{float(sys.argv[1]):g}')" "$lam")  # as cddm names it: 0.50 -> 0.5
  echo "$(date -u +%H:%M:%S) chosen on val: target $target, lambda $lam"
fi
for scene in $SCENES; do
  run="$RUNS/$scene"; res="$RESULTS/$scene/test"; mkdir -p "$res"
  ev() {  # ev OUT CHECKPOINT STEPS RUN [evaluate args]
    local out="$1" ck="$2" k="$3" name="$4"; shift 4
    [ -f "$out" ] || "$CDDM" evaluate --scene "$scene" --checkpoint "$ck" --steps "$k" \
      --split test "$@" --manifest "$manifest" --run "$name" --out "$out" > /dev/null
  }
  echo "$(date -u +%H:%M:%S) test $scene"
  ev "$res/baseline-k128.json" "$run/teacher/best" 128 baseline --max-windows "$TEACHER_WINDOWS" \
    --seeds "$TEACHER_SEEDS" --precision "$TEACHER_PRECISION"
  [ "$STAGE" = baseline ] && continue
  ev "$res/ddim.json" "$run/student/best" 4,2 ddim "${students[@]}"
  for pair in "pd-exact pd" "sweep-$target/lam$lam cddm"; do
    read -r dir name <<< "$pair"
    rounds=$("$PY" -m tools.rounds "$run/$dir" --role student)
    while IFS=$'\t' read -r k ck; do
      [ -n "$k" ] || continue
      ev "$res/$name-k$k.json" "$ck" "$k" "$name" "${students[@]}"
    done <<< "$rounds"
  done
  mapfile -t cks < <("$PY" -m tools.rounds "$run/sweep-$target/lam$lam" --role student | cut -f2)
  "$CDDM" registry publish --root "$REGISTRY" --model "$scene" --checkpoint "${cks[@]}" > /dev/null
done
[ "$STAGE" = baseline ] && { echo "$(date -u +%H:%M:%S) done (baseline)"; exit; }
"$CDDM" registry verify --root "$REGISTRY"
mkdir -p "$GOLDEN_DIR"
for scene in $SCENES; do
  "$PY" -m tools.golden --registry "$REGISTRY" --model "$scene" --out "$GOLDEN_DIR/$scene.json"
done
echo "$(date -u +%H:%M:%S) done"
exit
}
