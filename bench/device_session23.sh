#!/bin/bash
# Session 23's GPU measurements (after `source .dev/unpack.sh`). "pairs": the RGB words build's
# pairs form and the stage build against the plain words build, 4K and 1080p RGB u8, beside the
# copy, with the stage build's check rows (bench/diag_pairs.py); "ncu": Nsight Compute on the
# pairs form, the plain words build, pairs with the word stores, and RGBA's quad build; "ncustage":
# on the stage build with and without pairs; "sweep": the default 4K RGB build's strips, bands and
# threads a block, and the tune; "knobs": the L2 prefetch hint
# and streaming stores of the pairs / stage builds (kernels.strip_u8.L2_FETCH, STREAM_STORES);
# "regs": a register cap on the defaults (bench/diag_regs.py); "resident": bench_correct's check, resident and
# baseline rows (--quick: the default, the tune, NPP); "yuv": bench_correct's YUV
# rows (--quick); "formats": bench_correct's other formats.
# Usage: bash bench/device_session23.sh [STEP ...]   (steps: pairs knobs sweep regs ncustage resident yuv formats ncu)
ARGS="$*"
source "$(dirname "$0")/device_lib.sh"
NCU=$(command -v ncu || echo /usr/local/cuda/bin/ncu)
profile() {  # profile DIAG_STRIP_ARGS
  step "ncu_${1//[^a-z0-9]/_}" 150 "$NCU" --kernel-name regex:remap_strip --launch-skip 3 --launch-count 1 \
    --section SpeedOfLight --section MemoryWorkloadAnalysis --section MemoryWorkloadAnalysis_Tables \
    --section WarpStateStats --section SchedulerStats --section Occupancy --section ComputeWorkloadAnalysis \
    --section LaunchStats python3 bench/diag_strip.py $1
}
want pairs && step diag_pairs 240 python3 bench/diag_pairs.py --reps 20 --calls 10 --rounds 2
want knobs && step diag_pairs_knobs 300 python3 bench/diag_pairs.py --knobs --reps 20 --calls 10 --rounds 2
want sweep && step diag_pairs_sweep 240 python3 bench/diag_pairs.py --sweep --reps 20 --calls 10 --rounds 2
want regs && step diag_regs 200 python3 bench/diag_regs.py
if want ncustage; then
  profile "--pairs 1 --stage 1"
  profile "--pairs 0 --stage 1"
fi
want resident && step correct_resident 300 python3 bench/bench_correct.py --sections check,resident,baselines --quick --reps 20 --calls 10
want yuv && step correct_yuv 200 python3 bench/bench_correct.py --sections formats --quick --reps 20 --calls 10
want formats && step correct_formats 420 python3 bench/bench_correct.py --sections formats --reps 20 --calls 10
if want ncu; then
  for args in "--pairs 1 --stage 0" "--pairs 0 --stage 0" "--pairs 1 --wstore 1 --stage 0" "--channels 4"; do
    profile "$args"
  done
fi
