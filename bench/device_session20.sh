#!/bin/bash
# Session 20's GPU measurements (after `source .dev/unpack.sh`): the strip kernel's band build
# (rows a block column) for 4K RGB and YUV 4:2:0 beside the default, the copy and NPP ("bands"),
# and Nsight Compute on band 1 against band 4 and 8 ("ncu").
# "launch": the host time a launch adds to a one-call sample; "calls": the bands run with 10
# back-to-back calls a sample; "formats": the other formats so.
# Usage: bash bench/device_session20.sh [STEP ...]   (steps: bands ncu launch calls formats diagband calls1)
ARGS="$*"
source "$(dirname "$0")/device_lib.sh"
want bands && step correct_bands 420 python3 bench/bench_correct.py --sections check,resident,baselines,bands --quick --reps 20
if want ncu; then
  NCU=$(command -v ncu || echo /usr/local/cuda/bin/ncu)
  for args in "--band 1" "--band 4" "--band 8 --block 256" "--channels 1 --band 1" "--channels 1 --band 4"; do
    step "ncu_${args//[^a-z0-9]/_}" 120 "$NCU" --kernel-name regex:remap_strip --launch-skip 3 --launch-count 1 \
      --section SpeedOfLight --section MemoryWorkloadAnalysis --section SchedulerStats --section Occupancy \
      python3 bench/diag_strip.py $args
  done
fi
want launch && step diag_launch 200 python3 bench/diag_launch.py
want calls && step correct_calls10 420 python3 bench/bench_correct.py --sections resident,baselines,bands --quick --reps 20 --calls 10
want formats && step correct_formats_calls10 420 python3 bench/bench_correct.py --sections formats --reps 20 --calls 10
want diagband && step diag_band 200 python3 bench/diag_band.py
want calls1 && step correct_calls1 300 python3 bench/bench_correct.py --sections resident,baselines --quick --reps 20 --calls 1
