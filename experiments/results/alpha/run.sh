#!/usr/bin/env bash
# The plane r1 at 1,024 chains, α = 2 then α = 5 per metre, same keys, one after the other (2-core CPU).
set -u
cd "$(dirname "$0")/../../.."
out=experiments/results/alpha
for a in 2 5; do
  echo "=== alpha $a $(date -u +%T) commit $(git rev-parse --short HEAD)"
  PYTHONPATH=$PWD:$PWD/experiments FSJAX_CACHE_DIR=$PWD/.cache/fig6 JAX_PLATFORMS=cpu .venv/bin/python -u \
    experiments/fig6.py --mu 0.5 --cases plane:r1 --chains 1024 --alpha $a --out $out/alpha$a
  echo "=== done alpha $a $(date -u +%T)"
done
