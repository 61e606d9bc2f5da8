#!/bin/bash
# Session 16's GPU measurements (after `source .dev/unpack.sh`). "kernel": every bench_correct
# section but host-fed (check rows, resident 4K rows with NPP, torch and cv2 beside them, the
# hoist variant of the strip kernel, formats with the YUV rows at 4 / 8 / 16 px a thread);
# "host": the host-fed rows; then session 11's still unrun steps (jpeg, profile, procs, tiff,
# video, png).
# Usage: bash bench/device_session16.sh [STEP ...]   (steps: kernel host jpeg profile procs tiff video png)
ARGS="$*"
source "$(dirname "$0")/device_lib.sh"
want kernel && step correct 300 python3 bench/bench_correct.py --sections check,resident,baselines,formats
want host && step correct_host 120 python3 bench/bench_correct.py --sections host
want jpeg && step pipeline_jpeg 200 python3 bench/bench_pipeline.py --device cuda --jpegs 500 --tiffs 0 --frames 0 --work /tmp/pipe
if want profile; then
  python3 -c "import yappi" 2>/dev/null || python3 -m pip install -q --no-index --no-deps --target /tmp/site .devx/yappi-*.whl
  step profile 150 python3 bench/probe_jpeg_profile.py --jpegs 500
fi
want procs && step procs 150 python3 bench/probe_processes.py --jpegs 500 --procs 1,2,3
want tiff && step pipeline_tiff 130 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 200 --frames 0 --work /tmp/pipe
want video && step pipeline_video 200 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 0 --frames 600 --work /tmp/pipe
want png && step pipeline_png 150 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 0 --pngs 200 --frames 0 --work /tmp/pipe
