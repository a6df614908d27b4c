#!/usr/bin/env bash
# VNN-COMP entry point, before each instance: read the model and the property as run_instance.sh
# will, with no analysis. A model or property outside what verify reads exits 1 with one line
# saying why, which tells the competition to skip the instance.
#
#   vnncomp/prepare_instance.sh v1 CATEGORY ONNX VNNLIB
set -u
if [ "$#" -ne 4 ] || [ "$1" != "v1" ]; then
    echo "usage: $0 v1 CATEGORY ONNX VNNLIB (got $# arguments, version '${1:-}')" >&2
    exit 1
fi
TOOL_DIR=$(cd "$(dirname "$0")/.." && pwd)
export PYTHONPATH="$TOOL_DIR${PYTHONPATH:+:$PYTHONPATH}"
exec "${VNNCOMP_PYTHON:-python3}" - "$3" "$4" <<'PY'
import sys

from reach.vnnlib import read_vnnlib
from verify.decide import BAD_INPUT, load_model

try:
    load_model(sys.argv[1])
    read_vnnlib(sys.argv[2])
except BAD_INPUT as e:
    print(f"prepare_instance: {e}", file=sys.stderr)
    sys.exit(1)

from reach import native

native.library()  # reach's C++ kernels built (or found in their cache) outside the instance's time
PY
