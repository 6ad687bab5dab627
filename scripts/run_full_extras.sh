#!/usr/bin/env bash
# The paper's Tables IV-VI at the paper's budget on ETH (issue 11), once the val sweep
# has chosen CPD's configuration for every scene (`python -m tools.report.sweep RESULTS`,
# which refuses until all five scenes' sweeps are complete; or CHOICE="<target> <lambda>"):
#   Table VI  best-of-N: the chosen configuration's K = 4 and 2 students sampled N = 1,
#             5, 10 and 40 times (N = 20 is the test job's `cddm` row)
#   Table V   the ablations at the chosen target and lambda, each scored at K = 4:
#             no-collab-accel (PD on the H=16 student, with the data term),
#             no-collab-compress (one round from the chain's 8-step accelerated H=256
#             teacher to K = 4, the student initialised from the pretrained H=16 one),
#             no-init (that round from random weights), and no-data-reg (lambda = 0: the
#             sweep's own lam0 student of the chosen target; nothing new is trained)
#   Table IV  CDDM at other denoiser widths: a student of each H in HIDDENS pretrained
#             like the H=16 one (the full preset's schedule, the teacher's encoder frozen
#             in it), and one as wide as the teacher (starting from the pretrained teacher
#             itself, trained as the teachers are: bf16 where native), each distilled with the chosen configuration on the chain's
#             accelerated teachers (--teachers-from cpd-exact) and scored at K = 4 and 2
# All on test, every window, the evaluation's three seeds; each result is recorded in
# RESULTS/manifest.jsonl (split test) and kept in RESULTS/<scene>/extras/. Resumable:
# cddm train and distill skip what is finished, finished evaluations are skipped.
# PART=tables runs Tables V and VI only (minutes of H=16 rounds and sampling), PART=widths
# Table IV only (the width chains: hours, one as wide as the teacher); the queue runs
# them as two jobs on two slots. PART=all (the default) runs both, one after the other.
#   nohup scripts/run_full_extras.sh > runs/full_extras.log 2>&1 &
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
scene="${SCENE:-eth}"
HIDDENS="${HIDDENS:-64}"
BEST_OF="${BEST_OF:-1 5 10 40}"
PART="${PART:-all}"
case "$PART" in all|tables|widths) ;; *) echo "PART must be all, tables or widths, got $PART" >&2; exit 2;; esac
students=()  # every test window unless WINDOWS is set
[ -n "${WINDOWS:-}" ] && students=(--max-windows "$WINDOWS")
: "${CDDM_DATA_ROOT:?set CDDM_DATA_ROOT to the ETH-UCY root}"
manifest="$RESULTS/manifest.jsonl"
run="$RUNS/$scene"; res="$RESULTS/$scene/extras"; mkdir -p "$res"
stamp() { date -u +%H:%M:%S; }
choice="${CHOICE:-$("$PY" -m tools.report.sweep "$RESULTS")}"
read -r target lam <<< "$choice"
lam=$("$PY" -c "import sys; print(f'{float(sys.argv[1]):g}')" "$lam")
echo "$(stamp) $scene, chosen on val: target $target, lambda $lam"
chosen="$run/sweep-$target/lam$lam"
common=(--scene "$scene" --preset "$PRESET" --no-progress)
round_ck() {  # round_ck RUN ROLE K: the ROLE checkpoint of the run's round whose card says K
  "$PY" -m tools.rounds "$1" --role "$2" --steps "$3"
}
ev() {  # ev OUT CHECKPOINT K RUN [evaluate args]: one test evaluation, recorded under RUN
  local out="$1" ck="$2" k="$3" name="$4"; shift 4
  [ -f "$out" ] || "$CDDM" evaluate --scene "$scene" --checkpoint "$ck" --steps "$k" \
    --split test "${students[@]}" "$@" --manifest "$manifest" --run "$name" --out "$out" > /dev/null
}
keep() {  # keep RUN NAME: a finished distillation's summary beside the results
  cp "$1/summary.json" "$res/$2-train.json"
}

if [ "$PART" != widths ]; then
echo "$(stamp) Table VI: best of N"
for k in 4 2; do
  ck=$(round_ck "$chosen" student "$k")
  for n in $BEST_OF; do
    ev "$res/bestof-n$n-k$k.json" "$ck" "$k" cddm --num-samples "$n"
  done
done

echo "$(stamp) Table V: ablations"
# the 8-step accelerated teacher of the chain (K8_TEACHER: another, where the chain has none)
k8="${K8_TEACHER:-$(round_ck "$run/cpd-exact" teacher 8)}"
abl=(--method cpd --target "$target" --lam "$lam" --final-steps 4)
"$CDDM" distill "${common[@]}" --teacher "$run/student/best" "${abl[@]}" \
  --ablation no-collab-accel --out "$run/abl-no-collab-accel" > /dev/null
"$CDDM" distill "${common[@]}" --teacher "$k8" --student "$run/student/best" "${abl[@]}" \
  --ablation no-collab-compress --out "$run/abl-no-collab-compress" > /dev/null
"$CDDM" distill "${common[@]}" --teacher "$k8" --student "$run/student/best" "${abl[@]}" \
  --ablation no-init --out "$run/abl-no-init" > /dev/null
for a in no-collab-accel no-collab-compress no-init; do
  keep "$run/abl-$a" "abl-$a"
  ev "$res/abl-$a-k4.json" "$(round_ck "$run/abl-$a" student 4)" 4 "abl-$a"
done
ev "$res/abl-no-data-reg-k4.json" "$(round_ck "$run/sweep-$target/lam0" student 4)" 4 abl-no-data-reg
fi

if [ "$PART" != tables ]; then
echo "$(stamp) Table IV: denoiser widths"
wide=$("$PY" -c "import json, sys; print(json.load(open(sys.argv[1]))['hidden'])" \
  "$run/teacher/best/card.json")
for h in $HIDDENS "$wide"; do
  how=()  # the students' precision: the preset's (fp32, bf16 is slower at H=16)
  if [ "$h" = "$wide" ]; then
    student="$run/teacher/best"  # as wide as the teacher: it starts from the teacher
    how=(--precision auto)  # and trains as the teachers do (bf16 where native)
  else
    student="$run/student-h$h/best"
    "$CDDM" train "${common[@]}" --role student --hidden "$h" \
      --encoder-from "$run/teacher/best" --out "$run/student-h$h" > /dev/null
    cp "$run/student-h$h/log.jsonl" "$res/student-h${h}_log.jsonl"
    cp "$run/student-h$h/summary.json" "$res/student-h${h}_train.json"
  fi
  "$CDDM" distill "${common[@]}" --teacher "$run/teacher/best" --student "$student" \
    --method cpd --target "$target" --lam "$lam" --teachers-from "$run/cpd-exact" \
    "${how[@]}" --out "$run/cpd-h$h" > /dev/null
  keep "$run/cpd-h$h" "cpd-h$h"
  for k in 4 2; do
    ev "$res/cddm-h$h-k$k.json" "$(round_ck "$run/cpd-h$h" student "$k")" "$k" "cddm-h$h"
  done
done
fi
echo "$(stamp) done ($PART)"
exit
}
