until grep -q "plane:r2 start" /tmp/d16/queue.log; do sleep 10; done
pkill -f "d16/queue.sh"
while pgrep -f "cases plane:r2" >/dev/null; do sleep 15; done
echo "plane:r2 end $(date -u +%T)" >> /tmp/d16/queue.log
for c in spoon:r1 bunny:r1 milk_box:r2; do
  o=${c/:/_}; extra=""; [ $c = spoon:r1 ] && extra="--chains 128"
  echo "$c $extra start $(date -u +%T)" >> /tmp/d16/queue.log
  PYTHONPATH=/work/wt-wide:/work/wt-wide/experiments FSJAX_CACHE_DIR=/work/main/.cache/fig6 /work/main/.venv/bin/python -u experiments/fig6.py --mu 0.5 --cases $c $extra --out /tmp/d16/$o --save /tmp/d16/$o/batches > /tmp/d16/$o.log 2>&1
  echo "$c end $(date -u +%T)" >> /tmp/d16/queue.log
done
echo done2 $(date -u +%T) >> /tmp/d16/queue.log
