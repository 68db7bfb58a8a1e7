# The device-parametrised tests of kernels/, ops/ and runtime on CUDA (after `. scripts/gpu/env.sh`); marks a failure.
# Only a failing test marks /tmp/kernels_failed (env.sh then swaps in .device/prekern): a run cut off by the
# time limit (rc 124) says so and leaves the kernels as they are (on 2026-12-15 the ~120 tests needed more
# than 90 s on an H200 with a cold Warp cache, and a timeout taken for a failure benchmarked the old kernels).
# No -x, one line per failure or error (-rfE --tb=line): on 2026-12-21 -x and a short tail hid the size of the one
# failure and whatever came after it.
timeout "${1:-240}" python3 -m pytest -q -rfE --tb=line -p no:cacheprovider \
  tests/kernels tests/ops tests/test_runtime.py -k cuda 2>&1 | grep -v -i warn | tail -25
rc=${PIPESTATUS[0]}
if [ "$rc" = 124 ]; then echo "CUDA kernel tests: cut off after ${1:-240} s (not a failure; kernels kept)"
elif [ "$rc" != 0 ]; then touch /tmp/kernels_failed; echo "CUDA kernel tests FAILED (rc $rc)"; fi
