# Issue 13 measurements on one GPU (run after `. scripts/gpu/env.sh`); JSON and logs under $OUT.
set -x
focusgs bench model --rows pixel_baseline,focusgs,omni_like --precision fp32,bf16 --repeats 5 --train-step \
    --out $OUT/model_default.json 2>&1 | grep -v Warning | tail -12
for scope in "[joint,joint,joint,joint]" "[view,view,view,view]"; do
  focusgs bench model --rows focusgs --precision bf16 --repeats 5 --train-step --set "pixel.attn_scopes=$scope" \
      --tag "scopes=$scope" --out "$OUT/model_scope_$(echo $scope | tr -d '[],')".json 2>&1 | grep -v Warning | tail -4
done
focusgs bench model --rows focusgs --precision fp32,bf16 --repeats 3 --train-step --set pixel.grad_checkpointing=true \
    --tag gradckpt --out $OUT/model_gradckpt.json 2>&1 | grep -v Warning | tail -5
python3 scripts/gpu/profile_model.py --row focusgs --precision bf16 --out $OUT/profile_focusgs_bf16.txt | head -45
