#!/usr/bin/env bash
# Regenerate app/api/proto's Python code from the vendored .proto files (Triton's
# grpc_service.proto and the model_config.proto it imports; app/api/proto/README.md says
# where they come from). Needs grpcio-tools (in the dev lock).
#   bash scripts/protoc.sh [OUT_DIR]     default: app/api/proto itself
# tests/api/test_proto.py runs it into a temporary directory and requires the same files.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
src=app/api/proto
out=${1:-$src}
mkdir -p "$out"
"$PYTHON" -m grpc_tools.protoc -I "$src" --python_out="$out" --pyi_out="$out" "$src/model_config.proto"
"$PYTHON" -m grpc_tools.protoc -I "$src" --python_out="$out" --pyi_out="$out" --grpc_python_out="$out" \
  "$src/grpc_service.proto"
# protoc writes the import of model_config as a top-level module; inside the package it is a sibling.
for f in "$out/grpc_service_pb2.py" "$out/grpc_service_pb2.pyi" "$out/grpc_service_pb2_grpc.py"; do
  sed -i -E 's/^import (model_config_pb2|grpc_service_pb2) as /from app.api.proto import \1 as /' "$f"
done
