#!/bin/sh
# The README's table "Networked links": the paper example (`ptbc example`) with every directed
# link sampled, delayed and lossy alike, run with `ptbc simulate` (bit-identical to `ptbc run`);
# prints one markdown row per variant: E(T-), max E after T, max ||u|| from summary.json.
#   PTBC=target/release/ptbc sh tools/links_table.sh
set -e
PTBC=${PTBC:-ptbc}
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
for ts in 1e-4 1e-3 1e-2; do for d in 0 1e-3 1e-2; do for p in 0 0.1 0.5; do
  name="ts$ts-d$d-p$p"
  { $PTBC example
    printf '\n[links]\nsample_period = %s\ndelay = %s\nloss = %s\n' "$ts" "$d" "$p"; } > "$dir/$name.toml"
  $PTBC simulate "$dir/$name.toml" --out "$dir/$name" --quiet > /dev/null
  python3 -c "import json; s=json.load(open('$dir/$name/summary.json'))
print('| %s | %s | %s | %.3g | %.3g | %.3g |' % ('$ts', '$d', '$p', s['e_yhat_t_minus'], s['e_yhat_max_after_t'], s['control_max']))"
done; done; done
