#!/usr/bin/env bash
# Schemathesis against the service's own /openapi.json, on a real server: two tiny bundles of
# different studies (SPEC's UR5, 10 x 15, and tests/fixtures' UR10e, 8 x 15 with negative a2
# and a3) are trained into a temporary store, uvicorn serves both on a free loopback port,
# schemathesis runs every check over every phase, bounded in examples and time, and the
# server is stopped whatever happens. NPY bodies are NPY files of the named model's shape
# (scripts/schemathesis_hooks.py: JSON Schema cannot describe an NPY file's content).
#
#   scripts/schemathesis.sh            (from the repository root or anywhere)
#
# The batch limits are 8 trajectories (the document says so, as maxItems): the coverage phase
# sends bodies at every documented limit, and 10,000 trajectories a case would not fit the time;
# a reliability analysis is at most 2,000 samples and 10 s (scripts/schemathesis.toml says why
# positive data acceptance is off on those routes).
#
# Environment: PYTHON (default .venv/bin/python), ST_MAX_EXAMPLES (default 25),
# ST_MAX_TIME (seconds, default 45), ST_SEED (default 1), ST_CHECKS (default: every check, as
# scripts/schemathesis.toml enables them).
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON="${PYTHON:-.venv/bin/python}"
[[ "$PYTHON" == /* ]] || PYTHON="$PWD/$PYTHON"  # absolute (not resolved: it must stay the venv's)
SCHEMATHESIS="$(dirname "$PYTHON")/schemathesis"
MAX_EXAMPLES="${ST_MAX_EXAMPLES:-25}"
MAX_TIME="${ST_MAX_TIME:-45}"
SEED="${ST_SEED:-1}"
TOKEN="schemathesis-admin-token"

work="$(mktemp -d)"
server_pid=""
cleanup() {
    if [[ -n "$server_pid" ]] && kill -0 "$server_pid" 2>/dev/null; then
        kill -INT "$server_pid" 2>/dev/null || true
        for _ in $(seq 50); do kill -0 "$server_pid" 2>/dev/null || break; sleep 0.1; done
        kill -KILL "$server_pid" 2>/dev/null || true
        wait "$server_pid" 2>/dev/null || true
    fi
    rm -rf "$work"
}
trap cleanup EXIT

echo "schemathesis: training two tiny bundles of different studies into $work/store"
OPENBLAS_NUM_THREADS=1 "$PYTHON" -c '
import sys
from app.domain.study import SPEC_STUDY, load_study
from app.learning.config import load_config
from app.runs.train import train
study = load_study("tests/fixtures/ur10e-place.study.json")
for bundle in (
    train(load_config("default", pool_size=300), sys.argv[1], study=study, name=study.name),
    train(load_config("default", pool_size=2000), sys.argv[1], study=SPEC_STUDY),  # the store latest: the default model
):
    print(f"published {bundle.name}/{bundle.version}")
' "$work/store" | tee "$work/published"

port="$("$PYTHON" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
base="http://127.0.0.1:$port"
env -u ATGP_MODEL -u ATGP_MODEL_VERSION -u ATGP_SIGNING_KEY \
    ATGP_STORE="$work/store" ATGP_PORT="$port" ATGP_HOST=127.0.0.1 ATGP_WORKERS=1 \
    ATGP_ADMIN_TOKEN="$TOKEN" ATGP_LOG_LEVEL=warning OPENBLAS_NUM_THREADS=1 \
    ATGP_MAX_BATCH_JSON=8 ATGP_MAX_BATCH_NPY=8 ATGP_RELIABILITY_MAX_SAMPLES=2000 ATGP_RELIABILITY_MAX_SECONDS=10 \
    "$PYTHON" -m app.api.server 2>"$work/server.log" &
server_pid=$!

for _ in $(seq 300); do
    if "$PYTHON" -c 'import sys, httpx; sys.exit(httpx.get(sys.argv[1], timeout=1).status_code != 200)' \
        "$base/v2/health/ready" 2>/dev/null; then
        break
    fi
    if ! kill -0 "$server_pid" 2>/dev/null; then
        echo "schemathesis: the server died on startup:" >&2; cat "$work/server.log" >&2; exit 1
    fi
    sleep 0.1
done

# The port was free when chosen; on a shared machine another process may have taken it first.
served="$("$PYTHON" -c '
import sys, httpx
models = httpx.get(sys.argv[1], timeout=5).json()["models"]
print("\n".join(sorted("published %s/%s" % (m["name"], m["version"]) for m in models)))
' "$base/v1/models" || true)"
if ! kill -0 "$server_pid" 2>/dev/null || [[ "$served" != "$(sort "$work/published")" ]]; then
    echo "schemathesis: $base is not our server (port taken?):" >&2; cat "$work/server.log" >&2; exit 1
fi

echo "schemathesis: server ready on $base; running (max $MAX_EXAMPLES examples per operation, ${MAX_TIME}s)"
status=0
hooks="$PWD/scripts"
cd "$work"  # schemathesis writes its files (.schemathesis/) in the current directory
PYTHONPATH="$hooks${PYTHONPATH:+:$PYTHONPATH}" SCHEMATHESIS_HOOKS=schemathesis_hooks ST_BASE_URL="$base" \
timeout --signal=INT --kill-after=15 "$((MAX_TIME + 60))" \
    "$SCHEMATHESIS" --config-file "$hooks/schemathesis.toml" run "$base/openapi.json" \
    ${ST_CHECKS:+--checks "$ST_CHECKS"} \
    --max-examples "$MAX_EXAMPLES" --max-time "$MAX_TIME" --seed "$SEED" \
    --request-timeout 30 --workers 1 --generation-database none \
    --header "Authorization: Bearer $TOKEN" \
    --suppress-health-check too_slow,data_too_large,large_base_example \
    --no-color || status=$?

if grep -q '"unhandled error"' "$work/server.log"; then
    echo "schemathesis: the server logged unhandled errors:" >&2
    grep '"unhandled error"' "$work/server.log" | head -5 >&2
    status=1
fi
if ! kill -0 "$server_pid" 2>/dev/null; then
    echo "schemathesis: the server is no longer running" >&2; status=1
fi
exit "$status"
