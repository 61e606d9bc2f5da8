#!/bin/bash
# Session 21's GPU measurements (after `source .dev/unpack.sh`): the strip kernel's quad build for
# one-channel planes against the byte build, on a 4K luma plane and whole 4K YUV 4:2:0 batches
# ("quad"); "ncu": Nsight Compute on both builds of the luma plane; "formats": bench_correct's
# other formats with the defaults as committed; "resident": the 4K RGB rows beside copy and NPP.
# "pair": I420 with U and V in one launch, the chroma planes' frames a thread and band varied.
# Usage: bash bench/device_session21.sh [STEP ...]   (steps: quad pair ncu formats resident)
ARGS="$*"
source "$(dirname "$0")/device_lib.sh"
want quad && step diag_quad 300 python3 bench/diag_quad.py --reps 20 --calls 10
want pair && step diag_quad_pair 200 python3 bench/diag_quad.py --pair --reps 20 --calls 10
if want ncu; then
  NCU=$(command -v ncu || echo /usr/local/cuda/bin/ncu)
  for args in "--channels 1 --quad 0" "--channels 1 --quad 1"; do
    step "ncu_${args//[^a-z0-9]/_}" 120 "$NCU" --kernel-name regex:remap_strip --launch-skip 3 --launch-count 1 \
      --section SpeedOfLight --section MemoryWorkloadAnalysis --section SchedulerStats --section Occupancy \
      --section ComputeWorkloadAnalysis python3 bench/diag_strip.py $args
  done
fi
want formats && step correct_formats 420 python3 bench/bench_correct.py --sections formats --reps 20 --calls 10
want resident && step correct_resident 300 python3 bench/bench_correct.py --sections check,resident,baselines --quick --reps 20 --calls 10
