#!/usr/bin/env bash
# Refresh the lock files from pyproject.toml: the one way a dependency changes.
#   bash scripts/lock.sh            re-resolve within pyproject's ranges, keeping pins
#   bash scripts/lock.sh --upgrade  take the newest releases the ranges allow
# requirements/dev.lock.txt pins every extra and the dev tools; requirements/service.lock.txt
# pins the service alone (the Docker image), at the same versions. Both carry the SHA-256 of
# every file of each pinned release, so `pip install --require-hashes` refuses anything else.
# The lock is for CPython 3.11 on Linux (CI's and the image's Python), any CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
UV_VERSION=0.13.8
tools=$(mktemp -d)
trap 'rm -rf "$tools"' EXIT
python3 -m venv "$tools"
"$tools/bin/python" -m pip install --quiet "uv==$UV_VERSION"
compile() {
  "$tools/bin/uv" pip compile --quiet --python-version 3.11 --python-platform linux \
    --generate-hashes --no-header --custom-compile-command "bash scripts/lock.sh" "$@"
}
upgrade=()
[ "${1:-}" = "--upgrade" ] && upgrade=(--upgrade)
compile "${upgrade[@]}" pyproject.toml requirements/build.in --all-extras -o requirements/dev.lock.txt
# the service's subset, held at the dev lock's versions
compile pyproject.toml requirements/build.in -c requirements/dev.lock.txt -o requirements/service.lock.txt
echo "locked: requirements/dev.lock.txt ($(grep -c '==' requirements/dev.lock.txt) packages)," \
  "requirements/service.lock.txt ($(grep -c '==' requirements/service.lock.txt) packages)"
