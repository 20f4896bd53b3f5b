while pgrep -f 'candidates 16:4' >/dev/null || ! [ -s /tmp/w16/waschmittel_r2.log ]; do sleep 15; done
while pgrep -f 'candidates 16:4' >/dev/null; do sleep 15; done
run() { PYTHONPATH=/work/wt-wide:/work/wt-wide/experiments FSJAX_CACHE_DIR=/work/main/.cache/fig6 /work/main/.venv/bin/python -u experiments/fig6.py --mu 0.5 "$@"; }
for cand in 8:4:4 16:4:8 8:4:4 16:4:8; do
  IFS=: read nb m t <<< "$cand"
  echo "cup:r1 256 chains $cand start $(date -u +%T)"
  run --cases cup:r1 --chains 256 --candidates $nb:$m --tiers $t --out /tmp/pair/c$nb-$t-$(date +%H%M%S) > /tmp/pair/cup_r1_$nb_$t_$(date +%H%M%S).log 2>&1
  echo "end $(date -u +%T)"
done
echo done $(date -u +%T)
