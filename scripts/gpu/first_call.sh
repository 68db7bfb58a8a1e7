# The first call on a fresh GPU machine (carrying .device/warp.so.xz.part.aa, warp_py.tar.xz, parts.sha256,
# setup_warp.sh and .device/usd; ~64 MB with the tree, so .device/pywheels (pytest) travels with part.ab): stages
# Warp's first half, unpacks usd-core, then uses the rest of the call for what needs neither Warp nor gsplat: the
# paper U-Net probe (eager, channels-last, the norms in bf16, all-joint attention, torch.compile; ~3 min). The
# second call carries part.ab (and .device/gsplat and .device/pywheels for scripts/gpu/bench_call.sh), or trains
# straight away (docs/results/gpu_h200.md, "The next GPU session").
. scripts/gpu/env.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python3 -c "import sys, torch, pxr; print('python', sys.version.split()[0], 'torch', torch.__version__, 'usd-core ok')"
timeout 200 python3 scripts/gpu/unet_probe.py --out $OUT/unet_probe.json 2>&1 | grep -v -i warn | tail -30
