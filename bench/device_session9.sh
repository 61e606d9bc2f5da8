#!/bin/bash
# Session 9's GPU measurements in one call (after `source .dev/unpack.sh`): the JPEG folder job
# rows (with an A/B of the smaller first batches), the same job split over 1-3 processes on one GPU
# (is one interpreter the limit?), then the TIFF and video rows again. Each step bounded, its log kept under $OUT.
# Usage: bash bench/device_session9.sh [STEP ...]   (steps: jpeg procs tiff video)
ARGS="$*"
source "$(dirname "$0")/device_lib.sh"
want jpeg && step pipeline_jpeg 200 python3 bench/bench_pipeline.py --device cuda --jpegs 500 --tiffs 0 --frames 0 --work /tmp/pipe
want procs && step procs 150 python3 bench/probe_processes.py --jpegs 500 --procs 1,2,3
want tiff && step pipeline_tiff 130 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 200 --frames 0 --work /tmp/pipe
want video && step pipeline_video 200 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 0 --frames 600 --work /tmp/pipe
