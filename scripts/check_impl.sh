#!/usr/bin/env bash
# Does an adopted piece of the training step keep the metrics? The same short run with
# torch's implementation and with the native one, each at two seeds, so the difference
# between the implementations stands beside the difference between seeds. Val only (the
# best epoch's val minADE20 / minFDE20 at K = 8 on the preset's fixed val subset): a check
# of the training tool, not a result. Summaries: results/<KIND>_check/<impl>-seed<s>.json.
#   KIND=dropout  cddm.model.dropout's masks (CDDM_DROPOUT): an H=256 teacher, `cpu`
#                 preset, 3 epochs
#   KIND=trunk    cddm.model.trunk's layers (CDDM_TRUNK, with the native masks): an H=16
#                 student on TEACHER's frozen encoder, `full` preset, 6 epochs
#   KIND=precision  bf16 autocast against fp32 (`cddm train --precision`, the native masks
#                 in both: one seed drops the same elements in either): an H=256 teacher,
#                 `cpu` preset, 5 epochs; then both ways: each run's best checkpoint
#                 sampled in fp32 and in bf16 on VAL_WINDOWS val windows at K = 8
#                 (results/precision_check/<impl>-seed<s>.val-<fp32|bf16>.json)
#   KIND=teacher-precision  the large model's side of a CPD iteration in bf16 against fp32
#                 (`cddm distill --teacher-precision`: the frozen teacher's half-steps, the
#                 targets' arithmetic fp32 either way, and the accelerated teacher's step):
#                 CPD's last round (K = 4 -> 2, `full` preset, ITERATIONS iterations, 300)
#                 from CHAIN's round-5 teacher and student (runs/full/$SCENE/cpd-exact);
#                 then each run's student and accelerated teacher sampled on VAL_WINDOWS val
#                 windows at K = 2 (results/teacher-precision_check/<impl>-seed<s>.val-<role>.json),
#                 the targets of every round of CHAIN both ways (scripts/target_precision.py),
#                 and the runs' weights' distances (scripts/weight_distance.py)
#   CDDM_DATA_ROOT=... KIND=trunk nohup scripts/check_impl.sh > runs/check_trunk.log 2>&1 &
# The body is one brace group, read whole before it runs: a long job's bash instance
# is not derailed by this file being edited under it (bash reads a script as it goes).
{
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
KIND="${KIND:-dropout}"
SCENE="${SCENE:-eth}"
THREADS="${THREADS:-1}"
RUNS="${RUNS:-runs/${KIND}_check}"
RESULTS="${RESULTS:-results/${KIND}_check}"
: "${CDDM_DATA_ROOT:?set CDDM_DATA_ROOT to the ETH-UCY root}"
case "$KIND" in
  dropout) env_var=CDDM_DROPOUT; role=(--role teacher); PRESET="${PRESET:-cpu}"
           EPOCHS="${EPOCHS:-3}"; impls=(torch native) ;;
  precision) env_var=""; role=(--role teacher); PRESET="${PRESET:-cpu}"
             EPOCHS="${EPOCHS:-5}"; impls=(fp32 bf16) ;;
  trunk) env_var=CDDM_TRUNK; PRESET="${PRESET:-full}"; EPOCHS="${EPOCHS:-6}"
         TEACHER="${TEACHER:-runs/full/$SCENE/teacher/best}"
         [ -f "$TEACHER/card.json" ] || { echo "no teacher at $TEACHER (set TEACHER)" >&2; exit 2; }
         role=(--role student --encoder-from "$TEACHER"); impls=(torch native) ;;
  teacher-precision) impls=(fp32 bf16); ITERATIONS="${ITERATIONS:-300}"
         CHAIN="${CHAIN:-runs/full/$SCENE/cpd-exact}"
         from=$(ls -d "$CHAIN"/round05-k4 2>/dev/null || true)
         [ -f "$from/teacher/card.json" ] || { echo "no round-5 teacher in $CHAIN (set CHAIN)" >&2; exit 2; } ;;
  *) echo "KIND must be dropout, trunk, precision or teacher-precision, got $KIND" >&2; exit 2 ;;
esac
export OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS"
mkdir -p "$RESULTS"
gone() {  # a run whose summary was kept but whose checkpoint is not here (another machine)
  [ -d "$1" ] && return 1
  echo "no $1 to sample: delete $2 to train that run again" >&2
}
for seed in 0 1; do
  for impl in "${impls[@]}"; do
    out="$RESULTS/$impl-seed$seed.json"
    [ -f "$out" ] && continue
    echo "$(date -u +%H:%M:%S) $KIND $impl seed $seed"
    if [ "$KIND" = teacher-precision ]; then
      "$CDDM" distill --scene "$SCENE" --teacher "$from/teacher" --student "$from/student" \
        --preset full --iterations "$ITERATIONS" --seed "$seed" --teacher-precision "$impl" \
        --out "$RUNS/$impl-seed$seed" --no-progress > /dev/null
      cp "$RUNS/$impl-seed$seed/log.jsonl" "$RESULTS/$impl-seed$seed.log.jsonl"
      cp "$RUNS/$impl-seed$seed/summary.json" "$out"
      continue
    fi
    if [ "$KIND" = precision ]; then how=(--precision "$impl"); else how=(); fi
    env ${env_var:+"$env_var=$impl"} "$CDDM" train --scene "$SCENE" "${role[@]}" \
      --preset "$PRESET" --epochs "$EPOCHS" --seed "$seed" "${how[@]}" \
      --out "$RUNS/$impl-seed$seed" --no-progress > /dev/null
    cp "$RUNS/$impl-seed$seed/log.jsonl" "$RESULTS/$impl-seed$seed.log.jsonl"
    cp "$RUNS/$impl-seed$seed/summary.json" "$out"
  done
done
if [ "$KIND" = precision ]; then  # both ways: every run sampled in both precisions
  for seed in 0 1; do
    for impl in "${impls[@]}"; do
      for p in fp32 bf16; do
        out="$RESULTS/$impl-seed$seed.val-$p.json"
        [ -f "$out" ] && continue
        gone "$RUNS/$impl-seed$seed/best" "$RESULTS/$impl-seed$seed.json" && continue
        "$CDDM" evaluate --scene "$SCENE" --checkpoint "$RUNS/$impl-seed$seed/best" \
          --split val --steps 8 \
          --seeds 0,1,2 --max-windows "${VAL_WINDOWS:-256}" --precision "$p" --out "$out" \
          > /dev/null
      done
    done
  done
fi
if [ "$KIND" = teacher-precision ]; then  # every run's K = 2 models, sampled alike (fp32)
  [ -f "$RESULTS/targets.json" ] || .venv/bin/python scripts/target_precision.py \
    --chain "$CHAIN" --scene "$SCENE" --threads "$THREADS" --out "$RESULTS/targets.json"
  for role in student teacher; do  # how far apart the runs' weights are, and from the start
    named=(--name "start=$from/$role")
    for impl in "${impls[@]}"; do
      for seed in 0 1; do named+=(--name "$impl-seed$seed=$RUNS/$impl-seed$seed/round01-k2/$role"); done
    done
    [ -f "$RESULTS/weights-$role.json" ] || .venv/bin/python scripts/weight_distance.py \
      "${named[@]}" --out "$RESULTS/weights-$role.json"
  done
  for seed in 0 1; do
    for impl in "${impls[@]}"; do
      for role in student teacher; do
        out="$RESULTS/$impl-seed$seed.val-$role.json"
        [ -f "$out" ] && continue
        gone "$RUNS/$impl-seed$seed/round01-k2/$role" "$RESULTS/$impl-seed$seed.json" && continue
        "$CDDM" evaluate --scene "$SCENE" --checkpoint "$RUNS/$impl-seed$seed/round01-k2/$role" \
          --split val --steps 2 --seeds 0,1,2 --max-windows "${VAL_WINDOWS:-256}" \
          --out "$out" > /dev/null
      done
    done
  done
fi
echo "$(date -u +%H:%M:%S) done"
exit
}
