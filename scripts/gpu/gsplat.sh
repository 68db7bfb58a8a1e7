# gsplat 1.5.3 from wheels carried in .device/gsplat (source it after `. .device/setup_warp.sh`):
# unpacks them onto /tmp/gs, puts ninja on PATH and builds gsplat's CUDA extension once per machine
# (~100 s; torch caches it under ~/.cache/torch_extensions while the machine stays up). gsplat goes onto
# PYTHONPATH only once it imports built, so a later command never starts a build inside a timed bench.
if [ -d .device/gsplat ] && [ ! -d /tmp/gs/gsplat ]; then
  for whl in .device/gsplat/*.whl; do python3 -m zipfile -e "$whl" /tmp/gs/; done
  chmod +x /tmp/gs/ninja/data/bin/ninja
fi
export PATH="/tmp/gs/ninja/data/bin:$PATH" TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=16
if PYTHONPATH="/tmp/gs${PYTHONPATH:+:$PYTHONPATH}" timeout "${1:-300}" python3 -c \
    "import sys, gsplat.cuda._backend as b; sys.exit(b._C is None)" > /tmp/gsplat_build.log 2>&1; then
  export PYTHONPATH="${PYTHONPATH:+$PYTHONPATH:}/tmp/gs"; echo "gsplat: built"
else
  echo "gsplat: not available"; tail -3 /tmp/gsplat_build.log
fi
