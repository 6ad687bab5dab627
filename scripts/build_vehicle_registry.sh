#!/usr/bin/env bash
# The quick `cpu`-preset path to a vehicle model (the shipped registry/vehicle is the
# paper-budget one: scripts/run_nuscenes_full.sh STAGE=ship). It adds to registry/vehicle
# only the versions it lacks, so where the shipped model is there it changes nothing;
# on a checkout without one it builds, as scripts/build_default_registry.sh does for
# pedestrians (students only): an H=256 teacher and
# H=16 student pretrained with the `cpu` preset on nuScenes train + val (`--scene
# trainval`: every vehicle window with a complete future; val's official samples still
# select, which is no held-out choice: a serving model, never in the benchmark tables),
# then CPD-distilled 128 -> 2 steps; every round's student is exported. Resumable.
#   CDDM_NUSCENES_ROOT=... nohup scripts/build_vehicle_registry.sh > runs/vehicle.log 2>&1 &
# The body is one brace group, read whole before it runs: a long job's bash instance
# is not derailed by this file being edited under it (bash reads a script as it goes).
{
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
THREADS="${THREADS:-1}"
: "${CDDM_NUSCENES_ROOT:?set CDDM_NUSCENES_ROOT to the nuScenes prediction labels}"
export OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS"
run=runs/cpu/vehicle
stamp() { date -u +%H:%M:%S; }
if [ ! -f "$run/student/summary.json" ]; then
  echo "$(stamp) pretrain vehicle"
  "$CDDM" pretrain --dataset nuscenes --scene trainval --preset cpu --out "$run" --no-progress
fi
echo "$(stamp) distill vehicle"
"$CDDM" distill --dataset nuscenes --scene trainval --teacher "$run/teacher/best" \
  --student "$run/student/best" --method cpd --target exact --preset cpu \
  --no-progress --out runs/distill/vehicle/cpd-exact --registry runs/registry-vehicle \
  --model-name vehicle
"$CDDM" registry verify --root runs/registry-vehicle
for dir in runs/registry-vehicle/vehicle/*/; do
  v=$(basename "$dir")
  role=$(.venv/bin/python -c "import json,sys;print(json.load(open(sys.argv[1]))['role'])" \
    "runs/registry-vehicle/vehicle/$v/card.json")
  if [ "$role" = student ] && [ ! -d "registry/vehicle/$v" ]; then
    "$CDDM" registry export --root runs/registry-vehicle --model vehicle --version "$v" --dest registry
  fi
done
"$CDDM" registry seal --root registry --model vehicle  # each version sealed once
"$CDDM" registry verify --root registry
"$CDDM" registry list --root registry
mkdir -p results/cpu/vehicle
for role in teacher student; do
  cp "$run/$role/summary.json" "results/cpu/vehicle/${role}_train.json"
  cp "$run/$role/log.jsonl" "results/cpu/vehicle/${role}_log.jsonl"
done
echo "$(stamp) done"
exit
}
