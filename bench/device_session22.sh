#!/bin/bash
# Session 22's GPU measurements (after `source .dev/unpack.sh`; the bundle with PyAV, OpenImageIO,
# nvImageCodec, imageio-ffmpeg and yappi). "overlap": 4K I420 and NV12 batches at the defaults with
# the chroma launch on its own stream or not (Yuv420Corrector overlap), beside the copy; "procs":
# the JPEG folder job over 1-3 processes on one GPU (bench/probe_processes.py, never run on a GPU
# before); "profile": the JPEG folder job under yappi; "jpeg", "tiff", "video": bench_pipeline's rows;
# "formats", "resident": bench_correct's rows; "yuv": bench_correct's YUV rows alone (--quick).
# Usage: bash bench/device_session22.sh [STEP ...]   (steps: overlap procs profile jpeg tiff video startup stages decoders startprof jpegcli jpeg10k smallcli yuv formats resident)
ARGS="$*"
source "$(dirname "$0")/device_lib.sh"
want overlap && step diag_overlap 200 python3 bench/diag_quad.py --overlap --reps 20 --calls 10
want procs && step procs 200 python3 bench/probe_processes.py --jpegs 500 --procs 1,2,3
want profile && step profile 150 python3 bench/probe_jpeg_profile.py --jpegs 500
if want startup; then
  step startup_1 120 python3 bench/probe_startup.py
  step startup_2 120 python3 bench/probe_startup.py
fi
if want stages; then
  step startup_stages_1 120 python3 bench/probe_startup.py --stages
  step startup_stages_2 120 python3 bench/probe_startup.py --stages
fi
want decoders && step startup_decoders 120 python3 bench/probe_startup.py --decoders
want startprof && step startup_profile 120 python3 bench/probe_startup.py --profile
want jpegcli && step pipeline_jpeg_cli 400 python3 bench/bench_pipeline.py --device cuda --jpegs 3000 --tiffs 0 --frames 0 --jpeg-rows cli --work /tmp/pipe
want jpeg10k && step pipeline_jpeg_10k 500 python3 bench/bench_pipeline.py --device cuda --jpegs 10000 --tiffs 0 --frames 0 --jpeg-rows cli --cli-procs 1,1,4,1,4 --work /tmp/pipe
want smallcli && for nj in 100 500 1500; do step pipeline_jpeg_cli_$nj 200 python3 bench/bench_pipeline.py --device cuda --jpegs $nj --tiffs 0 --frames 0 --jpeg-rows cli --cli-procs 1,1,1 --cli-codecs auto,cpu --work /tmp/pipe; done
want yuv && step correct_yuv 200 python3 bench/bench_correct.py --sections formats --quick --reps 20 --calls 10
want jpeg && step pipeline_jpeg 400 python3 bench/bench_pipeline.py --device cuda --jpegs 500 --tiffs 0 --frames 0 --work /tmp/pipe
want tiff && step pipeline_tiff 200 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 200 --frames 0 --work /tmp/pipe
want video && step pipeline_video 200 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 0 --frames 600 --work /tmp/pipe
want formats && step correct_formats 420 python3 bench/bench_correct.py --sections formats --reps 20 --calls 10
want resident && step correct_resident 300 python3 bench/bench_correct.py --sections check,resident,baselines --quick --reps 20 --calls 10
