#!/bin/bash
# alternating bench runs, before (e50d077 worktree) and after (/work/main), cold inductor caches
for r in 1 2; do
  for k in $( [ $r = 1 ] && echo "before after" || echo "after before" ); do
    d=$([ $k = before ] && echo /tmp/wt_before || echo /work/main)
    export TORCHINDUCTOR_CACHE_DIR=$(mktemp -d /tmp/s8/ic_XXXX)
    (cd $d && python -m torchrings.bench --sizes 10000 --dtypes float32 --modes compiled --warmup 200 --repeats 3 --threads 2 --out /tmp/s8/bench_${k}_$r.json) > /tmp/s8/bench_${k}_$r.log 2>&1
    echo "$k $r done $(date +%T)"
  done
done
