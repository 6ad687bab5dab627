#!/usr/bin/env bash
# Distillation benchmark for one scene with the `cpu` preset, after
# scripts/run_cpu_benchmark.sh has pretrained it: CPD (exact target) and PD
# from 128 to 2 steps, then test evaluation of every round. DDIM needs no
# training (the pretrained H=16 model at fewer steps). Resumable.
#   SCENE=eth nohup scripts/run_distill_cpu.sh > runs/distill_eth.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
scene="${SCENE:-eth}"
TARGET="${TARGET:-exact}"
LAM="${LAM:-0.5}"
STUDENT_WINDOWS="${STUDENT_WINDOWS:-512}"
TEACHER_WINDOWS="${TEACHER_WINDOWS:-128}"
: "${CDDM_DATA_ROOT:?set CDDM_DATA_ROOT to the ETH-UCY root}"
pre="runs/cpu/$scene"; res="results/cpu/$scene/distill"
mkdir -p "$res"
stamp() { date -u +%H:%M:%S; }

echo "$(stamp) cpd-$TARGET $scene"
"$CDDM" distill --scene "$scene" --teacher "$pre/teacher/best" --student "$pre/student/best" \
  --method cpd --target "$TARGET" --lam "$LAM" --preset cpu --no-progress \
  --out "runs/distill/$scene/cpd-$TARGET"
echo "$(stamp) pd $scene"
"$CDDM" distill --scene "$scene" --teacher "$pre/student/best" --method pd --lam 0 \
  --target "$TARGET" --preset cpu --no-progress --out "runs/distill/$scene/pd-$TARGET"
cp "runs/distill/$scene/cpd-$TARGET/summary.json" "$res/cpd-$TARGET-train.json"
cp "runs/distill/$scene/pd-$TARGET/summary.json" "$res/pd-$TARGET-train.json"

ev() {  # ev OUT CHECKPOINT STEPS [extra args]
  local out="$1" ck="$2" k="$3"; shift 3
  [ -f "$out" ] || "$CDDM" evaluate --scene "$scene" --checkpoint "$ck" --steps "$k" "$@" \
    --out "$out" > /dev/null
}
echo "$(stamp) evaluate rounds $scene"
for d in runs/distill/"$scene"/cpd-"$TARGET"/round*; do
  k="${d##*-k}"
  ev "$res/cpd-$TARGET-student-k$k.json" "$d/student" "$k" --max-windows "$STUDENT_WINDOWS"
done
for d in runs/distill/"$scene"/pd-"$TARGET"/round*; do
  k="${d##*-k}"
  ev "$res/pd-$TARGET-student-k$k.json" "$d/student" "$k" --max-windows "$STUDENT_WINDOWS"
done
ev "$res/ddim-student.json" "$pre/student/best" 64,16 --max-windows "$STUDENT_WINDOWS"
for d in runs/distill/"$scene"/cpd-"$TARGET"/round*; do
  k="${d##*-k}"
  ev "$res/cpd-$TARGET-teacher-k$k.json" "$d/teacher" "$k" --max-windows "$TEACHER_WINDOWS" \
    --precision bf16
done
echo "$(stamp) done $scene"
