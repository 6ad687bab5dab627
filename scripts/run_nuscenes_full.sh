#!/usr/bin/env bash
# nuScenes vehicles at the paper's budget on this CPU (issue 14), in resumable stages
# (STAGE=pretrain | pd | cpd | test, or all in order), the ETH-UCY recipe on the second
# benchmark (the paper's setting: 8 observed + 6 future steps at 2 Hz):
#   pretrain  H=256 teacher, then H=16 student on its frozen encoder (`full` preset),
#             trained on train, selected on val's official samples
#   pd        progressive distillation of the student (exact target, lambda 0), 128 -> 2
#   cpd       CPD 128 -> 2 with the configuration chosen on ETH-UCY val
#             (`python -m tools.report.sweep results/full`, once the sweep is complete;
#             until then, or with CHOICE="<target> <lambda>", the chain's fixed default
#             "exact 0.5"); the choice is written to results/full/nuscenes/choice.txt
#   test      the official test samples: the teacher at 128 steps (TEACHER_WINDOWS of
#             them), the DDIM student at K = 4 and 2, every PD and CPD round at its K;
#             then registry-benchmark/nuscenes gets every CPD round's student
# One torch thread by default (two runs share the two cores). Finished parts are skipped.
#   CDDM_NUSCENES_ROOT=... STAGE=pretrain nohup scripts/run_nuscenes_full.sh > runs/ns.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
PY="${PY:-.venv/bin/python}"
THREADS="${THREADS:-1}"
STAGE="${STAGE:-all}"
TEACHER_WINDOWS="${TEACHER_WINDOWS:-512}"
REGISTRY="${REGISTRY:-registry-benchmark}"
: "${CDDM_NUSCENES_ROOT:?set CDDM_NUSCENES_ROOT to the nuScenes prediction labels}"
export OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS"
run=runs/full/nuscenes; res=results/full/nuscenes; manifest=results/full/manifest.jsonl
mkdir -p "$res/test"
stamp() { date -u +%H:%M:%S; }
data=(--dataset nuscenes --scene train)
keep() {  # the run's summary, log and best card next to the results
  cp "$run/$1/summary.json" "$res/${1}_train.json"
  cp "$run/$1/log.jsonl" "$res/${1}_log.jsonl"
  cp "$run/$1/best/card.json" "$res/${1}_card.json"
}
want() { [ "$STAGE" = all ] || [ "$STAGE" = "$1" ]; }
if want pretrain; then
  echo "$(stamp) teacher nuscenes"
  "$CDDM" train "${data[@]}" --role teacher --preset full --out "$run/teacher" --no-progress
  keep teacher
  echo "$(stamp) student nuscenes"
  "$CDDM" train "${data[@]}" --role student --preset full --out "$run/student" \
    --encoder-from "$run/teacher/best" --no-progress
  keep student
fi
if want pd; then
  echo "$(stamp) pd nuscenes"
  "$CDDM" distill "${data[@]}" --preset full --no-progress --teacher "$run/student/best" \
    --method pd --lam 0 --target exact --out "$run/pd-exact" > /dev/null
fi
if want cpd; then
  choice="${CHOICE:-$("$PY" -m tools.report.sweep results/full 2>/dev/null || echo "exact 0.5")}"
  echo "$choice" > "$res/choice.txt"
  read -r target lam <<< "$choice"
  echo "$(stamp) cpd nuscenes: target $target, lambda $lam"
  "$CDDM" distill "${data[@]}" --preset full --no-progress --teacher "$run/teacher/best" \
    --student "$run/student/best" --method cpd --target "$target" --lam "$lam" \
    --out "$run/cpd" > /dev/null
fi
if want test; then
  ev() {  # ev OUT CHECKPOINT STEPS RUN [evaluate args]
    local out="$1" ck="$2" k="$3" name="$4"; shift 4
    [ -f "$out" ] || "$CDDM" evaluate --checkpoint "$ck" --steps "$k" --split test "$@" \
      --manifest "$manifest" --run "$name" --out "$out" > /dev/null
  }
  echo "$(stamp) test nuscenes"
  ev "$res/test/baseline-k128.json" "$run/teacher/best" 128 baseline --max-windows "$TEACHER_WINDOWS"
  ev "$res/test/ddim.json" "$run/student/best" 4,2 ddim
  for pair in "pd-exact pd" "cpd cddm"; do
    read -r dir name <<< "$pair"
    rounds=$("$PY" -m tools.rounds "$run/$dir" --role student)
    while IFS=$'\t' read -r k ck; do
      [ -n "$k" ] || continue
      ev "$res/test/$name-k$k.json" "$ck" "$k" "$name"
    done <<< "$rounds"
  done
  rounds=$("$PY" -m tools.rounds "$run/cpd" --role student)  # fails the script if it fails
  mapfile -t cks < <(cut -f2 <<< "$rounds")
  "$CDDM" registry publish --root "$REGISTRY" --model nuscenes --checkpoint "${cks[@]}" > /dev/null
  "$CDDM" registry verify --root "$REGISTRY"
fi
echo "$(stamp) done ($STAGE)"
