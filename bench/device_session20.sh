#!/bin/bash
# Session 20's GPU measurements (after `source .dev/unpack.sh`): the strip kernel's band build
# (rows a block column) for 4K RGB and YUV 4:2:0 beside the default, the copy and NPP ("bands"),
# and Nsight Compute on band 1 against band 4 and 8 ("ncu").
# "launch": the host time a launch adds to a one-call sample; "calls": the bands run with 10
# back-to-back calls a sample; "formats": the other formats so.
# "final": the checks and the 4K RGB rows with the band-8 default, then the other formats and the
# host's pipeline stages, 10 calls a sample.
# Usage: bash bench/device_session20.sh [STEP ...]   (steps: bands ncu launch calls formats diagband calls1 final regs)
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
if want final; then
  step final_correct 200 python3 bench/bench_correct.py --sections check,resident,baselines --quick --reps 20 --calls 10
  step final_formats 280 python3 bench/bench_correct.py --sections formats --reps 20 --calls 10
  step final_host 100 python3 bench/bench_correct.py --sections host --reps 20 --calls 10
fi
want regs && step diag_regs 200 python3 bench/diag_regs.py
