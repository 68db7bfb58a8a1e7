# Source on the GPU machine (Python 3.12, torch preinstalled, no package index), from the repo root:
#   . scripts/gpu/env.sh
# Warp comes from .device (see ../shared/device/README.md); the package is made importable without an
# install by a copy whose focusgs_warp/kernels points at kernels/ (pyproject's package-dir mapping).
. .device/setup_warp.sh
rm -rf /tmp/pkg && mkdir -p /tmp/pkg && cp -r focusgs_warp /tmp/pkg/ && ln -s "$PWD/kernels" /tmp/pkg/focusgs_warp/kernels
for whl in .device/wheels/*.whl; do [ -f "$whl" ] && python3 -m zipfile -e "$whl" /tmp/site/ ; done 2>/dev/null
export PYTHONPATH="/tmp/pkg:/tmp/site${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1 WARP_CACHE_PATH=/tmp/warp-cache
focusgs() { python3 -m focusgs_warp.cli "$@"; }
