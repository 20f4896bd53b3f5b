#!/usr/bin/env bash
# The full-size Fig. 6 rows with θ's capped penetration term (tree NEW), then one row with the
# plain term (tree BASE) in the same session for the times: fig6.py, 1024 chains, at most 10
# rounds, μ = 0.5, the dynamic test on 256 accepted grasps per row.
#   BASE=/work/wt-gate NEW=/work/wt-fc bash experiments/results/fc_term/fig6_cpu.sh OUT
set -euo pipefail
out=${1:?usage: fig6_cpu.sh OUT}
py=${PY:-/work/main/.venv/bin/python}
mkdir -p "$out/before" "$out/after"
(cd "$NEW" && PYTHONPATH=$NEW:$NEW/experiments $py experiments/fig6.py --mu 0.5 --dynamic-sample 256 \
   --cases "${CASES:-plane:r1,waschmittel:r2,waschmittel:r1,bunny:r2,cup:r1}" --out "$out/after")
(cd "$BASE" && PYTHONPATH=$BASE:$BASE/experiments $py experiments/fig6.py --mu 0.5 --dynamic-sample 256 \
   --cases "${BASE_CASES:-plane:r1}" --out "$out/before")
