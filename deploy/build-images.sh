#!/usr/bin/env bash
# Build dvf:latest without a container registry: a Debian base from debootstrap (once), the
# project's wheels built on the host, the image installing from them only. Needs root and docker.
set -euo pipefail
cd "$(dirname "$0")/.."
BASE=${BASE:-dvf-base:local}
SUITE=${SUITE:-bookworm}   # python3.11, like the project's own
if ! docker image inspect "$BASE" >/dev/null 2>&1; then
  root=$(mktemp -d)
  trap 'rm -rf "$root"' EXIT
  command -v debootstrap >/dev/null || { apt-get update -qq && apt-get install -y -qq debootstrap; }
  debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates "$SUITE" "$root" \
    http://deb.debian.org/debian >/dev/null
  tar -C "$root" -c . | docker import - "$BASE" >/dev/null
  echo "built base image $BASE"
fi
PY=${PY:-.venv/bin/python}
rm -f wheelhouse/*.whl
"$PY" -m pip wheel --quiet -w wheelhouse .
docker build --quiet --build-arg BASE="$BASE" -t dvf:latest . >/dev/null
echo "built dvf:latest on $BASE"
