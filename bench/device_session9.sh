#!/bin/bash
# Session 9's GPU measurements in one call (after `source .dev/unpack.sh`): the JPEG folder job
# split over 1-3 processes on one GPU (is one interpreter the limit?), then the video and TIFF
# pipeline rows again. Each step bounded, its log kept under $OUT.
# Usage: bash bench/device_session9.sh [STEP ...]   (steps: procs video tiff jpeg)
ARGS="$*"
source "$(dirname "$0")/device_lib.sh"
want procs && step procs 280 python3 bench/probe_processes.py --jpegs 500 --procs 1,2,3
want video && step pipeline_video 300 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 0 --frames 600 --work /tmp/pipe
want tiff && step pipeline_tiff 300 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 200 --frames 0 --work /tmp/pipe
want jpeg && step pipeline_jpeg 300 python3 bench/bench_pipeline.py --device cuda --jpegs 500 --tiffs 0 --frames 0 --work /tmp/pipe
