#!/usr/bin/env bash
# The engine on a GPU: the exactness tests on every GPU `rtecl devices` lists (emulators left
# out), then the same frame on every CPU runtime that builds and each GPU side by side,
# counters compared bit for bit.
#   benchmarks/gpu_check.sh [gpu_check.py options]     (RTECL_SCENES: where the meshes are)
set -uo pipefail
cd "$(dirname "$0")/.."
export RTECL_SCENES="${RTECL_SCENES:-$(cd .. && pwd)/shared/scenes}"
rtecl devices
status=0
gpus=$(python - <<'PY'
import pyopencl as cl
from rtecl.device import all_devices
from rtecl.opencl.probe import is_emulator
print(" ".join(str(i) for i, d in enumerate(all_devices()) if d.type & cl.device_type.GPU and not is_emulator(d)))
PY
)
for i in $gpus; do
    echo "== exactness tests on device $i"
    RTECL_DEVICE=$i python -m pytest -q tests/test_engine.py tests/test_units.py tests/test_traversal.py tests/test_cross_runtime.py \
        tests/test_twolevel.py || status=1
done
python benchmarks/gpu_check.py "$@" || status=1
exit $status
