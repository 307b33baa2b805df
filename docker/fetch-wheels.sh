#!/bin/sh
# Download every wheel the ultraslow images need into DIR, pinned by constraints.txt, for a
# build with no network (docs/deployment.md, "Building without a network"):
#
#   docker/fetch-wheels.sh [--train] DIR
#
# Runs pip from the environment it is started in (any Python 3.11 with pip) against the index it
# is configured for (PyPI or a mirror); linux x86_64 CPython 3.11 wheels, whatever the host is.
set -eu
train=0
if [ "${1:-}" = "--train" ]; then train=1; shift; fi
dir=${1:?usage: docker/fetch-wheels.sh [--train] DIR}
root=$(cd "$(dirname "$0")/.." && pwd)
py=${PYTHON:-python3}
req=$(mktemp)
"$py" "$root/docker/requirements.py" "$root/pyproject.toml" > "$req"
[ "$train" = 1 ] && "$py" "$root/docker/requirements.py" "$root/pyproject.toml" train >> "$req"
plat="--only-binary=:all: --platform manylinux2014_x86_64 --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --python-version 3.11 --implementation cp"
# shellcheck disable=SC2086
"$py" -m pip download -q -d "$dir" -c "$root/constraints.txt" $plat -r "$req" "setuptools>=68"
if [ "$train" = 1 ]; then
  # shellcheck disable=SC2086
  "$py" -m pip download -q -d "$dir" -c "$root/constraints.txt" $plat \
    --index-url "${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}" torch==2.13.0
fi
rm -f "$req"
echo "wheels in $dir: $(ls "$dir" | wc -l) files"
