#!/usr/bin/env bash
# Rebuilds the shipped pedestrian model (registry/pedestrian, students only) from the
# paper-budget `all` models (issue 11): the H=256 teacher and H=16 student that
# scripts/run_full_cpu.sh trained on the train splits of all five scenes (selected on
# their val splits), CPD-distilled 128 -> 2 with the configuration chosen on val over
# the five leave-one-out scenes (`python -m tools.report.sweep RESULTS`, which refuses
# until the sweep is complete; or CHOICE="<target> <lambda>"). A serving model: it has
# seen parts of every scene, so it never enters the benchmark tables.
# The new model is built and verified in a staging registry first; only then does it
# replace DEST/pedestrian (the old versions stay in git's history), and its pinned
# answers (tests/service/test_golden.py) are recorded anew (GOLDEN; by default only
# for the shipped registry/pedestrian and registry/vehicle). Resumable.
# The vehicles' served model goes the same way (scripts/run_nuscenes_full.sh STAGE=ship):
# DATASET=nuscenes SCENE=trainval RUN=<its models> MODEL=vehicle CHOICE=<nuScenes' own>.
#   CDDM_DATA_ROOT=... nohup scripts/ship_full_registry.sh > runs/ship.log 2>&1 &
# The body is one brace group, read whole before it runs: a long job's bash instance
# is not derailed by this file being edited under it (bash reads a script as it goes).
{
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
PY="${PY:-.venv/bin/python}"
PRESET="${PRESET:-full}"
RUNS="${RUNS:-runs/full}"
RESULTS="${RESULTS:-results/full}"
DEST="${DEST:-registry}"
DATASET="${DATASET:-eth_ucy}"
SCENE="${SCENE:-all}"
RUN="${RUN:-$RUNS/$SCENE}"           # the teacher/ and student/ to distil
MODEL="${MODEL:-pedestrian}"
THREADS="${THREADS:-1}"
golden=tests/service/golden
default_golden="" request="$golden/request.json"
[ "$MODEL" = vehicle ] && request="$golden/request_vehicle.json"
if [ "$DEST" = registry ]; then
  [ "$MODEL" = pedestrian ] && default_golden="$golden/shipped_answers.json"
  [ "$MODEL" = vehicle ] && default_golden="$golden/vehicle_answers.json"
fi
GOLDEN="${GOLDEN:-$default_golden}"
REQUEST="${REQUEST:-$request}"
if [ "$DATASET" = nuscenes ]; then
  : "${CDDM_NUSCENES_ROOT:?set CDDM_NUSCENES_ROOT to the nuScenes prediction labels}"
  sweep=(--scenes nuscenes)
else
  : "${CDDM_DATA_ROOT:?set CDDM_DATA_ROOT to the ETH-UCY root}"
  sweep=()
fi
export OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS"
stamp() { date -u +%H:%M:%S; }
choice="${CHOICE:-$("$PY" -m tools.report.sweep "$RESULTS" "${sweep[@]}")}"
read -r target lam <<< "$choice"
lam=$("$PY" -c "import sys; print(f'{float(sys.argv[1]):g}')" "$lam")  # as cddm names it: 0.50 -> 0.5
run="$RUN"; name=$(basename "$run")
staging="$RUNS/registry-$name-$target-lam$lam"  # one per choice
echo "$(stamp) cpd $name: target $target, lambda $lam"
"$CDDM" distill --dataset "$DATASET" --scene "$SCENE" --teacher "$run/teacher/best" \
  --student "$run/student/best" \
  --method cpd --target "$target" --lam "$lam" --preset "$PRESET" --no-progress \
  --out "$run/cpd-$target-lam$lam" --registry "$staging" --model-name "$MODEL" > /dev/null
"$CDDM" registry verify --root "$staging"
# the students of every round, exported into a fresh registry beside DEST, sealed,
# verified, then swapped in for DEST/MODEL
fresh="$RUNS/registry-ship-$MODEL"; rm -rf "$fresh"
for dir in "$staging/$MODEL"/*/; do
  v=$(basename "$dir")
  role=$("$PY" -c "import json,sys;print(json.load(open(sys.argv[1]))['role'])" "$dir/card.json")
  if [ "$role" = student ]; then
    "$CDDM" registry export --root "$staging" --model "$MODEL" --version "$v" --dest "$fresh"
  fi
done
"$CDDM" registry seal --root "$fresh" --model "$MODEL"
"$CDDM" registry verify --root "$fresh"
mkdir -p "$DEST"
rm -rf "${DEST:?}/$MODEL.old"
[ -d "$DEST/$MODEL" ] && mv "$DEST/$MODEL" "$DEST/$MODEL.old"
mv "$fresh/$MODEL" "$DEST/$MODEL"
rm -rf "${DEST:?}/$MODEL.old" "$fresh"
"$CDDM" registry verify --root "$DEST"
"$CDDM" registry list --root "$DEST"
[ -z "$GOLDEN" ] || "$PY" -m tools.golden --registry "$DEST" --model "$MODEL" \
  --request "$REQUEST" --out "$GOLDEN"
# the README's examples show the shipped models' answers: rerun them on the new one
[ "$DEST" != registry ] || "$PY" -m tools.readme_examples --registry "$DEST"
mkdir -p "$RESULTS/$name"
cp "$run/cpd-$target-lam$lam/summary.json" "$RESULTS/$name/cpd-train.json"
echo "$target $lam" > "$RESULTS/$name/choice.txt"
echo "$(stamp) done"
exit
}
