#!/bin/bash
# Session 18's GPU measurements (after `source .dev/unpack.sh`): the frames-a-thread rows of the
# strip kernel beside the default, the copy and NPP ("rgb": check, resident and baselines rows;
# "formats": 1080p, RGBA, bicubic, u16, f32 and both YUV layouts), then session 16's other steps.
# "quick": only the rows that decide the frames-a-thread and words defaults (4K RGB and YUV: since
# session 19 Corrector.tune over every candidate, about 16 builds for RGB and 13 a YUV plane), with
# the check rows, the copy and NPP, for a machine with little device time left.
# Usage: bash bench/device_session18.sh [STEP ...]   (steps: quick rgb formats host jpeg tiff video png)
ARGS="$*"
source "$(dirname "$0")/device_lib.sh"
[[ " $ARGS " == *" quick "* ]] && step correct_quick 540 python3 bench/bench_correct.py --sections check,resident,baselines,formats --quick --reps 20
want rgb && step correct_rgb 420 python3 bench/bench_correct.py --sections check,resident,baselines
want formats && step correct_formats 420 python3 bench/bench_correct.py --sections formats
want host && step correct_host 120 python3 bench/bench_correct.py --sections host
want jpeg && step pipeline_jpeg 200 python3 bench/bench_pipeline.py --device cuda --jpegs 500 --tiffs 0 --frames 0 --work /tmp/pipe
want tiff && step pipeline_tiff 130 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 200 --frames 0 --work /tmp/pipe
want video && step pipeline_video 200 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 0 --frames 600 --work /tmp/pipe
want png && step pipeline_png 150 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 0 --pngs 200 --frames 0 --work /tmp/pipe
