#!/usr/bin/env bash
# nuScenes vehicles at the paper's budget on this CPU (issue 14), in resumable stages
# (STAGE=pretrain | pd | sweep | test | trainval | ship, or all in order; teacher-all and
# ddim-steps on their own), the ETH-UCY recipe on the second
# benchmark (the paper's setting: 8 observed + 6 future steps at 2 Hz):
#   pretrain  H=256 teacher, then H=16 student on its frozen encoder (`full` preset),
#             trained on train, selected on val's official samples
#   pd        progressive distillation of the student (exact target, lambda 0), 128 -> 2
#   sweep     CPD 128 -> 2, its own val sweep (scripts/run_val_sweep.sh with the scene
#             `nuscenes`: the co-distilled chain, exact target, lambda 0.5, then a student
#             per target x lambda on the chain's teachers, each evaluated on val)
#   test      the configuration chosen on val by the ETH-UCY rule over nuScenes' val
#             (`python -m tools.report.sweep results/full --scenes nuscenes`; or
#             CHOICE="<target> <lambda>"), written to results/full/nuscenes/choice.txt;
#             on the official test samples: the teacher at 128 steps (TEACHER_WINDOWS of
#             them), the DDIM student at K = 4 and 2, every PD and CDDM round at its K;
#             then registry-benchmark/nuscenes gets the chosen student of every round,
#             and its seeded answers are recorded (GOLDEN_DIR/nuscenes.json)
#   teacher-all  the teacher at 128 steps on every test sample (not in `all`)
#   ddim-steps   the DDIM student (the pretrained H=16 model, no distillation) on test at
#             every other K of the PD chain's rounds (`test` runs K = 4 and 2), so the
#             steps figure has DDIM's whole curve beside PD's and CDDM's (not in `all`)
#   trainval  the served model's teacher and student on train + val (`--scene trainval`,
#             same recipe and selection); it needs nothing of the benchmark's stages, so
#             the queue runs it beside them
#   ship      the served model (`vehicle` in SHIP_DEST, registry/ by default): trainval
#             (skipped where done), then CPD with the configuration chosen on val (the
#             same rule over the same sweep as `test`; it does not wait for `test`), every
#             round's student swapped in by scripts/ship_full_registry.sh
#             (which re-records the pinned answers of registry/vehicle)
# One torch thread by default (two runs share the two cores). Finished parts are skipped.
#   CDDM_NUSCENES_ROOT=... STAGE=pretrain nohup scripts/run_nuscenes_full.sh > runs/ns.log 2>&1 &
# The body is one brace group, read whole before it runs: a long job's bash instance
# is not derailed by this file being edited under it (bash reads a script as it goes).
{
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
PY="${PY:-.venv/bin/python}"
THREADS="${THREADS:-1}"
STAGE="${STAGE:-all}"
PRESET="${PRESET:-full}"             # training and distillation preset
RUNS="${RUNS:-runs/full}"
RESULTS="${RESULTS:-results/full}"
# the teacher at 128 steps: one sampling seed over 1536 test windows, at the cost of the
# students' three seeds over a third of them; the error of the mean comes from which
# windows are drawn as much as from the seed, so this estimates the whole split better
TEACHER_WINDOWS="${TEACHER_WINDOWS:-1536}"
TEACHER_SEEDS="${TEACHER_SEEDS:-0}"
# val windows that select the epoch: 512 of the 4,936 (the preset's 128 / 256 move the
# vehicles' minADE by about +-0.04 m from epoch to epoch by sampling noise alone)
VAL_WINDOWS="${VAL_WINDOWS:-512}"
# the teacher scores val every 4th epoch (the preset's 2): one val pass over those 512
# windows (20 samples x 8 DDIM steps of the H=256 model) takes about as long as a training
# epoch here (87 s against 92 s at 2 threads), and scores 4 epochs apart are of nearly the
# same EMA (decay 0.999: about 1,000 steps, 5 epochs of 198 batches)
TEACHER_VAL_EVERY="${TEACHER_VAL_EVERY:-4}"
REGISTRY="${REGISTRY:-registry-benchmark}"
GOLDEN_DIR="${GOLDEN_DIR:-tests/service/golden/benchmark}"
: "${CDDM_NUSCENES_ROOT:?set CDDM_NUSCENES_ROOT to the nuScenes prediction labels}"
export OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS"
run="$RUNS/nuscenes"; res="$RESULTS/nuscenes"; manifest="$RESULTS/manifest.jsonl"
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
  "$CDDM" train "${data[@]}" --role teacher --preset "$PRESET" --out "$run/teacher" --no-progress \
    --val-windows "$VAL_WINDOWS" --val-every "$TEACHER_VAL_EVERY"
  keep teacher
  echo "$(stamp) student nuscenes"
  "$CDDM" train "${data[@]}" --role student --preset "$PRESET" --out "$run/student" \
    --encoder-from "$run/teacher/best" --no-progress --val-windows "$VAL_WINDOWS"
  keep student
fi
if want pd; then
  echo "$(stamp) pd nuscenes"
  "$CDDM" distill "${data[@]}" --preset "$PRESET" --no-progress --teacher "$run/student/best" \
    --method pd --lam 0 --target exact --out "$run/pd-exact" > /dev/null
fi
if want sweep; then
  echo "$(stamp) sweep nuscenes"
  SCENES=nuscenes RUNS="$RUNS" RESULTS="$RESULTS" PRESET="$PRESET" scripts/run_val_sweep.sh
fi
if want test; then
  ev() {  # ev OUT CHECKPOINT STEPS RUN [evaluate args]
    local out="$1" ck="$2" k="$3" name="$4"; shift 4
    [ -f "$out" ] || "$CDDM" evaluate --checkpoint "$ck" --steps "$k" --split test "$@" \
      --manifest "$manifest" --run "$name" --out "$out" > /dev/null
  }
  choice="${CHOICE:-$("$PY" -m tools.report.sweep "$RESULTS" --scenes nuscenes)}"
  echo "$choice" > "$res/choice.txt"
  read -r target lam <<< "$choice"
  echo "$(stamp) test nuscenes: chosen on val target $target, lambda $lam"
  ev "$res/test/baseline-k128.json" "$run/teacher/best" 128 baseline --max-windows "$TEACHER_WINDOWS" \
    --seeds "$TEACHER_SEEDS"
  ev "$res/test/ddim.json" "$run/student/best" 4,2 ddim
  chosen="sweep-$target/lam$lam"
  for pair in "pd-exact pd" "$chosen cddm"; do
    read -r dir name <<< "$pair"
    rounds=$("$PY" -m tools.rounds "$run/$dir" --role student)
    while IFS=$'\t' read -r k ck; do
      [ -n "$k" ] || continue
      ev "$res/test/$name-k$k.json" "$ck" "$k" "$name"
    done <<< "$rounds"
  done
  rounds=$("$PY" -m tools.rounds "$run/$chosen" --role student)  # fails the script if it fails
  mapfile -t cks < <(cut -f2 <<< "$rounds")
  "$CDDM" registry publish --root "$REGISTRY" --model nuscenes --checkpoint "${cks[@]}" > /dev/null
  "$CDDM" registry verify --root "$REGISTRY"
  mkdir -p "$GOLDEN_DIR"
  "$PY" -m tools.golden --registry "$REGISTRY" --model nuscenes \
    --request tests/service/golden/request_vehicle.json --out "$GOLDEN_DIR/nuscenes.json"
fi
if [ "$STAGE" = teacher-all ]; then  # not part of `all`: hours on one thread (resumable)
  # the teacher at 128 steps on every official test sample, the benchmark's whole split
  # (`test` scored it on TEACHER_WINDOWS of them, before evaluations could resume)
  out="$res/test/baseline-all-k128.json"
  echo "$(stamp) teacher nuscenes, 128 steps, every test sample"
  [ -f "$out" ] || "$CDDM" evaluate --checkpoint "$run/teacher/best" --steps 128 --split test \
    --seeds "$TEACHER_SEEDS" --manifest "$manifest" --run baseline-all --out "$out" > /dev/null
fi
if [ "$STAGE" = ddim-steps ]; then  # not part of `all`: the figure's other DDIM points
  # the K of the PD chain's rounds (the smoke chain's differ from the full one's), less
  # those that `test` scored in ddim.json
  have=$("$PY" -c 'import json,sys; print(" ".join(json.load(open(sys.argv[1]))["results"]))' \
    "$res/test/ddim.json" 2>/dev/null || true)
  rounds=$("$PY" -m tools.rounds "$run/pd-exact" --role student)
  while IFS=$'\t' read -r k _; do
    [ -n "$k" ] || continue
    case " $have " in *" $k "*) continue ;; esac
    out="$res/test/ddim-k$k.json"
    echo "$(stamp) ddim nuscenes K=$k"
    [ -f "$out" ] || "$CDDM" evaluate --checkpoint "$run/student/best" --steps "$k" --split test \
      --manifest "$manifest" --run ddim --out "$out" > /dev/null
  done <<< "$rounds"
fi
serve="$RUNS/nuscenes-trainval"
if want trainval || [ "$STAGE" = ship ]; then  # done already: skipped by `cddm train`
  echo "$(stamp) teacher + student nuscenes trainval"
  tv=(--dataset nuscenes --scene trainval --preset "$PRESET" --no-progress --val-windows "$VAL_WINDOWS")
  "$CDDM" train "${tv[@]}" --role teacher --out "$serve/teacher" --val-every "$TEACHER_VAL_EVERY"
  "$CDDM" train "${tv[@]}" --role student --out "$serve/student" --encoder-from "$serve/teacher/best"
  mkdir -p "$RESULTS/nuscenes-trainval"
  for role in teacher student; do
    cp "$serve/$role/log.jsonl" "$RESULTS/nuscenes-trainval/${role}_log.jsonl"
  done
fi
if want ship; then
  DATASET=nuscenes SCENE=trainval RUN="$serve" MODEL=vehicle DEST="${SHIP_DEST:-registry}" \
    CHOICE="${CHOICE:-}" PRESET="$PRESET" RUNS="$RUNS" \
    RESULTS="$RESULTS" CDDM="$CDDM" PY="$PY" THREADS="$THREADS" scripts/ship_full_registry.sh
fi
echo "$(stamp) done ($STAGE)"
exit
}
