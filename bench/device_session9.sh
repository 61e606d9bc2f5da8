#!/bin/bash
# Session 9's GPU measurements in one call (after `source .dev/unpack.sh`): the JPEG folder job
# split over 1-3 processes on one GPU (is one interpreter the limit?), then the video and TIFF
# pipeline rows again. Each step bounded, its log kept under $OUT.
# Usage: bash bench/device_session9.sh [STEP ...]   (steps: procs video tiff jpeg)
F='^Module\|^Warp\|^   [A-Z]\|^     "\|^     /\|nvjpeg2k\|nvtiff\|nvTIFF\|Note: If\|ERROR\|WARNING\|Failed to load\|outputs vs'
step() {  # step NAME SECONDS COMMAND...
  local name=$1 secs=$2; shift 2
  echo "== $name ($(date -u +%H:%M:%S))"
  timeout "$secs" "$@" 2>&1 | grep -v "$F" | tee "$OUT/$name.log"
}
want() { [ $# -eq 0 ] || [[ " $ARGS " == *" $1 "* ]]; }
ARGS="$*"
nvidia-smi --query-gpu=name,clocks.max.sm --format=csv,noheader
want procs && step procs 280 python3 bench/probe_processes.py --jpegs 500 --procs 1,2,3
want video && step pipeline_video 300 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 0 --frames 600 --work /tmp/pipe
want tiff && step pipeline_tiff 300 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 200 --frames 0 --work /tmp/pipe
want jpeg && step pipeline_jpeg 300 python3 bench/bench_pipeline.py --device cuda --jpegs 500 --tiffs 0 --frames 0 --work /tmp/pipe
