#!/usr/bin/env bash
# Distillation benchmark for one scene with the `cpu` preset, after
# scripts/run_cpu_benchmark.sh has pretrained it: CPD (exact target) and PD
# from 128 to 2 steps and test evaluation of every round (Table III), then on
# ETH also best-of-N (Table VI), the Table V ablations, the paper's target
# and a small lambda sweep. DDIM needs no training (the pretrained H=16 model
# at fewer steps). The H=16 methods are also evaluated at K = 4 and 2 on the
# validation split (the training scenes; the test scene is held out). On ETH a
# budget check runs CPD and PD with 4x the iterations per round.
# Resumable: finished runs and evaluations are skipped. Every evaluation is
# recorded in results/cpu/manifest.jsonl (run name, role, K, ...), which the
# report reads; a round's checkpoint and K come from its report and card
# (python -m tools.rounds), not from its directory name.
#   SCENE=eth nohup scripts/run_distill_cpu.sh > runs/distill_eth.log 2>&1 &
# The body is one brace group, read whole before it runs: a long job's bash instance
# is not derailed by this file being edited under it (bash reads a script as it goes).
{
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
PY="${PY:-.venv/bin/python}"
MANIFEST="results/cpu/manifest.jsonl"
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
ev() {  # ev OUT CHECKPOINT STEPS RUN [evaluate args]: one evaluation, recorded under RUN
  local out="$1" ck="$2" k="$3" run="$4"; shift 4
  [ -f "$out" ] || "$CDDM" evaluate --scene "$scene" --checkpoint "$ck" --steps "$k" "$@" \
    --manifest "$MANIFEST" --run "$run" --out "$out" > /dev/null
}
round_ck() {  # round_ck NAME ROLE K: the ROLE checkpoint of the run's round whose card says K
  "$PY" -m tools.rounds "$runs/$1" --role "$2" --steps "$3"
}
ev_k() {  # ev_k NAME ROLE K TAG [evaluate args]: the round of a run at K
  local name="$1" role="$2" k="$3" tag="$4"; shift 4
  local ck; ck=$(round_ck "$name" "$role" "$k")
  ev "$res/$tag$name-$role-k$k.json" "$ck" "$k" "$name" "$@"
}
ev_rounds() {  # ev_rounds NAME ROLE [evaluate args]: every round of a run at its own K
  local name="$1" role="$2"; shift 2
  local rounds k ck
  rounds=$("$PY" -m tools.rounds "$runs/$name" --role "$role")
  while IFS=$'\t' read -r k ck; do
    [ -n "$k" ] || continue
    ev "$res/$name-$role-k$k.json" "$ck" "$k" "$name" "$@"
  done <<< "$rounds"
}

# Table III: CPD (the H=256 accelerated teachers are the Baseline row), PD, DDIM.
dist cpd-exact --teacher "$pre/teacher/best" --student "$pre/student/best" --method cpd \
  --target exact --lam "$LAM"
dist pd-exact --teacher "$pre/student/best" --method pd --lam 0 --target exact
echo "$(stamp) evaluate $scene"
ev_rounds cpd-exact student --max-windows "$STUDENT_WINDOWS"
ev_rounds pd-exact student --max-windows "$STUDENT_WINDOWS"
ev "$res/ddim-student.json" "$pre/student/best" 64,16 ddim --max-windows "$STUDENT_WINDOWS"
# The same H=16 methods on the validation split (no choice is made from it here).
ev "$res/val-ddim-student.json" "$pre/student/best" 128,4,2 ddim --split val \
  --max-windows "$STUDENT_WINDOWS"
for name in cpd-exact pd-exact; do
  for k in 4 2; do ev_k "$name" student "$k" val- --split val --max-windows "$STUDENT_WINDOWS"; done
done
if [ "$EXTRAS" = 1 ]; then
  # Table VI: best-of-N at K = 4 and 2.
  for n in 1 5 10 40; do
    for k in 4 2; do
      ck=$(round_ck cpd-exact student "$k")
      ev "$res/bestof-n$n-k$k.json" "$ck" "$k" cpd-exact --num-samples "$n" \
        --max-windows "$STUDENT_WINDOWS"
    done
  done
fi
ev_rounds cpd-exact teacher --max-windows "$TEACHER_WINDOWS" --precision bf16
if [ "$EXTRAS" = 1 ]; then
  k8=$(round_ck cpd-exact teacher 8)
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
    ev_k "abl-$a" student 4 "" --max-windows "$STUDENT_WINDOWS"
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
exit
}
