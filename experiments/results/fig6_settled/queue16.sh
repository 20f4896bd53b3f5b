for c in waschmittel:r1 bunny:r2 cup:r2 milk_box:r1 plane:r1 plane:r2 bunny:r1 milk_box:r2; do
  o=${c/:/_}; echo "$c start $(date -u +%T)"
  PYTHONPATH=/work/wt-wide:/work/wt-wide/experiments FSJAX_CACHE_DIR=/work/main/.cache/fig6 /work/main/.venv/bin/python -u experiments/fig6.py --mu 0.5 --cases $c --out /tmp/d16/$o --save /tmp/d16/$o/batches > /tmp/d16/$o.log 2>&1
  echo "$c end $(date -u +%T)"
done
echo done $(date -u +%T)
