#!/usr/bin/env bash
# Schemathesis against the service's own /openapi.json, on a real server: a tiny bundle is
# trained into a temporary store, uvicorn serves it on a free loopback port, schemathesis
# runs bounded in examples and time, and the server is stopped whatever happens.
#
#   scripts/schemathesis.sh            (from the repository root or anywhere)
#
# Environment: PYTHON (default .venv/bin/python), ST_MAX_EXAMPLES (default 25),
# ST_MAX_TIME (seconds, default 45), ST_SEED (default 1), ST_CHECKS (default: every check but
# positive_data_acceptance, which cannot hold: the per-column DH bounds (angles |x| <= 360,
# lengths 0 < x <= 10,000) are documented in the schema's text and /v1/schema, not as JSON
# Schema keywords, so schema-valid bodies such as all-zero matrices are rightly refused).
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON="${PYTHON:-.venv/bin/python}"
[[ "$PYTHON" == /* ]] || PYTHON="$PWD/$PYTHON"  # absolute (not resolved: it must stay the venv's)
SCHEMATHESIS="$(dirname "$PYTHON")/schemathesis"
MAX_EXAMPLES="${ST_MAX_EXAMPLES:-25}"
MAX_TIME="${ST_MAX_TIME:-45}"
SEED="${ST_SEED:-1}"
TOKEN="schemathesis-admin-token"
CHECKS="not_a_server_error,status_code_conformance,content_type_conformance,response_headers_conformance"
CHECKS="$CHECKS,response_schema_conformance,negative_data_rejection,missing_required_header,unsupported_method"
CHECKS="$CHECKS,allow_header_conformance,ignored_auth"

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

echo "schemathesis: training a tiny bundle into $work/store"
OPENBLAS_NUM_THREADS=1 "$PYTHON" -c '
import sys
from app.learning.config import load_config
from app.train import train
bundle = train(load_config("default", pool_size=2000), sys.argv[1])
print(f"published {bundle.name}/{bundle.version}")
' "$work/store"

port="$("$PYTHON" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
base="http://127.0.0.1:$port"
env -u ATGP_MODEL -u ATGP_MODEL_VERSION -u ATGP_SIGNING_KEY \
    ATGP_STORE="$work/store" ATGP_PORT="$port" ATGP_HOST=127.0.0.1 ATGP_WORKERS=1 \
    ATGP_ADMIN_TOKEN="$TOKEN" ATGP_LOG_LEVEL=warning OPENBLAS_NUM_THREADS=1 \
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

echo "schemathesis: server ready on $base; running (max $MAX_EXAMPLES examples per operation, ${MAX_TIME}s)"
status=0
cd "$work"  # schemathesis writes its files (.schemathesis/) in the current directory
timeout --signal=INT --kill-after=15 "$((MAX_TIME + 60))" \
    "$SCHEMATHESIS" run "$base/openapi.json" \
    --checks "${ST_CHECKS:-$CHECKS}" \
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
