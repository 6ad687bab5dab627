#!/usr/bin/env bash
# Did a refactor change what training produces? Runs the smoke pipeline
# (pretrain teacher + student, CPD with publishing, PD) with the code of two
# git revisions on one synthetic scene and compares the sha256 of every
# checkpoint written. torch's global generator (dropout) is seeded at the
# start of each command, so equal code gives equal bytes.
#   tools/parity.sh 40e6d40 HEAD
# The body is one brace group, read whole before it runs (see scripts/*.sh).
{
set -euo pipefail
cd "$(dirname "$0")/.."
a="${1:?usage: tools/parity.sh REV_A REV_B}"; b="${2:?usage: tools/parity.sh REV_A REV_B}"
PY="${PY:-$(pwd)/.venv/bin/python}"
work="$(mktemp -d)"; trap 'git worktree remove --force "$work/a" >/dev/null 2>&1 || true; git worktree remove --force "$work/b" >/dev/null 2>&1 || true; rm -rf "$work"' EXIT
"$PY" -c "import sys; sys.path.insert(0, '.'); from pathlib import Path; from tests.conftest import write_synthetic_root; write_synthetic_root(Path('$work/data'))"
run_rev() {  # run_rev REV NAME: the smoke pipeline with REV's code, hashes to $work/NAME.txt
  local rev="$1" name="$2" src="$work/$2" out="$work/$2-out"
  git worktree add --detach -q "$src" "$rev"
  cli() { (cd "$src" && "$PY" -c "import sys, torch; torch.manual_seed(0); sys.path.insert(0, '.'); from cddm.cli import main; sys.exit(main(sys.argv[1:]))" "$@") > /dev/null; }
  local d=(--scene eth --preset smoke --data-root "$work/data" --no-progress)
  cli pretrain "${d[@]}" --out "$out/pre"
  cli distill "${d[@]}" --teacher "$out/pre/teacher/best" --student "$out/pre/student/best" \
    --method cpd --out "$out/cpd" --registry "$out/reg" --model-name m
  cli distill "${d[@]}" --teacher "$out/pre/student/best" --method pd --lam 0 --out "$out/pd"
  (cd "$out" && find . -name weights.safetensors | sort | xargs sha256sum) > "$work/$name.txt"
}
run_rev "$a" a
run_rev "$b" b
if diff "$work/a.txt" "$work/b.txt"; then
  echo "identical: $(wc -l < "$work/a.txt") checkpoints from $a and $b"
else
  echo "DIFFERENT checkpoints between $a and $b"; exit 1
fi
exit
}
