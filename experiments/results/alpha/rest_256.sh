#!/usr/bin/env bash
# The five rows not yet run at α = 2 (the spoon aside), 256 chains: α = 2 then α = 5 per row, same keys (2-core CPU).
set -u
cd "$(dirname "$0")/../../.."
out=experiments/results/alpha/rest256
for c in cup:r2 milk_box:r2 bunny:r2 milk_box:r1 waschmittel:r1; do
  for a in 2 5; do
    echo "=== $c alpha $a $(date -u +%T) commit $(git rev-parse --short HEAD)"
    PYTHONPATH=$PWD:$PWD/experiments FSJAX_CACHE_DIR=$PWD/.cache/fig6 JAX_PLATFORMS=cpu .venv/bin/python -u \
      experiments/fig6.py --mu 0.5 --cases $c --chains 256 --alpha $a --out $out/${c/:/_}_alpha$a
    echo "=== done $c alpha $a $(date -u +%T)"
  done
done
