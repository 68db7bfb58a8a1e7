# Two rows trained side by side on one GPU inside one call (after `. scripts/gpu/env.sh`), then evaluated;
# usage: bash scripts/gpu/train_two.sh STEPS MINUTES   (the first row's weights come back for the demo)
steps=${1:-2000}; minutes=${2:-7}
timeout 60 python3 -m focusgs_warp.cli bench data --device cuda --resolution 112x200 224x400 --scenes 8 --workers 16 \
  --warmup 3 --repeats 10 --scene-dir /tmp/focusgs_run/bench_streets --out /tmp/bench_data.json 2>&1 | grep -v -i warn | tail -5
python3 scripts/gpu_train.py --row focusgs --out $OUT/focusgs --minutes $minutes --bf16-check trainer.max_steps=$steps \
  > /tmp/focusgs.out 2>&1 &
python3 scripts/gpu_train.py --row pixel_baseline --out $OUT/pixel_baseline --minutes $minutes --no-weights \
  trainer.max_steps=$steps > /tmp/pixel.out 2>&1 &
wait
cp /tmp/bench_data.json $OUT/ 2>/dev/null
tail -5 /tmp/focusgs.out /tmp/pixel.out; tail -3 /tmp/focusgs_run/*.log
python3 -c "
import json
for r in ('focusgs', 'pixel_baseline'):
    s = json.load(open('$OUT/%s/summary.json' % r)); e = s['eval']
    print(r, 'step', s['checkpoint'], 'all', e['all']['psnr'], 'novel', e['novel']['psnr'], 'counts', e['counts'], s.get('bf16'))
"
