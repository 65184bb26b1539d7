#!/usr/bin/env bash
# Regenerates the checked-in gRPC code from protocols/src/gendp_protocols/rpc/gendp_v1.proto.
# Pinned grpcio-tools (1.85.4) so the output is reproducible; tests/protocols/test_rpc.py
# regenerates into a temporary directory and compares.
#
#   scripts/gen_proto.sh            # rewrite protocols/src/gendp_protocols/rpc/gendp_v1_pb2*.py*
#   scripts/gen_proto.sh OUT_DIR    # write OUT_DIR/gendp_protocols/rpc/... instead
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${1:-protocols/src}
mkdir -p "$OUT"
"$PY" -m grpc_tools.protoc -I protocols/src \
  --python_out="$OUT" --pyi_out="$OUT" --grpc_python_out="$OUT" \
  protocols/src/gendp_protocols/rpc/gendp_v1.proto
