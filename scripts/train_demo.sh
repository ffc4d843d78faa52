#!/usr/bin/env bash
# Reproduce the bundled demo model (model/weights_demo): synthetic data, training, evaluation.
#
#   scripts/train_demo.sh [DATA_DIR] [RUN_DIR]      (defaults: data/, out/train_demo/)
#
# Everything runs on the CPU. On the 2 cores it was made on, the data took ~1 h per set of 1,500
# samples and the five training stages ~3 h; the numbers in model/weights_demo/README.md come
# from exactly these commands.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
DATA=${1:-data}
RUN=${2:-out/train_demo}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}

# 1. Data (docs/DATASET.md): training seed 1000; held out (never used in training): seed 99, and
#    the larger seed-98 set made after training.
[ -f "$DATA/train_a/meta.json" ] || \
  $PY -m synth --out "$DATA/train_a" --count 1500 --seed 1000 --size 160x120 --threads 1
[ -f "$DATA/val/meta.json" ] || \
  $PY -m synth --out "$DATA/val" --count 120 --seed 99 --size 160x120 --threads 1
[ -f "$DATA/test98/meta.json" ] || \
  $PY -m synth --out "$DATA/test98" --count 300 --seed 98 --size 160x120 --threads 1

# 2. Training, in three phases (model card, "Training"). Our additions to the paper's recipe for
#    this small from-scratch case: the full gradient into the class tokens (--token-grad 1.0)
#    and the auxiliary FoV term (--fov-weight).
#  a) From scratch on the pinhole and fisheye samples only: a ViT-Tiny-width encoder (C=192,
#     8 blocks, 3 heads) and a D=96 decoder at 112x84, batch 4, AdamW lr 3e-4 (warm-up 300,
#     cosine), EMA 0.999. With the panoramas in the batches from the start, this camera head
#     settles on one FoV for every image (model card, "What we found").
$PY -m training.train --data "$DATA/train_a" --groups pinhole,fisheye --out "$RUN/stage1" --arch c192-l8-h3-d96 \
  --size 112x84 --batch 4 --steps 12500 --lr 3e-4 --encoder-lr 3e-4 --warmup 300 --ema 0.999 \
  --threads 2 --log-every 100 --save-every 1000 --save-fp16 --demo --seed 0 --token-grad 1.0 \
  --fov-weight 1.0
#  b) Then all three groups, panoramas in their own 2:1 batches (140x70): once pinholes and
#     fisheyes are told apart, the panoramas separate too. Three runs, each from the last.
ALL=(--size 112x84,140x70 --batch 4 --threads 2 --token-grad 1.0)
$PY -m training.train "${ALL[@]}" --data "$DATA/train_a" --init "$RUN/stage1" --out "$RUN/stage2" \
  --steps 1500 --lr 1e-4 --encoder-lr 1e-4 --warmup 100 --ema 0.995 --log-every 100 \
  --save-every 500 --seed 1 --fov-weight 1.0
$PY -m training.train "${ALL[@]}" --data "$DATA/train_a" --init "$RUN/stage2" --out "$RUN/stage3" \
  --steps 6000 --lr 2e-4 --encoder-lr 2e-4 --warmup 200 --ema 0.998 --log-every 200 \
  --save-every 1000 --seed 2 --fov-weight 1.5 --gt-tau 1500
$PY -m training.train "${ALL[@]}" --data "$DATA/train_a" --init "$RUN/stage3" --out "$RUN/stage4" \
  --steps 12000 --lr 2e-4 --encoder-lr 2e-4 --warmup 200 --ema 0.999 --log-every 200 \
  --save-every 2000 --seed 3 --fov-weight 1.5 --gt-tau 1500 --save-fp16 --demo
#  c) The pinhole FoV is the hardest to read, so stage 5 sees the pinholes twice as often (a
#     second folder listing only the pinholes of train_a) with a stronger FoV term.
[ -f "$DATA/train_a_pinholes/meta.json" ] || $PY - "$DATA/train_a" "$DATA/train_a_pinholes" <<'PY_EOF'
import json, os, sys
src, dst = (os.path.abspath(a) for a in sys.argv[1:])
with open(os.path.join(src, "meta.json")) as fh:
    meta = json.load(fh)
meta["samples"] = [s for s in meta["samples"] if s["group"] == "pinhole"]
meta["count"] = len(meta["samples"])
os.makedirs(dst, exist_ok=True)
for s in meta["samples"]:
    for ext in ("png", "npz", "json"):
        link = os.path.join(dst, f"{s['id']}.{ext}")
        if not os.path.lexists(link):
            os.symlink(os.path.join(src, f"{s['id']}.{ext}"), link)
with open(os.path.join(dst, "meta.json"), "w") as fh:
    json.dump(meta, fh)
PY_EOF
$PY -m training.train "${ALL[@]}" --data "$DATA/train_a" "$DATA/train_a_pinholes" --init "$RUN/stage4" \
  --out "$RUN/final" --steps 12000 --lr 1.5e-4 --encoder-lr 1.5e-4 --warmup 200 --ema 0.999 \
  --log-every 200 --save-every 2000 --seed 4 --fov-weight 2.0 --gt-tau 300 --save-fp16 --demo
RUN="$RUN/final"

# 3. Held-out evaluation next to the baselines of train_a: constant (mean camera, mean distance)
#    and per-group (the same means per metric group, told the group); then the camera checks of
#    of the model card from the per-sample CSV: median hFoV error per group, the panoramas' hFoV.
for SET in val test98; do
  $PY -m training.evaluate --weights "$RUN" --baseline "$DATA/train_a" --data "$DATA/$SET" \
    --csv "$RUN/eval_$SET.csv" --plot "$RUN/eval_$SET.png" --quiet | tee "$RUN/eval_$SET.txt"
  $PY - "$RUN/eval_$SET.csv" <<'EOF' | tee -a "$RUN/eval_$SET.txt"
import csv, sys
import numpy as np
rows = list(csv.DictReader(open(sys.argv[1])))
for model in dict.fromkeys(r["model"] for r in rows):
    for group in ("S.FoV", "L.FoV", "Pano"):
        sel = [r for r in rows if r["model"] == model and r["group"] == group]
        if not sel:
            continue
        err = np.array([float(r["hfov_err_pct"]) for r in sel])
        pred = np.array([float(r["hfov_pred_deg"]) for r in sel])
        print(f"{model:>12} {group:5} n={len(sel):3d}  hFoV error median {np.median(err):6.1f} %  "
              f"p90 {np.percentile(err, 90):6.1f} %   predicted hFoV median {np.median(pred):6.1f} deg "
              f"(min {pred.min():.1f}, max {pred.max():.1f})")
EOF
done

# 4. Ship: the model card (model/weights_demo/README.md) is written by hand from eval_val.txt and eval_test98.txt.
mkdir -p model/weights_demo
cp "$RUN/config.json" "$RUN/model.safetensors" model/weights_demo/
