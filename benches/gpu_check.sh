#!/usr/bin/env bash
# The training step on a GPU, as one script a person with a CUDA machine runs:
#   benches/gpu_check.sh          # the paper-sized configuration on CUDA (a few minutes on one H100)
#   benches/gpu_check.sh --cpu    # the same steps, tiny and on the CPU (checks the script itself)
# It pretrains `--scale paper` (128x128, full-width encoders, batch 16) for STEPS steps in
# bfloat16: as the default runs, with the 3-D convolutions channels-last (--layout), and with
# torch.compile; prints clips/s of the step, the share of time spent waiting for the loader and
# the peak GPU memory of each (benches/summarise_run.py), then times the loader alone at 1..16
# threads (benches/loader_vs_torch.py --threads) and says how many loader cores the fastest of
# the three steps needs, decoding and from a prepared cache. Record what it prints in
# benches/RESULTS.md with the machine.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-runs/gpu_check}
if [ "${1:-}" = "--cpu" ]; then
  device=cpu steps=${STEPS:-4} threads=2 thread_list=1,2
  shape=(--size 32x32 --width 0.125 --batch-size 2 --blocks 3 --precision bf16)
  compile=(--compile --compile-backend aot_eager)
  bench=(--rounds 1 --repeats 1 --batches 2 --frames 24 --data "$OUT/bench-data")
else
  "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA device: run with --cpu to check the script')"
  device=cuda steps=${STEPS:-300} threads=${THREADS:-16}
  thread_list=$("$PY" -c "import os; n = os.cpu_count() or 1; print(','.join(str(t) for t in (1, 2, 4, 8, 16) if t <= n))")
  shape=()
  compile=(--compile)
  bench=(--rounds 3 --frames 280)  # an epoch of 33 batches: 16 workers warm up for 16 and are timed over 16
fi
rm -rf "$OUT"
common=(--scale paper --device "$device" --max-steps "$steps" --threads "$threads" --save-every 0 --quiet)
echo "== pretrain, bf16, eager ($steps steps on $device)"
"$PY" -m compass.pretrain "${common[@]}" "${shape[@]}" --out "$OUT/bf16"
echo "== pretrain, bf16, channels-last"
"$PY" -m compass.pretrain "${common[@]}" "${shape[@]}" --layout channels-last --out "$OUT/bf16_channels_last"
echo "== pretrain, bf16, torch.compile"
"$PY" -m compass.pretrain "${common[@]}" "${shape[@]}" "${compile[@]}" --out "$OUT/bf16_compile"
echo "== summary"
runs=("$OUT/bf16" "$OUT/bf16_channels_last" "$OUT/bf16_compile")
"$PY" benches/summarise_run.py "${runs[@]}"
echo "== the loader alone at threads $thread_list"
"$PY" benches/loader_vs_torch.py --threads "$thread_list" "${bench[@]}" > "$OUT/loader.txt"
grep -E "^(scaling|best DataLoader|RESULT|compass|per core)" "$OUT/loader.txt"
echo "== loader cores to feed the fastest step"
"$PY" benches/summarise_run.py --feed "$OUT/loader.txt" "${runs[@]}"
