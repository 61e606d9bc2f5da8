#!/bin/bash
# Helpers of the bench/device_session*.sh scripts (sourced): the log filter, a bounded step whose
# output is kept under $OUT/NAME.log, and the step selection from the script's arguments.
F='^Module\|^Warp\|^   [A-Z]\|^     "\|^     /\|nvjpeg2k\|nvtiff\|nvTIFF\|Note: If\|ERROR\|WARNING\|Failed to load\|outputs vs'
step() {  # step NAME SECONDS COMMAND...
  local name=$1 secs=$2; shift 2
  echo "== $name ($(date -u +%H:%M:%S))"
  timeout "$secs" "$@" 2>&1 | grep -v "$F" | tee "$OUT/$name.log"
}
want() { [ -z "$ARGS" ] || [[ " $ARGS " == *" $1 "* ]]; }
nvidia-smi --query-gpu=name,clocks.max.sm --format=csv,noheader
