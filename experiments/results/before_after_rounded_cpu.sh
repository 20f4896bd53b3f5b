#!/usr/bin/env bash
# The demo before (acb3b71, flat pads) and after (fc1dd55, rounded tips), one after the other, same machine.
set -u
for t in before after; do
  echo "=== $t $(cd /tmp/ba/$t && git rev-parse --short HEAD) $(date -u +%T)"
  s=$(date +%s.%N)
  (cd /tmp/ba/$t && PYTHONPATH=$PWD /work/main/.venv/bin/python -m fsjax.cli demo --object bunny --out /tmp/ba/out_$t 2>&1 | grep -v warp)
  echo "=== $t wall $(python3 -c "print(round($(date +%s.%N)-$s,1))") s"
done
