# gsplat 1.5.3 from wheels carried in .device/gsplat (source after `. scripts/gpu/env.sh` or alone):
# unpacks them onto /tmp/gs, puts ninja on PATH and builds gsplat's CUDA extension once per machine
# (~100 s; torch caches it under ~/.cache/torch_extensions while the machine stays up).
if [ -d .device/gsplat ] && [ ! -d /tmp/gs/gsplat ]; then
  for whl in .device/gsplat/*.whl; do python3 -m zipfile -e "$whl" /tmp/gs/; done
  chmod +x /tmp/gs/ninja/data/bin/ninja
fi
export PATH="/tmp/gs/ninja/data/bin:$PATH" PYTHONPATH="${PYTHONPATH:+$PYTHONPATH:}/tmp/gs"
export TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=16
timeout "${1:-300}" python3 -c "import gsplat.cuda._backend as b; print('gsplat built:', b._C is not None)" 2>&1 | tail -3
