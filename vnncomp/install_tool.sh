#!/usr/bin/env bash
# VNN-COMP entry point, once: install this toolkit and what verify vnnlib needs (README.md).
#
#   vnncomp/install_tool.sh v1
set -eu
if [ "$#" -ne 1 ] || [ "$1" != "v1" ]; then
    echo "usage: $0 v1" >&2
    exit 1
fi
cd "$(dirname "$0")/.."
"${VNNCOMP_PYTHON:-python3}" -m pip install torch==2.13.0 -e ".[onnx]"
# build reach's C++ kernels now (deeppoly-native, verify's default), not in the first timed
# instance; without a C++ compiler verify runs the torch code, which this line reports
"${VNNCOMP_PYTHON:-python3}" -c "from reach import native; print('reach native kernels:', native.unavailable() or 'built')"
