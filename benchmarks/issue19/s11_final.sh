#!/usr/bin/env bash
# Eleventh session (issue 19): the benchmark, the session's start (2d7044d) against its
# end, alternating, campaign paused, each from a frozen copy of the package (so that the
# tree can change while it runs):
#   git archive 2d7044d torchrings conf | tar -x -C /tmp/s11_before   (and HEAD -> s11_after)
# Usage: bash benchmarks/issue19/s11_final.sh
set -x
O=$(realpath benchmarks/issue19)
B="python -m torchrings.bench --dtypes float32 --warmup 1000 --settle 80 --steps 60 --repeats 3 --threads 2"
run() {  # VERSION ARGS...: the bench from /tmp, importing the frozen copy of VERSION
  local v=$1; shift
  env -C /tmp env PYTHONPATH=/tmp/s11_$v $B "$@"
}
for round in 1 2; do
  for v in before after; do
    run $v --sizes 10000 --modes compiled --out $O/s11_${v}_10k_$round.json
  done
done
for v in before after; do
  run $v --sizes 100000 --modes compiled --out $O/s11_${v}_100k.json
done
run after --sizes 500 --replicas 16 --modes compiled --out $O/s11_after_16x500.json
run after --sizes 8000 --modes compiled --out $O/s11_after_8000.json
# per-replica rebuilds priced with the C build, on the campaign's batches
C=experiments/campaign
for ck in "$C/fig3/+experiment=fig3_segregated,Pe=0.4" "$C/fig4/+experiment=fig4,N=1000,Pe=0.4,replicas=4" "$C/fig4/+experiment=fig4,Pe=0.4,replicas=2"; do
  FROZEN=/tmp/s11_after python $O/frozen_run.py $O/replica_build_cost.py "$(ls "$ck"/checkpoints/*.pt | tail -1)" 2
done > $O/s11_replica_build_cost.txt 2>&1
# the count and fill passes, before against after in one process (2 threads)
CK10=$(ls "$C/fig4/+experiment=fig4,Pe=0.4,replicas=2"/checkpoints/*.pt | tail -1)
for st in "$CK10" /tmp/eq_10000.pt /tmp/eq_100000.pt; do
  FROZEN=/tmp/s11_after python $O/frozen_run.py $O/count_fill_ab.py "$st" 2
done > $O/s11_count_fill_ab.txt 2>&1
# the runner against the bare step, on replica 0 of the settled N = 10^4 checkpoint
FROZEN=/tmp/s11_after python $O/frozen_run.py $O/runner_overhead.py 3000 300 2 "$CK10" skin=0.65 skin_steps=0 > $O/s11_runner.txt 2>&1
