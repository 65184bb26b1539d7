#!/usr/bin/env bash
# Regenerates the checked-in gRPC code from protocols/src/gendp_protocols/rpc/gendp_v1.proto.
# Pinned grpcio-tools so the output is reproducible; tests/protocols/test_rpc.py checks it.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
"$PY" -m grpc_tools.protoc -I protocols/src \
  --python_out=protocols/src --pyi_out=protocols/src --grpc_python_out=protocols/src \
  protocols/src/gendp_protocols/rpc/gendp_v1.proto
