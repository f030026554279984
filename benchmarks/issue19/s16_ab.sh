#!/usr/bin/env bash
# Sixteenth session (issue 19): the noise drawn ahead, the rebuild policy that keeps
# alike replicas in step, a partial rebuild's fixed costs. The benchmark before (a940e20,
# the session's start) and after, alternating, each from a frozen copy of the package
# (git archive REV torchrings conf | tar -x -C /tmp/s16_VERSION, conf moved into the
# package); then the one-process measurements of the replica pair, the policies, a
# partial rebuild's cost (before and after), the unlike campaign batch and the runner.
# Usage: bash benchmarks/issue19/s16_ab.sh OUTDIR
set -x
O=${1:-/tmp/s16}
CK="experiments/campaign/fig4/+experiment=fig4,Pe=0.4,replicas=2/checkpoints/ckpt_000000600000.pt"
CK4="experiments/campaign/fig4/+experiment=fig4,N=1000,Pe=0.4,replicas=4/checkpoints/ckpt_000000600000.pt"
source "$(dirname "$0")/frozen_bench.sh"
bench() { frozen_bench "/tmp/s16_$1" "${@:2}"; }  # VERSION ARGS...
for r in 1 2; do
  bench before --sizes 500 --replicas 16 --modes compiled --out $O/s16_before_16x500_$r.json
  bench before --sizes 8000 --modes compiled --out $O/s16_before_8000_$r.json
  bench after --sizes 500 --replicas 16 --modes compiled --out $O/s16_after_16x500_$r.json
  bench after --sizes 8000 --modes compiled --out $O/s16_after_8000_$r.json
done
bench before --sizes 10000,100000 --modes compiled --out $O/s16_before_1.json
bench after --sizes 10000,100000 --modes compiled --out $O/s16_after_1.json
bench after --sizes 10000 --modes eager --out $O/s16_after_10k_eager.json
python benchmarks/issue19/bench_pair_alternating.py 2 24 120 > $O/s16_pair_long.txt 2>&1
python benchmarks/issue19/pair_policies.py 2 24 120 "default,0.5:2,0" > $O/s16_pair_policies.txt 2>&1
for v in before after; do
  env PYTHONPATH=/tmp/s16_$v python benchmarks/issue19/partial_sizes.py 2 21 \
      > $O/s16_partial_sizes_$v.txt 2>&1
done
python benchmarks/issue19/replica_rebuilds.py "$CK4" 2 600 100 "0,0.5:2,0.6" 0.2,0.2,0.8,0.8 \
    > $O/s16_replica_rebuilds_hetero.txt 2>&1
python benchmarks/issue19/runner_overhead.py 3000 300 2 "$CK" skin=0.65 skin_steps=0 \
    > $O/s16_runner.txt 2>&1
