#!/bin/bash
# Session 8's GPU measurements in one call (after `source .dev/unpack.sh`): the disk the outputs go
# to, the GPU TIFF codec, then the folder pipeline (JPEG and TIFF rows beside cv2). Each step is
# bounded and its log kept under $OUT. Usage: bash bench/device_session8.sh [STEP ...]
ARGS="$*"
source "$(dirname "$0")/device_lib.sh"
if want disk; then
  echo "== disk ($(date -u +%H:%M:%S))"; df -hT /tmp | tail -1
  { dd if=/dev/zero of=/tmp/ddtest bs=16M count=128 2>&1 | tail -1; \
    dd if=/dev/zero of=/tmp/ddtest bs=16M count=128 conv=fsync 2>&1 | tail -1; rm -f /tmp/ddtest; } | tee "$OUT/disk.log"
fi
if want probe; then
  python3 -c "import av; print('PyAV GPU codecs:', sorted(c for c in av.codecs_available if 'cuvid' in c or 'nvenc' in c or 'nvdec' in c))" 2>&1 | tail -1
fi
want tiff_codec && step tiff_codec 200 python3 bench/bench_tiff_codec.py --n 32 --reps 7
want tiff && step pipeline_tiff 300 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 200 --frames 0 --work /tmp/pipe
want jpeg && step pipeline_jpeg 300 python3 bench/bench_pipeline.py --device cuda --jpegs 500 --tiffs 0 --frames 0 --work /tmp/pipe
want video && step pipeline_video 300 python3 bench/bench_pipeline.py --device cuda --jpegs 0 --tiffs 0 --frames 600 --work /tmp/pipe
