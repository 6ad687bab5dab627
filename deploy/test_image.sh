#!/usr/bin/env bash
# Builds deploy/Dockerfile for real and tries the container: readiness (time from start to
# ready), the README's seeded REST and gRPC examples against the README's answers, non-root,
# HEALTHCHECK (configured, and the container healthy), a read-only root, SIGTERM within the
# drain period, no compiler or pip inside, the image size. One PASS / FAIL line per check;
# exit 1 on any FAIL.
#
#   deploy/test_image.sh          build and test (podman, or Docker where its daemon runs)
#   deploy/test_image.sh --ci     the same, from .ci/run: installs podman, buildah, mmdebstrap
#                                 and runc with apt-get where podman is missing; where no
#                                 engine can be had (or none can start a container) it prints
#                                 SKIP and exits 0
#   deploy/test_image.sh --no-build   test the image already built (IMAGE)
#   deploy/test_image.sh --ci --record results/image_check.txt
#                                 the same, its output also written to that file (with
#                                 the command, date, load average and git commit) once it
#                                 ends: `python -m tools.report` puts the last recorded run
#                                 into docs/operations.md
#
# Offline machines (these): when pip's find-links folder (PIP_FIND_LINKS or `pip config`)
# holds the lock's torch wheel, every file of requirements.lock is fetched once with pip
# (torch from that folder; hashes checked) into a cache and handed to the build as the
# `wheels` build context: the build itself downloads nothing and runs without a network.
# Where python:3.11-slim cannot be pulled, local Debian bookworm bases are made once with
# mmdebstrap (deploy/base_image.sh) and kept. A normal machine builds from python:3.11-slim
# with torch from the PyTorch CPU index.
#
# Env: ENGINE (podman|docker), IMAGE (cddm:test), BASE / BUILD_BASE (base images),
#      CDDM_IMAGE_CACHE (wheel cache, ~/.cache/cddm-image), IMAGE_SIZE_LIMIT_MB (900),
#      READY_TIMEOUT_S (120).
set -uo pipefail
cd "$(dirname "$0")/.."

T_START=$SECONDS
CI=0
BUILD=1
RECORD=""
ARGS=()  # the arguments less --record, for the recorded command line
while [ $# -gt 0 ]; do
  case $1 in
    --ci) CI=1; ARGS+=("$1") ;;
    --no-build) BUILD=0; ARGS+=("$1") ;;
    --record)
      [ $# -ge 2 ] && [ -n "$2" ] || { echo "--record needs a file" >&2; exit 2; }
      RECORD=$2; shift ;;
    -h|--help) sed -n '2,/^set -uo/p' "$0" | sed '$d'; exit 0 ;;
    *) echo "unknown argument: $1" >&2; exit 2 ;;
  esac
  shift
done

if [ -n "$RECORD" ]; then
  # run this script again without --record, its output both shown and kept; the file is
  # replaced only once the run has ended (a cut run leaves the last record as it was)
  mkdir -p "$(dirname "$RECORD")"
  tmp="$RECORD.tmp.$$"
  {
    echo "\$ deploy/test_image.sh ${ARGS[*]}"
    echo "INFO: recorded $(date -u +%Y-%m-%dT%H:%M:%SZ) at commit $(git rev-parse --short HEAD 2>/dev/null || echo unknown)$(git diff --quiet HEAD 2>/dev/null || echo ' (with uncommitted changes)'); load average at the start $(cut -d' ' -f1-3 /proc/loadavg)"
  } > "$tmp"
  "$0" "${ARGS[@]}" 2>&1 | tee -a "$tmp"
  rc=${PIPESTATUS[0]}
  echo "INFO: exit status $rc" >> "$tmp"
  # the record is tracked: this machine's checkout and home directory made relative
  sed -i -e "s|$(pwd -P)/||g" "$tmp"
  [ -n "${HOME:-}" ] && [ "$HOME" != / ] && sed -i -e "s|${HOME%/}|~|g" "$tmp"
  mv "$tmp" "$RECORD"
  echo "recorded in $RECORD (exit status $rc)"
  exit "$rc"
fi

IMAGE=${IMAGE:-cddm:test}
NAME=cddm-test-$$
SIZE_LIMIT_MB=${IMAGE_SIZE_LIMIT_MB:-900}
READY_TIMEOUT_S=${READY_TIMEOUT_S:-120}
CACHE=${CDDM_IMAGE_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/cddm-image}
LOCAL_BASE=localhost/cddm-base:bookworm-py3.11
LOCAL_BUILD_BASE=localhost/cddm-build-base:bookworm-py3.11
FAILURES=0

pass() { echo "PASS: $*"; }
fail() { echo "FAIL: $*"; FAILURES=$((FAILURES + 1)); }
info() { echo "INFO: $*"; }
skip_or_fail() {  # an environment that cannot build or run containers at all
  if [ "$CI" = 1 ]; then echo "SKIP: image test: $*"; exit 0; fi
  echo "FAIL: $*"; exit 1
}
now() { date +%s.%N; }
elapsed() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.2f", b - a }'; }

# Host Python for the checks: the project's venv (it has grpc and the generated stubs).
PY=.venv/bin/python
[ -x "$PY" ] || PY=$(command -v python3 || true)
[ -n "$PY" ] || skip_or_fail "no python3 on this machine"

# --- the container engine ------------------------------------------------------------
as_root() { if [ "$(id -u)" = 0 ]; then "$@"; elif command -v sudo >/dev/null; then sudo -n "$@"; else return 1; fi; }

install_podman() {
  command -v apt-get >/dev/null || return 1
  local pkgs="podman buildah mmdebstrap runc" opts="-y -q -o DPkg::Lock::Timeout=600"
  info "installing $pkgs with apt-get"
  # shellcheck disable=SC2086
  { as_root env DEBIAN_FRONTEND=noninteractive apt-get install $opts $pkgs >/dev/null 2>&1 \
    || { as_root apt-get update -q >/dev/null 2>&1 \
         && as_root env DEBIAN_FRONTEND=noninteractive apt-get install $opts $pkgs >/dev/null 2>&1; }; } \
    || return 1
  # runc, not crun (crun cannot handle hybrid cgroup v1/v2 hierarchies), and ulimits that
  # fit; written only where the machine has no containers.conf of its own.
  if [ ! -e /etc/containers/containers.conf ]; then
    as_root mkdir -p /etc/containers
    printf '%s\n' '[containers]' 'default_ulimits = ["nofile=20000:20000", "nproc=32768:32768"]' \
      '' '[engine]' 'runtime = "runc"' | as_root tee /etc/containers/containers.conf >/dev/null
    info "wrote /etc/containers/containers.conf (runtime runc, default_ulimits)"
  fi
}

if [ -z "${ENGINE:-}" ]; then
  if command -v docker >/dev/null && timeout 20 docker info >/dev/null 2>&1; then
    ENGINE=docker
  elif command -v podman >/dev/null; then
    ENGINE=podman
  elif [ "$CI" = 1 ] && install_podman && command -v podman >/dev/null; then
    ENGINE=podman
  else
    skip_or_fail "neither a Docker daemon nor podman here (and podman could not be installed)"
  fi
fi
E=$ENGINE
info "machine: $(uname -m), $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//'); $($E --version | head -1)"

# --- build -------------------------------------------------------------------------
find_links() {
  local fl=${PIP_FIND_LINKS:-}
  [ -n "$fl" ] || fl=$("$PY" -m pip config get global.find-links 2>/dev/null || true)
  echo "${fl#file://}"
}

mkdir -p "$CACHE"
if [ "$BUILD" = 1 ]; then
  BUILD_ARGS=(--build-arg "BASE=${BASE:-python:3.11-slim}" --build-arg "BUILD_BASE=${BUILD_BASE:-${BASE:-python:3.11-slim}}")
  TORCH=$(sed -n 's/^torch==\([^ ]*\).*/\1/p' requirements.lock)
  FL=$(find_links)
  OFFLINE=0
  for dir in $FL; do
    ls "$dir"/torch-"$TORCH"-*.whl >/dev/null 2>&1 && OFFLINE=1
  done
  if [ "$OFFLINE" = 1 ]; then
    # every file of the lock, verified against its hash, once per lock (kept between runs)
    lock_id=$(sha256sum requirements.lock | cut -c1-12)
    WHEELS=$CACHE/wheels-$lock_id
    if [ ! -e "$WHEELS/.complete" ]; then
      info "fetching the lock's wheels into $WHEELS (torch $TORCH from pip's find-links)"
      mkdir -p "$WHEELS"
      "$PY" -m pip download --quiet --require-hashes --no-deps --only-binary=:all: \
          --python-version 3.11 --dest "$WHEELS" -r requirements.lock 2>&1 \
        | grep -v "is ignored: it is neither a file nor a directory"
      [ "${PIPESTATUS[0]}" = 0 ] || skip_or_fail "pip could not fetch the files of requirements.lock"
      touch "$WHEELS/.complete"
      find "$CACHE" -maxdepth 1 -name 'wheels-*' ! -path "$WHEELS" -exec rm -rf {} +
    fi
    BUILD_ARGS+=(--build-context "wheels=$WHEELS")
    if [ -z "${BASE:-}" ]; then
      # no registry here: the local Debian bookworm bases (made once, then kept)
      ENGINE=$E deploy/base_image.sh || skip_or_fail "could not make the local base images"
      BUILD_ARGS=(--build-arg "BASE=$LOCAL_BASE" --build-arg "BUILD_BASE=$LOCAL_BUILD_BASE"
                  --build-context "wheels=$WHEELS")
      [ "$E" = podman ] && BUILD_ARGS+=(--network none)  # nothing to download: prove it
    fi
  fi
  if [ "$OFFLINE" = 0 ]; then  # online build: the base comes from a registry
    online_base=${BASE:-python:3.11-slim}
    $E image inspect "$online_base" >/dev/null 2>&1 \
      || timeout 300 $E pull "$online_base" >/dev/null 2>&1 \
      || skip_or_fail "no torch wheel in pip's find-links and $online_base cannot be pulled"
  fi
  if [ "$E" = podman ]; then
    base=$(printf '%s\n' "${BUILD_ARGS[@]}" | sed -n 's/^BASE=//p')
    if $E image exists "$base"; then  # an engine that cannot run anything is the machine's fault
      $E run --rm --network none "$base" true >/dev/null 2>&1 \
        || skip_or_fail "podman cannot start a container here (runtime / cgroups?)"
    fi
    BUILD_ARGS+=(--format docker)  # HEALTHCHECK is a Docker-format field
  else
    export DOCKER_BUILDKIT=1
  fi
  info "building $IMAGE: $E build ${BUILD_ARGS[*]} -f deploy/Dockerfile ."
  t0=$SECONDS
  if ! $E build "${BUILD_ARGS[@]}" -f deploy/Dockerfile -t "$IMAGE" . >"$CACHE/build.log" 2>&1; then
    tail -40 "$CACHE/build.log"
    fail "image build (log: $CACHE/build.log)"
    exit 1
  fi
  pass "image built in $((SECONDS - t0)) s"
fi

# --- the image's configuration -----------------------------------------------------
inspect_image() { $E image inspect "$IMAGE" 2>/dev/null; }
inspect_image >/dev/null || { fail "no image $IMAGE"; exit 1; }
size=$(inspect_image | "$PY" -c 'import json,sys; print(json.load(sys.stdin)[0]["Size"])')
size_mb=$((size / 1000000))
if [ "$size_mb" -le "$SIZE_LIMIT_MB" ]; then
  pass "image size $size_mb MB ($((size / 1048576)) MiB) <= $SIZE_LIMIT_MB MB"
else
  fail "image size $size_mb MB > $SIZE_LIMIT_MB MB"
fi
read -r health_cfg user_cfg drain < <(inspect_image | "$PY" -c '
import json, sys
img = json.load(sys.stdin)[0]
cfg = img.get("Config") or {}
hc = cfg.get("Healthcheck") or img.get("Healthcheck") or {}  # Docker / podman
env = dict(e.split("=", 1) for e in cfg.get("Env") or [])
print("yes" if "/healthz" in " ".join(hc.get("Test") or []) else "no",
      cfg.get("User") or "root", env.get("CDDM_DRAIN_SECONDS", "10"))')
[ "$health_cfg" = yes ] && pass "HEALTHCHECK on /healthz in the image config" \
  || fail "no HEALTHCHECK on /healthz in the image config"
[ "$user_cfg" != root ] && [ "$user_cfg" != 0 ] && pass "image USER $user_cfg" \
  || fail "image runs as root (USER $user_cfg)"

# --- run -------------------------------------------------------------------------
cleanup() { $E rm -f "$NAME" >/dev/null 2>&1 || true; }
trap cleanup EXIT
RUN_ARGS=(-d --name "$NAME" --read-only -p 127.0.0.1::8000 -p 127.0.0.1::50051)
[ "$E" = podman ] && RUN_ARGS+=(--read-only-tmpfs=false)  # not even a writable /tmp
t_run=$(now)
# (podman without systemd says it cannot schedule the health checks: they are run below)
$E run "${RUN_ARGS[@]}" "$IMAGE" >/dev/null 2>"$CACHE/run.err" \
  || { cat "$CACHE/run.err"; fail "container did not start"; exit 1; }
port() { $E port "$NAME" "$1/tcp" | head -1 | sed 's/.*://'; }
HTTP=$(port 8000)
GRPC=$(port 50051)
ready=""
while [ "$(elapsed "$t_run" "$(now)" | cut -d. -f1)" -lt "$READY_TIMEOUT_S" ]; do
  if "$PY" -c "import sys,urllib.request as u; sys.exit(u.urlopen('http://127.0.0.1:$HTTP/readyz', timeout=1).status != 200)" 2>/dev/null; then
    ready=$(elapsed "$t_run" "$(now)")
    break
  fi
  [ "$($E inspect -f '{{.State.Running}}' "$NAME" 2>/dev/null)" = true ] || break
  sleep 0.1
done
if [ -n "$ready" ]; then
  pass "ready (/readyz 200) $ready s after \`$E run\`"
else
  fail "not ready within $READY_TIMEOUT_S s"; $E logs "$NAME" 2>&1 | tail -30; exit 1
fi

# The README's seeded examples, read from README.md at run time, and their answers as it
# shows them (arrays cut with "..." are compared on the elements shown).
"$PY" - "$HTTP" <<'EOF' && pass "REST: the README's seeded request gives the README's answer" || fail "REST seeded answer"
import json, re, sys, urllib.request
text = open("README.md").read()
m = re.search(r"\$ cat request.json\n(.*?)\n\$ curl -s localhost:8000/v1/predict [^\n]*-d @request.json\n([^\n]*)\n", text, re.S)
request, shown = m.group(1), json.loads(m.group(2))
req = urllib.request.Request(f"http://127.0.0.1:{sys.argv[1]}/v1/predict", request.encode(),
                             {"content-type": "application/json"})
got = json.load(urllib.request.urlopen(req, timeout=10))
def cut(a, b):  # b cut where the README cuts a
    if isinstance(a, list) and isinstance(b, list):
        n = len(a) - 1 if a and a[-1] == "..." else len(b)
        return [cut(x, y) for x, y in zip(a, b[:n])] + (["..."] if n < len(b) else [])
    if isinstance(a, dict) and isinstance(b, dict):
        return {k: cut(a.get(k), v) for k, v in b.items()}
    return b
print("INFO: REST answer, cut as the README cuts it:",
      json.dumps(cut(shown, got), separators=(",", ":")))
def maxdiff(a, b):
    if isinstance(a, list) and isinstance(b, list):
        return max([maxdiff(x, y) for x, y in zip(a, b) if x != "..."] or [0.0])
    if isinstance(a, dict) and isinstance(b, dict):
        return max([maxdiff(a[k], b.get(k)) for k in a] or [0.0])
    if isinstance(a, float) and isinstance(b, float):
        return abs(a - b)
    return 0.0 if a == b else float("inf")
print(f"INFO: REST: largest difference from the README's numbers {maxdiff(shown, got):.3g} m")
def same(a, b, path="$"):
    if isinstance(a, list):
        cut = bool(a) and a[-1] == "..."
        a = a[:-1] if cut else a
        if not isinstance(b, list) or (len(b) < len(a) if cut else len(b) != len(a)):
            sys.exit(f"{path}: {b!r} is not {a!r}")
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{path}[{i}]")
    elif isinstance(a, dict):
        if set(a) != set(b):
            sys.exit(f"{path}: keys {sorted(b)} != {sorted(a)}")
        for k in a:
            same(a[k], b[k], f"{path}.{k}")
    elif a != b or type(a) is not type(b):
        sys.exit(f"{path}: got {b!r}, the README shows {a!r}")
same(shown, got)
EOF

grpc_check() {  # the README's gRPC snippet, its printed lines against the README's comments
  "$PY" - "$1" "$2" <<'EOF'
import re, subprocess, sys
target, where = sys.argv[1], sys.argv[2]
text = open("README.md").read()
block = next(b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "insecure_channel" in b)
code = "\n".join(l for l in block.splitlines() if not l.startswith("# "))
shown = [l[2:] for l in block.splitlines() if l.startswith("# ")]
code = code.replace('"localhost:50051"', repr(target))
cmd = where.split() + ["python" if where else sys.executable, "-"]
out = subprocess.run(cmd, input=code, capture_output=True, text=True, timeout=60)
lines = out.stdout.strip().splitlines()
print("INFO: gRPC answer:", " | ".join(lines), "" if out.returncode == 0 else out.stderr[-800:])
sys.exit(0 if lines == shown else f"gRPC printed {lines}, the README shows {shown}")
EOF
}
if "$PY" -c "import grpc, service.proto" 2>/dev/null; then
  grpc_check "127.0.0.1:$GRPC" "" && pass "gRPC (from the host, port $GRPC): the README's seeded call prints the README's lines" \
    || fail "gRPC seeded answer"
else  # no project venv on the host: the image's own Python and stubs
  grpc_check "localhost:50051" "$E exec -i $NAME" \
    && pass "gRPC (inside the container): the README's seeded call prints the README's lines" \
    || fail "gRPC seeded answer"
fi

uid=$($E exec "$NAME" id -u)
[ "$uid" != 0 ] && pass "the server runs as uid $uid ($($E exec "$NAME" id -un))" || fail "the server runs as root"
if $E exec "$NAME" sh -c 'touch /app/x || touch /opt/venv/x || touch /tmp/x' 2>/dev/null; then
  fail "the root filesystem is writable"
else
  pass "read-only root (nothing writable, /tmp included) and the service works on it"
fi
found=$($E exec "$NAME" sh -c 'for c in gcc g++ cc c++ ld pip pip3; do command -v $c; done' || true)
[ -z "$found" ] && pass "no compiler, linker or pip in the image" || fail "build tools in the image: $found"
# The native kernels are optional at install (setup.py): a build that dropped them would
# still serve, on the slower PyTorch sampler. They must load in the runtime image, on
# torch's one libgomp (they are built with -fopenmp).
native=$($E exec "$NAME" /opt/venv/bin/python -c '
import torch
from cddm.model import _fused, _trunk, fused, trunk
omp = {"libgomp", "libomp", "libiomp5"}
paths = {ln.split()[-1] for ln in open("/proc/self/maps")}
runtimes = {p for p in paths if any(r in p for r in omp)}
print(fused.available(), trunk.available(), min(_fused.openmp(), _trunk.openmp()) > 0,
      len(runtimes))' 2>&1 || true)
[ "$(echo "$native" | tail -n 1)" = "True True True 1" ] \
  && pass "native sampler and trunk load in the image (OpenMP, one runtime: torch's)" \
  || fail "native kernels in the image: $native"
info "models in the image's registry: $($E exec "$NAME" ls /app/registry | tr '\n' ' ')"
info "inside: /opt/venv $($E exec "$NAME" du -sm /opt/venv | cut -f1) MB, of which torch $($E exec "$NAME" du -sm /opt/venv/lib/python3.11/site-packages/torch | cut -f1) MB"

# Health: Docker probes by itself (interval 10 s); podman without systemd runs the check
# when asked (`podman healthcheck run`), which records the result the same way.
health=""
t_h=$(now)
for _ in $(seq 1 40); do
  [ "$E" = podman ] && $E healthcheck run "$NAME" >/dev/null 2>&1
  health=$($E inspect "$NAME" | "$PY" -c '
import json, sys
s = json.load(sys.stdin)[0]["State"]
print((s.get("Health") or s.get("Healthcheck") or {}).get("Status", ""))')
  [ "$health" = healthy ] && break
  sleep 1
done
[ "$health" = healthy ] && pass "container healthy (HEALTHCHECK passed, $(elapsed "$t_h" "$(now)") s after the check began)" \
  || fail "container not healthy (status '$health')"

# SIGTERM: readiness off, drain, exit 0 within CDDM_DRAIN_SECONDS + 1 s.
t_term=$(now)
$E kill --signal TERM "$NAME" >/dev/null 2>&1 || $E kill -s TERM "$NAME" >/dev/null
code=$($E wait "$NAME" | tail -1)
drain_s=$(elapsed "$t_term" "$(now)")
limit=$(awk -v d="$drain" 'BEGIN { print d + 1 }')
if [ "$code" = 0 ] && awk -v a="$drain_s" -v l="$limit" 'BEGIN { exit !(a <= l) }'; then
  pass "SIGTERM: exit code 0 after $drain_s s (limit: drain $drain s + 1 s)"
else
  fail "SIGTERM: exit code $code after $drain_s s (limit $limit s)"
  $E logs "$NAME" 2>&1 | tail -10
fi

info "wall time of this script: $((SECONDS - T_START)) s"
if [ "$FAILURES" = 0 ]; then
  echo "PASS: image $IMAGE: every check passed"
else
  echo "FAIL: image $IMAGE: $FAILURES check(s) failed"
  exit 1
fi
