#!/usr/bin/env bash
# The load-bearing check, before (8ccdeff) and after (6bdfd8d; its fsjax is f54cad3's), one
# after the other on the same machine: the demo job (bunny r1, 128 chains, up to 10 rounds)
# and the plane r1 (64 chains, 3 rounds, maxIter 20), where the check matters most.
# Clones in /tmp/ba2/{before,after}; run from anywhere: bash before_after_load_cpu.sh
set -u
run() {  # tree label args...
  local t=$1; shift; local label=$1; shift
  echo "=== $t $label $(cd /tmp/ba2/$t && git rev-parse --short HEAD) $(date -u +%T)"
  s=$(date +%s.%N)
  (cd /tmp/ba2/$t && PYTHONPATH=$PWD /work/main/.venv/bin/python -m fsjax.cli "$@" 2>&1 | grep -v warp | tr '\r' '\n' | grep -v "it/s\]\|stage/s\]\|sample/s\]")
  echo "=== $t $label wall $(python3 -c "print(round($(date +%s.%N)-$s,1))") s"
}
for t in before after; do run $t demo demo --object bunny --out /tmp/ba2/out_demo_$t; done
for t in before after; do run $t plane synthesize --object plane --radius r1 --chains 64 --rounds 3 --iters 20 --out /tmp/ba2/out_plane_$t; done
