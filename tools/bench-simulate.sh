#!/bin/bash
# ten ptbc simulate (or run) runs of the paper example per binary: wall time min/median/max (s).
# PTBC_BENCH_SCENARIO=FILE simulates FILE instead (e.g. the example with step_scale = 1.0 given:
# the grid and the single pass of the time before solver.tolerance). PTBC_BENCH_COMMAND=run times
# `ptbc run` (the process network) instead of `ptbc simulate`.
scenario=${PTBC_BENCH_SCENARIO:-}
command=${PTBC_BENCH_COMMAND:-simulate}
for bin in "$@"; do
  ts=()
  for i in 1 2 3 4 5 6 7 8 9 10; do
    d=$(mktemp -d /tmp/ptbc-bench.XXXX)
    s=$(date +%s.%N); $bin $command $scenario --out $d/o --quiet --no-plots >/dev/null 2>&1; e=$(date +%s.%N)
    ts+=($(echo "$e - $s" | bc)); rm -rf $d
  done
  printf '%s\n' "${ts[@]}" | sort -n | awk -v b="$bin" '{a[NR]=$1} END {print b": min", a[1], "median", (a[5]+a[6])/2, "max", a[10]}'
done
