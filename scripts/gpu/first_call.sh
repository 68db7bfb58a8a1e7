# The first call on a fresh GPU machine (carrying .device/warp.so.xz.part.aa, warp_py.tar.xz, parts.sha256,
# setup_warp.sh and .device/gsplat): stages Warp's first half, builds gsplat (~100 s), then uses the rest of the call
# for what needs neither Warp nor gsplat: the paper U-Net probe (eager, channels-last, all-joint attention,
# torch.compile; ~2 min). The second call carries part.ab and runs scripts/gpu/bench_call.sh.
. .device/setup_warp.sh
. scripts/gpu/gsplat.sh 300
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python3 -c "import sys, torch; print('python', sys.version.split()[0], 'torch', torch.__version__)"
timeout 170 python3 scripts/gpu/unet_probe.py --out $OUT/unet_probe.json 2>&1 | grep -E "^\{|torch|Error" | tail -6
