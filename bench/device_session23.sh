#!/bin/bash
# Session 23's GPU measurements (after `source .dev/unpack.sh`). "pairs": the RGB words build's
# pairs form against the plain words build, 4K and 1080p RGB u8, beside the copy
# (bench/diag_pairs.py); "resident": bench_correct's check, resident and baseline rows (--quick:
# the default, the tune, NPP, torch, cv2); "formats": bench_correct's other formats.
# Usage: bash bench/device_session23.sh [STEP ...]   (steps: pairs resident formats)
ARGS="$*"
source "$(dirname "$0")/device_lib.sh"
want pairs && step diag_pairs 240 python3 bench/diag_pairs.py --reps 20 --calls 10 --rounds 2
want resident && step correct_resident 300 python3 bench/bench_correct.py --sections check,resident,baselines --quick --reps 20 --calls 10
want formats && step correct_formats 420 python3 bench/bench_correct.py --sections formats --reps 20 --calls 10
