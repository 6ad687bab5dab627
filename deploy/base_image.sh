#!/usr/bin/env bash
# Makes the two base images of deploy/Dockerfile locally, where no image registry can be
# reached (python:3.11-slim cannot be pulled): Debian bookworm with its python3.11, made
# by mmdebstrap from Debian's mirrors and imported into podman (or Docker).
#
#   localhost/cddm-base:bookworm-py3.11        the final stage: python3 only (no compiler, no pip)
#   localhost/cddm-build-base:bookworm-py3.11  the builder: + python3-venv, python3-dev, g++
#
# Usage: deploy/base_image.sh [--force]   (an image that exists already is kept)
# Env:   ENGINE=podman|docker (default: podman), SUITE (bookworm), MIRROR (Debian's default)
set -euo pipefail

ENGINE=${ENGINE:-podman}
SUITE=${SUITE:-bookworm}
MIRROR=${MIRROR:-}
RUN_IMAGE=${RUN_IMAGE:-localhost/cddm-base:${SUITE}-py3.11}
BUILD_IMAGE=${BUILD_IMAGE:-localhost/cddm-build-base:${SUITE}-py3.11}
FORCE=0
[ "${1:-}" = "--force" ] && FORCE=1

command -v mmdebstrap >/dev/null || { echo "base_image.sh: mmdebstrap is not installed" >&2; exit 2; }

exists() {
  if [ "$ENGINE" = podman ]; then podman image exists "$1"; else docker image inspect "$1" >/dev/null 2>&1; fi
}

# What a container image does not need: documentation, manual pages, translations
# (dpkg leaves them out), apt's package lists and caches.
SLIM=(
  --aptopt='APT::Install-Recommends "false"'
  --dpkgopt='path-exclude=/usr/share/doc/*'
  --dpkgopt='path-include=/usr/share/doc/*/copyright'
  --dpkgopt='path-exclude=/usr/share/man/*'
  --dpkgopt='path-exclude=/usr/share/info/*'
  --dpkgopt='path-exclude=/usr/share/locale/*'
  --dpkgopt='path-include=/usr/share/locale/locale.alias'
  --dpkgopt='path-exclude=/usr/share/lintian/*'
  --customize-hook='rm -rf "$1"/var/lib/apt/lists/* "$1"/var/cache/apt/* "$1"/var/log/*'
)

make_image() {  # name, packages (comma-separated), extra mmdebstrap options
  local name=$1 include=$2 t0=$SECONDS
  shift 2
  if [ "$FORCE" = 0 ] && exists "$name"; then
    echo "base_image.sh: $name exists (kept; --force remakes it)"
    return
  fi
  echo "base_image.sh: making $name (mmdebstrap $SUITE: $include)"
  # shellcheck disable=SC2086
  mmdebstrap --quiet --variant=minbase --format=tar --include="$include" "${SLIM[@]}" "$@" \
      "$SUITE" - $MIRROR \
    | "$ENGINE" import \
        --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'ENV LANG=C.UTF-8' \
        --change 'CMD ["/bin/bash"]' \
        - "$name" >/dev/null 2>&1
  echo "base_image.sh: $name made in $((SECONDS - t0)) s"
}

# perl (47 MB, pulled in by debconf's and adduser's dependencies) is of no use to the
# service; dpkg removes it from the final stage's base (useradd is in passwd, not adduser).
make_image "$RUN_IMAGE" python3 \
  --customize-hook='chroot "$1" dpkg --purge --force-depends perl perl-modules-5.36 libperl5.36 >/dev/null 2>&1'
make_image "$BUILD_IMAGE" python3,python3-venv,python3-dev,g++
