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
# The router of the default docker-compose.yml, eclipse/zenoh:1.10.2, cannot be pulled here: build the same
# release of zenohd from crates.io (once per machine: the binary is cached) into a local image of that
# name on the Debian base. ZENOHD=0 skips it (the compose file's `dvf router` override needs no zenohd).
ZENOHD_VERSION=${ZENOHD_VERSION:-1.10.2}
ZENOHD_IMAGE=eclipse/zenoh:$ZENOHD_VERSION
if [ "${ZENOHD:-1}" != 0 ] && ! docker image inspect "$ZENOHD_IMAGE" >/dev/null 2>&1; then
  cache=${DVF_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/dvf}/zenohd-$ZENOHD_VERSION
  if [ ! -x "$cache/bin/zenohd" ]; then
    PATH="$PATH:${CARGO_HOME:-$HOME/.cargo}/bin"  # rustup's cargo, also where a login shell's PATH is not set up
    command -v cargo >/dev/null || { echo "cargo not found: cannot build $ZENOHD_IMAGE (ZENOHD=0 skips it)" >&2; exit 3; }
    start=$(date +%s)
    cargo install zenohd --version "$ZENOHD_VERSION" --locked --quiet --root "$cache"
    echo "built zenohd $ZENOHD_VERSION with cargo in $(( $(date +%s) - start )) s (cached in $cache)"
  fi
  ctx=$(mktemp -d)
  cp "$cache/bin/zenohd" "$ctx/zenohd"
  printf 'FROM %s\nCOPY zenohd /usr/local/bin/zenohd\nENTRYPOINT ["/usr/local/bin/zenohd"]\n' "$BASE" > "$ctx/Dockerfile"
  docker build --quiet -t "$ZENOHD_IMAGE" "$ctx" >/dev/null
  rm -rf "$ctx"
  echo "built $ZENOHD_IMAGE from crates.io on $BASE"
fi
