#!/bin/bash
# Session 11's GPU measurements (after `source .dev/unpack.sh`): first the JPEG folder job under
# yappi (bench/probe_jpeg_profile.py: which threads and functions hold the interpreter; its wheel
# travels in .devx/), then session 9's steps, still unrun: the JPEG rows with the first-batch A/B,
# the job over 1-3 processes on one GPU, the TIFF and video rows.
# "kernel": the check rows and the resident 4K rows with NPP beside them, among them the guard
# variant of the strip kernel (session 11: no image beyond the radial fold or the horizon).
# "png" (session 13): a folder of 1080p PNGs at the new default zlib level beside cv2's loop.
# Usage: bash bench/device_session11.sh [STEP ...]   (steps: profile kernel jpeg procs tiff video png)
ARGS="$*"
source "$(dirname "$0")/device_lib.sh"
if want profile; then
  python3 -c "import yappi" 2>/dev/null || python3 -m pip install -q --no-index --no-deps --target /tmp/site .devx/yappi-*.whl
  step profile 150 python3 bench/probe_jpeg_profile.py --jpegs 500
fi
want kernel && step correct 240 python3 bench/bench_correct.py --sections check,resident,baselines
want jpeg && step pipeline_jpeg 200 python3 bench/bench_pipeline.py --device cuda --jpegs 500 --tiffs 0 --frames 0 --work /tmp/pipe
want procs && step procs 150 python3 bench/probe_processes.py --jpegs 500 --procs 1,2,3
want tiff && step pipeline_tiff 130 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 200 --frames 0 --work /tmp/pipe
want video && step pipeline_video 200 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 0 --frames 600 --work /tmp/pipe
want png && step pipeline_png 150 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 0 --pngs 200 --frames 0 --work /tmp/pipe
