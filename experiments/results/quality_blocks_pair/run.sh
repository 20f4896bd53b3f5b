set -x
for t in after:/work/main before:/work/wt-base; do
  n=${t%%:*}; d=${t#*:}
  ( cd $d && /usr/bin/time -f "%e s wall" env PYTHONPATH=$d:$d/experiments FSJAX_CACHE_DIR=/work/main/.cache/fig6 JAX_PLATFORMS=cpu /work/main/.venv/bin/python -u experiments/fig6.py --mu 0.5 --cases bunny:r1 --chains 256 --out /tmp/pair/$n ) > /tmp/pair/$n.log 2>&1
done
