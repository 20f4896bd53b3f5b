#!/usr/bin/env bash
# All GPU measurements of one device session, in one call (the device tool's advice):
#   bash experiments/gpu_session.sh "$OUT" [bench ...]       (default: every bench script)
# Installs the wheels carried in .whl (see ../shared/device/wheels.sh), then runs each
# experiments/bench_<name>.py --out "$OUT", logging to "$OUT/gpu_session.log".
# The device's copy of the tree has no .git: name the commit in the command, e.g.
#   FSJAX_COMMIT=<git rev-parse --short HEAD, composed here> bash experiments/gpu_session.sh "$OUT"
# A same-run baseline: export an older tree here (git archive <rev> fsjax experiments tests |
# tar -x -C .baseline), carry .baseline, and name its benches:
#   BASELINE=.baseline BASELINE_COMMIT=<rev> BASELINE_BENCHES="quality search" bash ...
# They run first (or last, with BASELINE_AFTER=1), from that tree, into "$OUT/baseline".
set -uo pipefail
out=${1:?usage: gpu_session.sh OUT [bench ...]}; shift
benches=("$@"); [ ${#benches[@]} -gt 0 ] || benches=(quality reachability search realisation)
mkdir -p "$out"
log="$out/gpu_session.log"
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target .site .whl/*.whl \
  >>"$log" 2>&1 || { echo "wheel install failed" | tee -a "$log"; exit 1; }
export PYTHONPATH=$PWD/.site:$PWD PYTHONUNBUFFERED=1
export FSJAX_CACHE_DIR=$PWD/.cache/gpu
{
  date -u; echo "commit ${FSJAX_COMMIT:-unknown (set FSJAX_COMMIT)}"
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
  python3 -c "import jax, numpy, scipy, mujoco; from mujoco import mjx; print('jax', jax.__version__, jax.devices(), 'numpy', numpy.__version__, 'scipy', scipy.__version__, 'mujoco', mujoco.__version__)"
} 2>&1 | tee -a "$log"
declare -A BENCH_ARGS=([search]="--chain-block 25000")
# Per-bench arguments override BENCH_ARGS from the environment: BENCH_ARGS_<bench>=... for the
# runs of this tree, BASELINE_ARGS_<bench>=... for the baseline's.
run_baselines() {
for b in ${BASELINE_BENCHES:-}; do
  echo "=== baseline bench_$b ($BASELINE, commit ${BASELINE_COMMIT:-unknown}) $(date -u +%T)" | tee -a "$log"
  t0=$(date +%s)
  v="BASELINE_ARGS_$b"; extra=${!v:-${BENCH_ARGS[$b]:-}}
  mkdir -p "$out/baseline"
  # shellcheck disable=SC2086
  (root=$PWD; cd "$BASELINE" && FSJAX_COMMIT=${BASELINE_COMMIT:-unknown} PYTHONPATH=$root/.site:$PWD \
     timeout "${BENCH_TIMEOUT:-300}" python3 "experiments/bench_$b.py" --out "$out/baseline" \
     $extra) 2>&1 | tee -a "$log"
  echo "=== baseline bench_$b rc=${PIPESTATUS[0]} $(( $(date +%s) - t0 )) s" | tee -a "$log"
done
}
[ -n "${BASELINE_AFTER:-}" ] || run_baselines
for b in "${benches[@]}"; do
  echo "=== bench_$b $(date -u +%T)" | tee -a "$log"
  t0=$(date +%s)
  script="experiments/bench_$b.py"; [ -f "$script" ] || script="experiments/$b.py"
  v="BENCH_ARGS_$b"; extra=${!v:-${BENCH_ARGS[$b]:-}}
  # shellcheck disable=SC2086
  timeout "${BENCH_TIMEOUT:-300}" python3 "$script" --out "$out" $extra 2>&1 | tee -a "$log"
  echo "=== bench_$b rc=${PIPESTATUS[0]} $(( $(date +%s) - t0 )) s" | tee -a "$log"
done
[ -z "${BASELINE_AFTER:-}" ] || run_baselines
