#!/usr/bin/env bash
# θ's penetration term before (the plain βP, tree BASE) and after (capped, the cap where not
# force closed, tree NEW), one round of Alg. 1 with the same keys, 1024 chains (clearance_sweep.py).
# β = 0 (the paper's θ, the same in both trees) runs once, from BASE.
#   BASE=/work/wt-base NEW=/work/wt-fc bash experiments/results/fc_term/sweep_cpu.sh OUT
set -euo pipefail
out=${1:?usage: sweep_cpu.sh OUT}
py=${PY:-/work/main/.venv/bin/python}
cases=${CASES:-plane:r1,waschmittel:r2,bunny:r2}
mkdir -p "$out/before" "$out/after"
(cd "$BASE" && PYTHONPATH=$BASE:$BASE/experiments $py experiments/clearance_sweep.py --cases "$cases" \
   --betas 0 5 --chains 1024 --out "$out/before")
(cd "$NEW" && PYTHONPATH=$NEW:$NEW/experiments $py experiments/clearance_sweep.py --cases "$cases" \
   --betas 5 10 --chains 1024 --out "$out/after")
