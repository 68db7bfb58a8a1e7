# Source on the GPU machine (Python 3.12, torch preinstalled, no package index), from the repo root:
#   . scripts/gpu/env.sh
# Warp comes from .device (see ../shared/device/README.md); the package is made importable without an
# install by a copy whose focusgs_warp/kernels points at kernels/ (pyproject's package-dir mapping).
# Wheels carried in .device/wheels or .device/pywheels are unpacked onto the path. If an earlier call on
# this machine found the CUDA kernel tests failing (/tmp/kernels_failed) and .device/prekern was carried,
# that copy of focusgs_warp + kernels is used instead (and said so).
. .device/setup_warp.sh
if [ -f /tmp/kernels_failed ] && [ -d .device/prekern ]; then
  rm -rf focusgs_warp/ops focusgs_warp/runtime.py kernels && cp -r .device/prekern/kernels . \
    && cp -r .device/prekern/focusgs_warp/ops .device/prekern/focusgs_warp/runtime.py focusgs_warp/ && echo "env: using .device/prekern"
fi
ln -sfn "$PWD/kernels" focusgs_warp/kernels  # this copy of the tree only: the package-dir mapping, without an install
for whl in .device/wheels/*.whl .device/pywheels/*.whl; do [ -f "$whl" ] && python3 -m zipfile -e "$whl" /tmp/site/; done
# A wheel repacked as .tar.xz of its unpacked files (usd-core: 16.5 MB instead of 27 MB, so it fits one call beside
# Warp's first chunk): unpacked once per machine; later calls need not carry it.
for tx in .device/usd/*.tar.xz; do
  [ -f "$tx" ] && [ ! -f "/tmp/site/.$(basename "$tx").done" ] && mkdir -p /tmp/site \
    && python3 -c "import sys, tarfile; tarfile.open(sys.argv[1]).extractall('/tmp/site')" "$tx" && touch "/tmp/site/.$(basename "$tx").done"
done
export PYTHONPATH="$PWD:/tmp/site${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1 WARP_CACHE_PATH=/tmp/warp-cache
focusgs() { python3 -m focusgs_warp.cli "$@"; }
