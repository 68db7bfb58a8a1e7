# The device-parametrised tests of kernels/ and ops/ on CUDA (after `. scripts/gpu/env.sh`); marks failure.
timeout "${1:-150}" python3 -m pytest -q -x -p no:cacheprovider tests/kernels tests/ops -k cuda 2>&1 | tail -6
[ "${PIPESTATUS[0]}" = 0 ] || { touch /tmp/kernels_failed; echo "CUDA kernel tests FAILED"; }
