# Two rows trained side by side on one GPU inside one call (after `. scripts/gpu/env.sh`), then evaluated at
# each row's last step and at the highest step both reached (scripts/equal_steps.py: rows sharing a GPU reach
# different steps; FocusGS about a third of the pixel baseline's at the gpu scale on an H200, 2026-12-15).
# usage: bash scripts/gpu/train_two.sh STEPS MINUTES [ROW_A ROW_B]   (ROW_A's weights come back for the demo)
# Sends back 8 files: ROW_A/{compare.png, summary.json, weights parts x3}, ROW_B/{compare.png, summary.json},
# equal_steps.json. `bash scripts/gpu/train_two.sh 2500 7` trains FocusGS and the pixel baseline.
# EXTRA_A="key=value ..." adds config overrides to ROW_A only (e.g. model.completion.attention.sampler=warp);
# EXTRA="key=value ..." to both rows (e.g. model.pixel.rgb_skip=true).
# Each call trains in a fresh work folder (streets generated again): a second call on a warm machine must not find
# the first call's checkpoints (scripts/gpu_train.py refuses them; on 2026-12-21 it did not, and reported them).
# A row may be given as ROW:NAME (e.g. `focusgs:align focusgs` with EXTRA_A="model.pixel.depth_align=true"): NAME
# names its folders here and under $OUT, so one row can run beside itself with and without an option.
steps=${1:-2000}; minutes=${2:-7}; ra=${3:-focusgs}; rb=${4:-pixel_baseline}
a=${ra#*:}; ra=${ra%%:*}; b=${rb#*:}; rb=${rb%%:*}
if [ "$a" = "$b" ]; then echo "train_two: the two runs need distinct names (ROW:NAME), got $a twice"; exit 2; fi
work=$(mktemp -d /tmp/focusgs_run.XXXX); echo "train_two: work folder $work"
keep="trainer.checkpoint_every=100 trainer.keep_checkpoints=null"  # every 100 steps, for the equal-step eval
python3 scripts/gpu_train.py --row $ra --name $a --work $work --out $OUT/$a --minutes $minutes --bf16-check \
  trainer.max_steps=$steps $keep ${EXTRA:-} ${EXTRA_A:-} > $work/$a.out 2>&1 &
python3 scripts/gpu_train.py --row $rb --name $b --work $work --out $OUT/$b --minutes $minutes --no-weights \
  trainer.max_steps=$steps $keep ${EXTRA:-} > $work/$b.out 2>&1 &
wait
tail -n 5 $work/$a.out $work/$b.out; tail -n 3 $work/*.log
python3 scripts/equal_steps.py --work $work --rows $a,$b --out $OUT/equal_steps.json 2>&1 | grep -v -i warn | tail -n 3
python3 -c "
import json
for r in ('$a', '$b'):
    s = json.load(open('$OUT/%s/summary.json' % r)); e = s['eval']
    print(r, 'step', s['checkpoint'], 'all', e['all']['psnr'], 'novel', e['novel']['psnr'], 'counts', e['counts'], s.get('bf16'))
"
