#!/usr/bin/env bash
# The squeeze and realisation's cascade, before (96b47ac), after (a7e47cc: squeeze 0.15 rad +
# cascade) and after2 (b516a30: + colliding candidates not realised), one after the other on
# the same 2-core machine (grip_and_cascade.md).  Clones in /tmp/ba3/{before,after,after2}.
set -u
run() {  # tree label args...
  local t=$1; shift; local label=$1; shift
  echo "=== $t $label $(cd /tmp/ba3/$t && git rev-parse --short HEAD) $(date -u +%T)"
  s=$(date +%s.%N)
  (cd /tmp/ba3/$t && PYTHONPATH=$PWD /work/main/.venv/bin/python -m fsjax.cli "$@" 2>&1 | grep -v warp | tr '\r' '\n' | grep -v "it/s\]\|stage/s\]\|sample/s\]")
  echo "=== $t $label wall $(python3 -c "print(round($(date +%s.%N)-$s,1))") s"
}
for t in before after; do run $t demo demo --object bunny --out /tmp/ba3/out_demo_$t; done
for r in r1 r2; do for t in before after; do
  run $t plane_$r synthesize --object plane --radius $r --chains 64 --rounds 3 --iters 20 --out /tmp/ba3/out_plane_${r}_$t
done; done
for t in before after; do run $t wm_r1 synthesize --object waschmittel --radius r1 --chains 64 --rounds 3 --iters 20 --out /tmp/ba3/out_wm_r1_$t; done
# after2, a later call (the second demo is the warm one quoted)
run after2 demo demo --object bunny --out /tmp/ba3/out_demo_after2
run after2 demo_warm demo --object bunny --out /tmp/ba3/out_demo_after2w
for r in r1 r2; do run after2 plane_$r synthesize --object plane --radius $r --chains 64 --rounds 3 --iters 20 --out /tmp/ba3/out_plane_${r}_after2; done
run after2 wm_r1 synthesize --object waschmittel --radius r1 --chains 64 --rounds 3 --iters 20 --out /tmp/ba3/out_wm_r1_after2
run after2 grasps synthesize --object bunny --radius r1 --grasps 100 --iters 100 --out /tmp/ba3/out_grasps_after2
