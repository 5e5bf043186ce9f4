#!/usr/bin/env bash
# Fuzzes every parser of the loader for a fixed budget: `fuzz/run.sh [SECONDS_PER_TARGET]`
# (default 60). Needs a nightly toolchain (`rustup toolchain install nightly`) and cargo-fuzz
# (`cargo install cargo-fuzz`); seeds come from fuzz/make_seeds.py (numpy, OpenCV). A crash is
# saved under fuzz/artifacts/TARGET/ and stops the run with a non-zero exit.
set -euo pipefail
cd "$(dirname "$0")"
budget=${1:-60}
python=${PYTHON:-../.venv/bin/python}
[ -x "$python" ] || python=python3
"$python" make_seeds.py corpus
# Frames a fuzzer's header may ask for stay far below libFuzzer's 2 GB memory limit.
export COMPASS_MAX_FRAME_BYTES=$((64 << 20)) COMPASS_MAX_FILE_BYTES=$((16 << 20))
for target in decode_npy decode_png decode_jpeg text_files manifest; do
  echo "== $target (${budget} s)"
  cargo +nightly fuzz run "$target" "corpus/$target" -- -max_total_time="$budget" -max_len=65536 -print_final_stats=1 2>&1 \
    | grep -E "^(#[0-9]+ +DONE|stat::number_of_executed_units|stat::peak_rss_mb|==|SUMMARY|Done)" || true
  if [ -n "$(ls -A "artifacts/$target" 2>/dev/null)" ]; then
    echo "$target: crash inputs in fuzz/artifacts/$target"; exit 1
  fi
done
echo "== annotations (${budget} s, Python)"
"$python" annotations.py --seconds "$budget"
echo "no crash in any target"
