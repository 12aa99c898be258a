#!/usr/bin/env bash
# A lone learner in a fresh process: `rtrl bench --learn --update KIND` (release build), the
# hand-written SAC update and the autograd one alternating, six pairs, each process's updates/s,
# floor ratio and minor page faults (GNU time). Output of 22 December 2026:
# update-speed-lone-22-december.txt (docs/learning.md, Update speed).
cd "$(dirname "$0")/../.."
for i in 1 2 3 4 5 6; do
  for kind in sac sac-autograd; do
    /usr/bin/time -f "faults %R" -o /tmp/rtrl-lone-faults \
      target/release/rtrl --device cpu bench --learn --update "$kind" --updates 300 --json 2>/dev/null |
      python3 -c "
import sys, json
d = json.loads(sys.stdin.readline())
print('pair $i', d['learn'], round(d['updates_per_second'], 1), 'floor ratio', round(d['floor_ratio'], 2), end=' ')
"
    cat /tmp/rtrl-lone-faults
  done
done
