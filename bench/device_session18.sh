#!/bin/bash
# Session 18's GPU measurements (after `source .dev/unpack.sh`): the frames-a-thread rows of the
# strip kernel beside the default, the copy and NPP ("rgb": check, resident and baselines rows;
# "formats": 1080p, RGBA, bicubic, u16, f32 and both YUV layouts), then session 16's other steps.
# Usage: bash bench/device_session18.sh [STEP ...]   (steps: rgb formats host jpeg tiff video png)
ARGS="$*"
source "$(dirname "$0")/device_lib.sh"
want rgb && step correct_rgb 420 python3 bench/bench_correct.py --sections check,resident,baselines
want formats && step correct_formats 420 python3 bench/bench_correct.py --sections formats
want host && step correct_host 120 python3 bench/bench_correct.py --sections host
want jpeg && step pipeline_jpeg 200 python3 bench/bench_pipeline.py --device cuda --jpegs 500 --tiffs 0 --frames 0 --work /tmp/pipe
want tiff && step pipeline_tiff 130 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 200 --frames 0 --work /tmp/pipe
want video && step pipeline_video 200 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 0 --frames 600 --work /tmp/pipe
want png && step pipeline_png 150 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 0 --pngs 200 --frames 0 --work /tmp/pipe
