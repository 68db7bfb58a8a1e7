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
# WORK=/tmp/pair puts the work folder there instead of a fresh mktemp one. RESUME_A=1 (with WORK, in a later call on
# the same warm machine, same arguments and EXTRA / EXTRA_A) continues ROW_A alone from its last checkpoint there
# (ROW_B, which finished or stopped in the first call, is not trained again), then scores both rows at the highest
# step both reached: on hosts where ROW_A stopped at step 500 beside the pixel baseline (2026-12-25), the second call
# takes FocusGS further with the GPU to itself. It sends back ROW_A's files and equal_steps.json.
steps=${1:-2000}; minutes=${2:-7}; ra=${3:-focusgs}; rb=${4:-pixel_baseline}
a=${ra#*:}; ra=${ra%%:*}; b=${rb#*:}; rb=${rb%%:*}
if [ "$a" = "$b" ]; then echo "train_two: the two runs need distinct names (ROW:NAME), got $a twice"; exit 2; fi
if [ -n "${RESUME_A:-}" ] && [ -z "${WORK:-}" ]; then
  echo "train_two: RESUME_A needs WORK, the first call's work folder (a fresh one holds nothing to resume)"; exit 2
fi
if [ -n "${RESUME_A:-}" ] && [ ! -d "${WORK}/$a/checkpoints" ]; then
  echo "train_two: RESUME_A: no checkpoints of $a in WORK=$WORK to resume"; exit 2
fi
work=${WORK:-$(mktemp -d /tmp/focusgs_run.XXXX)}; mkdir -p "$work"; echo "train_two: work folder $work"
keep="trainer.checkpoint_every=100 trainer.keep_checkpoints=null"  # every 100 steps, for the equal-step eval
resume=${RESUME_A:+--resume}; rows="$a"
python3 scripts/gpu_train.py --row $ra --name $a --work $work --out $OUT/$a --minutes $minutes --bf16-check $resume \
  trainer.max_steps=$steps $keep ${EXTRA:-} ${EXTRA_A:-} > $work/$a.out 2>&1 &
if [ -z "$resume" ]; then  # ROW_B trains in the first call only
  python3 scripts/gpu_train.py --row $rb --name $b --work $work --out $OUT/$b --minutes $minutes --no-weights \
    trainer.max_steps=$steps $keep ${EXTRA:-} > $work/$b.out 2>&1 &
  rows="$a $b"
fi
wait
tail -n 5 $work/$a.out $work/$b.out; tail -n 3 $work/*.log
python3 scripts/equal_steps.py --work $work --rows $a,$b --out $OUT/equal_steps.json 2>&1 | grep -v -i warn | tail -n 3
python3 -c "
import json
for r in '$rows'.split():
    s = json.load(open('$OUT/%s/summary.json' % r)); e = s['eval']
    print(r, 'step', s['checkpoint'], 'all', e['all']['psnr'], 'novel', e['novel']['psnr'], 'counts', e['counts'], s.get('bf16'))
"
