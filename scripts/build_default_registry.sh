#!/usr/bin/env bash
# Builds the shipped default registry (registry/, students only): a
# pedestrian model pretrained on the train splits of all five scenes
# (selected on their val splits), then CPD-distilled 128 -> 2 steps; every
# round's student is exported. A serving model: it has seen parts of every
# scene, so it never enters the benchmark tables. Resumable.
# The body is one brace group, read whole before it runs: a long job's bash instance
# is not derailed by this file being edited under it (bash reads a script as it goes).
{
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
: "${CDDM_DATA_ROOT:?set CDDM_DATA_ROOT to the ETH-UCY root}"
stamp() { date -u +%H:%M:%S; }
if [ ! -f runs/cpu/all/student/summary.json ]; then
  echo "$(stamp) pretrain all"
  "$CDDM" pretrain --scene all --preset cpu --out runs/cpu/all --no-progress
fi
echo "$(stamp) distill all"
"$CDDM" distill --scene all --teacher runs/cpu/all/teacher/best \
  --student runs/cpu/all/student/best --method cpd --target exact --preset cpu \
  --no-progress --out runs/distill/all/cpd-exact --registry runs/registry-all \
  --model-name pedestrian
"$CDDM" registry verify --root runs/registry-all
for v in $(ls runs/registry-all/pedestrian); do
  role=$(.venv/bin/python -c "import json,sys;print(json.load(open(sys.argv[1]))['role'])" \
    "runs/registry-all/pedestrian/$v/card.json")
  if [ "$role" = student ] && [ ! -d "registry/pedestrian/$v" ]; then
    "$CDDM" registry export --root runs/registry-all --model pedestrian --version "$v" --dest registry
  fi
done
"$CDDM" registry verify --root registry
"$CDDM" registry list --root registry
echo "$(stamp) done"
exit
}
