#!/usr/bin/env bash
# CPD's target and lambda chosen on val (the rule is in tools/report/sweep.py,
# fixed before any result): for each scene, once its `full` teacher and student
# exist, the CPD chain (exact target, lambda 0.5, teachers co-distilled), then
# for target in {exact, paper} one student per lambda in {0, 0.25, 0.5, 0.75}
# on that chain's teachers, all eight on the same teacher passes (`cddm distill
# --targets exact,paper --lams ...`), and every student's K = 4
# and 2 rounds evaluated on the **val** split, recorded in the manifest as run
# `sweep-<target>-lam<lambda>`. Resumable: finished runs are skipped.
# The scene `nuscenes` is the vehicles' own sweep (issue 14): trained on its train/,
# evaluated on its val/ official samples (CDDM_NUSCENES_ROOT).
#   SCENES="eth hotel" nohup scripts/run_val_sweep.sh > runs/val_sweep.log 2>&1 &
# The body is one brace group, read whole before it runs: a long job's bash instance
# is not derailed by this file being edited under it (bash reads a script as it goes).
{
set -euo pipefail
cd "$(dirname "$0")/.."
CDDM="${CDDM:-.venv/bin/cddm}"
PY="${PY:-.venv/bin/python}"
PRESET="${PRESET:-full}"             # distillation preset (rounds by val)
RUNS="${RUNS:-runs/full}"            # where run_full_cpu.sh trained the models
RESULTS="${RESULTS:-results/full}"   # the manifest and result files
SCENES="${SCENES:-eth hotel univ zara1 zara2}"
LAMS="${LAMS:-0,0.25,0.5,0.75}"
WINDOWS="${WINDOWS:-512}"            # val windows per evaluation
manifest="$RESULTS/manifest.jsonl"
stamp() { date -u +%H:%M:%S; }
for scene in $SCENES; do
  run="$RUNS/$scene"; res="$RESULTS/$scene/sweep"; mkdir -p "$res"
  if [ "$scene" = nuscenes ]; then  # evaluate reads the dataset from the card
    : "${CDDM_NUSCENES_ROOT:?set CDDM_NUSCENES_ROOT to the nuScenes prediction labels}"
    data=(--dataset nuscenes --scene train); ev_data=()
  else
    : "${CDDM_DATA_ROOT:?set CDDM_DATA_ROOT to the ETH-UCY root}"
    data=(--scene "$scene"); ev_data=(--scene "$scene")
  fi
  common=("${data[@]}" --preset "$PRESET" --no-progress
          --teacher "$run/teacher/best" --student "$run/student/best")
  echo "$(stamp) chain $scene"
  "$CDDM" distill "${common[@]}" --method cpd --target exact --lam 0.5 --out "$run/cpd-exact" > /dev/null
  sweep=("${common[@]}" --method cpd --lams "$LAMS" --teachers-from "$run/cpd-exact")
  if [ -f "$run/sweep-exact/config.json" ] && ! grep -q '"targets"' "$run/sweep-exact/config.json"; then
    # a sweep begun one target at a time (before the targets shared their teacher
    # passes) goes on as it began
    for target in exact paper; do
      echo "$(stamp) sweep $scene $target"
      "$CDDM" distill "${sweep[@]}" --target "$target" --out "$run/sweep-$target" > /dev/null
    done
  else
    # both targets' students on one pair of teacher passes per iteration
    echo "$(stamp) sweep $scene exact,paper"
    "$CDDM" distill "${sweep[@]}" --targets exact,paper --out "$run/sweep-{target}" > /dev/null
  fi
  for target in exact paper; do
    for lam in ${LAMS//,/ }; do
      name="sweep-$target-lam$("$PY" -c "import sys; print(f'{float(sys.argv[1]):g}')" "$lam")"
      for k in 4 2; do
        out="$res/$name-k$k.json"
        [ -f "$out" ] && continue
        ck=$("$PY" -m tools.rounds "$run/sweep-$target/lam${name##*-lam}" --role student --steps "$k")
        "$CDDM" evaluate "${ev_data[@]}" --checkpoint "$ck" --steps card --split val \
          --max-windows "$WINDOWS" --manifest "$manifest" --run "$name" --out "$out" > /dev/null
      done
    done
  done
done
echo "$(stamp) done"
exit
}
