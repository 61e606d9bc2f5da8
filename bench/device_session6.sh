#!/bin/bash
# Session 6's GPU measurements in one call (after `source .dev/unpack.sh`): each step bounded, its
# log kept under $OUT. Usage: bash bench/device_session6.sh
filter() { grep -v '^Module\|^Warp\|^   [A-Z]\|^     "\|nvjpeg2k\|nvtiff\|nvTIFF\|Note: If\|ERROR\|WARNING'; }
step() {  # step NAME SECONDS COMMAND...
  local name=$1 secs=$2; shift 2
  echo "== $name ($(date -u +%H:%M:%S))"
  timeout "$secs" "$@" 2>&1 | filter | tee "$OUT/$name.log"
}
nvidia-smi --query-gpu=name,clocks.max.sm --format=csv,noheader
step pipeline_jpeg 200 python3 bench/bench_pipeline.py --device cuda --jpegs 500 --tiffs 0 --frames 0 --work /tmp/pipe
step probe_jpeg_split 80 python3 bench/probe_jpeg_split.py --n 64 --reps 5
step correct_check 50 python3 bench/bench_correct.py --sections check --frames 8 --reps 20
step diag_texture 50 python3 bench/diag_texture.py --frames 8 --reps 20
step correct_resident 100 python3 bench/bench_correct.py --sections resident,baselines --frames 8 --reps 20
