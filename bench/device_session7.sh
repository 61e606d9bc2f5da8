#!/bin/bash
# Session 7's GPU measurements of the Warp JPEG encoder in one call (after `source .dev/unpack.sh`),
# each step bounded, its log kept under $OUT. Usage: bash bench/device_session7.sh
F='^Module\|^Warp\|^   [A-Z]\|^     "\|^     /\|nvjpeg2k\|nvtiff\|nvTIFF\|Note: If\|ERROR\|WARNING\|Failed to load\|outputs vs'
step() {  # step NAME SECONDS COMMAND...
  local name=$1 secs=$2; shift 2
  echo "== $name ($(date -u +%H:%M:%S))"
  timeout "$secs" "$@" 2>&1 | grep -v "$F" | tee "$OUT/$name.log"
}
nvidia-smi --query-gpu=name,clocks.max.sm --format=csv,noheader
step jpeg_encode 150 python3 bench/bench_jpeg_encode.py --n 64 --reps 7
step pipeline_jpeg 240 python3 bench/bench_pipeline.py --device cuda --jpegs 500 --tiffs 0 --frames 0 --work /tmp/pipe
