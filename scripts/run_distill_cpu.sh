#!/usr/bin/env bash
# Distillation benchmark for one scene with the `cpu` preset, after
# scripts/run_cpu_benchmark.sh has pretrained it: CPD (exact target) and PD
# from 128 to 2 steps and test evaluation of every round (Table III), then on
# ETH also best-of-N (Table VI), the Table V ablations, the paper's target
# and a small lambda sweep. DDIM needs no training (the pretrained H=16 model
# at fewer steps). The H=16 methods are also evaluated at K = 4 and 2 on the
# validation split (the training scenes; the test scene is held out). On ETH a
# budget check runs CPD and PD with 4x the iterations per round.
# Resumable: finished runs and evaluations are skipped.
#   SCENE=eth nohup scripts/run_distill_cpu.sh > runs/distill_eth.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
scene="${SCENE:-eth}"
LAM="${LAM:-0.5}"
STUDENT_WINDOWS="${STUDENT_WINDOWS:-512}"
TEACHER_WINDOWS="${TEACHER_WINDOWS:-128}"
EXTRAS="${EXTRAS:-$([ "$scene" = eth ] && echo 1 || echo 0)}"
: "${CDDM_DATA_ROOT:?set CDDM_DATA_ROOT to the ETH-UCY root}"
pre="runs/cpu/$scene"; runs="runs/distill/$scene"; res="results/cpu/$scene/distill"
mkdir -p "$res"
stamp() { date -u +%H:%M:%S; }
dist() {  # dist NAME [distill args]: one distillation run, its summary kept in results
  local name="$1"; shift
  echo "$(stamp) distill $name $scene"
  "$CDDM" distill --scene "$scene" --preset cpu --no-progress --out "$runs/$name" "$@" > /dev/null
  cp "$runs/$name/summary.json" "$res/$name-train.json"
}
ev() {  # ev OUT CHECKPOINT STEPS [evaluate args]
  local out="$1" ck="$2" k="$3"; shift 3
  [ -f "$out" ] || "$CDDM" evaluate --scene "$scene" --checkpoint "$ck" --steps "$k" "$@" \
    --out "$out" > /dev/null
}
ev_k() {  # ev_k NAME ROLE K TAG [evaluate args]: one round of a run at its K
  local name="$1" role="$2" k="$3" tag="$4"; shift 4
  local d; d=$(ls -d "$runs/$name"/round*-k"$k")
  ev "$res/$tag$name-$role-k$k.json" "$d/$role" "$k" "$@"
}
ev_rounds() {  # ev_rounds NAME ROLE [evaluate args]: every round of a run at its own K
  local name="$1" role="$2"; shift 2
  for d in "$runs/$name"/round*; do
    [ -d "$d/$role" ] && ev "$res/$name-$role-k${d##*-k}.json" "$d/$role" "${d##*-k}" "$@"
  done
  return 0
}

# Table III: CPD (the H=256 accelerated teachers are the Baseline row), PD, DDIM.
dist cpd-exact --teacher "$pre/teacher/best" --student "$pre/student/best" --method cpd \
  --target exact --lam "$LAM"
dist pd-exact --teacher "$pre/student/best" --method pd --lam 0 --target exact
echo "$(stamp) evaluate $scene"
ev_rounds cpd-exact student --max-windows "$STUDENT_WINDOWS"
ev_rounds pd-exact student --max-windows "$STUDENT_WINDOWS"
ev "$res/ddim-student.json" "$pre/student/best" 64,16 --max-windows "$STUDENT_WINDOWS"
# The same H=16 methods on the validation split (no choice is made from it here).
ev "$res/val-ddim-student.json" "$pre/student/best" 128,4,2 --split val \
  --max-windows "$STUDENT_WINDOWS"
for name in cpd-exact pd-exact; do
  for k in 4 2; do ev_k "$name" student "$k" val- --split val --max-windows "$STUDENT_WINDOWS"; done
done
if [ "$EXTRAS" = 1 ]; then
  # Table VI: best-of-N at K = 4 and 2.
  for n in 1 5 10 40; do
    for k in 4 2; do
      d=$(ls -d "$runs"/cpd-exact/round*-k$k)
      ev "$res/bestof-n$n-k$k.json" "$d/student" "$k" --num-samples "$n" \
        --max-windows "$STUDENT_WINDOWS"
    done
  done
fi
ev_rounds cpd-exact teacher --max-windows "$TEACHER_WINDOWS" --precision bf16
if [ "$EXTRAS" = 1 ]; then
  k8=$(ls -d "$runs"/cpd-exact/round*-k8)/teacher
  # Table V ablations (H=16, K=4).
  dist abl-no-collab-accel --teacher "$pre/student/best" --ablation no-collab-accel \
    --lam "$LAM" --final-steps 4
  dist abl-no-collab-compress --teacher "$k8" --student "$pre/student/best" \
    --ablation no-collab-compress --lam "$LAM" --final-steps 4
  dist abl-no-data-reg --teacher "$pre/teacher/best" --student "$pre/student/best" \
    --ablation no-data-reg --final-steps 4 --teachers-from "$runs/cpd-exact"
  dist abl-no-init --teacher "$k8" --student "$pre/student/best" --ablation no-init \
    --lam "$LAM" --final-steps 4
  for a in no-collab-accel no-collab-compress no-data-reg no-init; do
    d=$(ls -d "$runs/abl-$a"/round*-k4)
    ev "$res/abl-$a-student-k4.json" "$d/student" 4 --max-windows "$STUDENT_WINDOWS"
  done
  # The paper's target as written, on the same teacher chain.
  dist cpd-paper --teacher "$pre/teacher/best" --student "$pre/student/best" --target paper \
    --lam "$LAM" --teachers-from "$runs/cpd-exact"
  ev_rounds cpd-paper student --max-windows "$STUDENT_WINDOWS"
  # lambda sweep on the same teacher chain.
  for lam in 0.25 0.75; do
    dist "cpd-exact-lam$lam" --teacher "$pre/teacher/best" --student "$pre/student/best" \
      --lam "$lam" --teachers-from "$runs/cpd-exact"
    ev_rounds "cpd-exact-lam$lam" student --max-windows "$STUDENT_WINDOWS"
  done
fi
if [ "$EXTRAS" = 1 ]; then
  # Budget: 4x the iterations per round, CPD on the same teacher chain, and PD.
  it=$((4 * ${ITERATIONS:-120}))
  dist "cpd-exact-it$it" --teacher "$pre/teacher/best" --student "$pre/student/best" \
    --lam "$LAM" --iterations "$it" --teachers-from "$runs/cpd-exact"
  dist "pd-exact-it$it" --teacher "$pre/student/best" --method pd --lam 0 --target exact \
    --iterations "$it"
  for name in "cpd-exact-it$it" "pd-exact-it$it"; do
    for k in 4 2; do
      ev_k "$name" student "$k" "" --max-windows "$STUDENT_WINDOWS"
      ev_k "$name" student "$k" val- --split val --max-windows "$STUDENT_WINDOWS"
    done
  done
fi
echo "$(stamp) done $scene"
