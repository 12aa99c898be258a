#!/usr/bin/env bash
# Five alternating pairs: `rtrl bench --learn` (release build) beside benches/update_pytorch.py,
# one line per update kind (updates/s, the floor timed in turns with it, the ratio, the phases).
# Output of 22 December 2026: update-speed-22-december.txt (docs/learning.md, Update speed).
cd "$(dirname "$0")/../.."
for i in 1 2 3 4 5; do
  echo "pair $i $(date +%T)"
  target/release/rtrl --device cpu bench --learn --updates 300 --json 2>/dev/null | python3 -c "
import sys,json
for l in sys.stdin:
    d=json.loads(l)
    if d['learn'] in ('sac','sac-autograd','dcac','redq'): print('rtrl', d['learn'], round(d['updates_per_second'],1), 'floor', round(d['floor_updates_per_second'] or 0,1), 'ratio', round(d['floor_ratio'] or 0,2), json.dumps({k: round(v) for k, v in d['phases_us'].items()}))
"
  ~/.cache/rtrl/venv-torch-2.13.0/bin/python benches/update_pytorch.py --updates 300 2>&1 | python3 -c "
import sys,json
for l in sys.stdin:
    d=json.loads(l); print('pytorch', d['learn'], round(d['updates_per_second'],1))
"
done
