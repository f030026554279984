#!/usr/bin/env bash
# Twelfth session (issue 19): the benchmark before (07c62b0) and after (the vector
# records fill and the kept build buffers), alternating, campaign paused, each from a
# frozen copy of the package:
#   git archive 07c62b0 torchrings conf | tar -x -C /tmp/s12_before   (and the tree -> s12_after)
# Usage: bash benchmarks/issue19/s12_ab.sh OUTDIR
set -x
O=${1:-/tmp/s12}
B="python -m torchrings.bench --dtypes float32 --warmup 1000 --settle 80 --steps 60 --repeats 3 --threads 2"
run() {  # VERSION ARGS...: the bench from /tmp, importing the frozen copy of VERSION
  local v=$1; shift
  env -C /tmp env PYTHONPATH=/tmp/s12_$v $B "$@"
}
for round in 1 2; do
  for v in before after; do
    run $v --sizes 10000,100000 --modes compiled --out $O/s12_${v}_$round.json
  done
done
run after --sizes 10000 --modes eager --out $O/s12_after_10k_eager.json
run after --sizes 500 --replicas 16 --modes compiled --out $O/s12_after_16x500.json
run after --sizes 8000 --modes compiled --out $O/s12_after_8000.json
# replicas against one system, two more rounds, alternating
for round in 2 3; do
  run after --sizes 500 --replicas 16 --modes compiled --out $O/s12_after_16x500_$round.json
  run after --sizes 8000 --modes compiled --out $O/s12_after_8000_$round.json
done
# a third round of the sizes, and the runner against the bare step (settled N = 10^4)
for v in before after; do
  run $v --sizes 10000,100000 --modes compiled --out $O/s12_${v}_3.json
done
CK10=$(ls "experiments/campaign/fig4/+experiment=fig4,Pe=0.4,replicas=2"/checkpoints/*.pt | tail -1)
FROZEN=/tmp/s12_after python benchmarks/issue19/frozen_run.py benchmarks/issue19/runner_overhead.py 3000 300 2 "$CK10" skin=0.65 skin_steps=0 > $O/s12_runner.txt 2>&1
# 10^4 alone, four more rounds, the order reversed in every other one
for round in 4 5 6 7; do
  if [ $((round % 2)) = 0 ]; then vs="after before"; else vs="before after"; fi
  for v in $vs; do run $v --sizes 10000 --modes compiled --out $O/s12_${v}_10k_$round.json; done
done
# the final code (the pool lending through torch.frombuffer, ce2c4ff): two more rounds
for round in 8 9; do
  if [ $((round % 2)) = 0 ]; then vs="after before"; else vs="before after"; fi
  for v in $vs; do run $v --sizes 10000,100000 --modes compiled --out $O/s12_${v}_$round.json; done
done
