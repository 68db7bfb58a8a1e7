# Source on the GPU machine (Python 3.12, torch preinstalled, no package index), from the repo root:
#   . scripts/gpu/env.sh
# Warp comes from .device (see ../shared/device/README.md); the package is made importable without an
# install by a copy whose focusgs_warp/kernels points at kernels/ (pyproject's package-dir mapping).
# Wheels carried in .device/wheels or .device/pywheels are unpacked onto the path. If an earlier call on
# this machine found the CUDA kernel tests failing (/tmp/kernels_failed) and .device/prekern was carried,
# that copy of focusgs_warp + kernels is used instead (and said so).
. .device/setup_warp.sh
src="$PWD"
if [ -f /tmp/kernels_failed ] && [ -d .device/prekern ]; then src="$PWD/.device/prekern"; echo "env: using .device/prekern"; fi
rm -rf /tmp/pkg && mkdir -p /tmp/pkg && cp -r "$src/focusgs_warp" /tmp/pkg/ && ln -s "$src/kernels" /tmp/pkg/focusgs_warp/kernels
for whl in .device/wheels/*.whl .device/pywheels/*.whl; do [ -f "$whl" ] && python3 -m zipfile -e "$whl" /tmp/site/; done
export PYTHONPATH="/tmp/pkg:/tmp/site${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1 WARP_CACHE_PATH=/tmp/warp-cache
focusgs() { python3 -m focusgs_warp.cli "$@"; }
