#!/usr/bin/env bash
# Thirteenth session (issue 19): per-replica rebuilds and the C overflow columns. The
# benchmark before (6c0fa18) and after, alternating, campaign paused, each from a frozen
# copy of the package (git archive REV torchrings conf | tar -x -C /tmp/s13_VERSION, conf
# moved into the package); then the batched A/B in one process and the replica policy.
# Usage: bash benchmarks/issue19/s13_ab.sh OUTDIR
set -x
O=${1:-/tmp/s13}
source "$(dirname "$0")/frozen_bench.sh"
bench() { frozen_bench "/tmp/s13_$1" "${@:2}"; }  # VERSION ARGS...
C=experiments/campaign
K4="$C/fig4/+experiment=fig4,Pe=0.4,replicas=2/checkpoints/ckpt_000000600000.pt"
K1="$C/fig4/+experiment=fig4,N=1000,Pe=0.4,replicas=4/checkpoints/ckpt_000000600000.pt"
K3="$C/fig3/+experiment=fig3,Pe=0.4/checkpoints/ckpt_000001000000.pt"
bench before --sizes 10000,100000 --modes compiled --out $O/s13_before_1.json
bench after --sizes 10000,100000 --modes compiled --out $O/s13_after_1.json
bench after --sizes 10000,100000 --modes compiled --out $O/s13_after_2.json
bench before --sizes 10000,100000 --modes compiled --out $O/s13_before_2.json
bench after --sizes 500 --replicas 16 --modes compiled --out $O/s13_after_16x500.json
bench after --sizes 8000 --modes compiled --out $O/s13_after_8000.json
bench after --sizes 10000 --modes eager --out $O/s13_after_10k_eager.json
# in one process, alternating: the batched 4 x 1000 job, replica 0 of N = 10^4 alone, and
# the bench's 16 x 500 against 8000
python benchmarks/issue19/ab_commits.py "$K1" 2 10 150 1.0 all > $O/s13_ab_4x1000.txt 2>&1
python benchmarks/issue19/ab_commits.py "$K4" 2 10 100 0.65 > $O/s13_ab_10k_single.txt 2>&1
python benchmarks/issue19/bench_pair_alternating.py 2 8 60 > $O/s13_pair.txt 2>&1
# the replica policy: whole batch (ALONG 0) against the default, alike and mixed Pe
R="python benchmarks/issue19/replica_rebuilds.py"
{ $R "$K4" 2 600 100 0,0.5,1 0.2,0.8; $R "$K4" 2 600 100 0,0.5
  $R "$K1" 2 600 100 0,0.5,1 0.2,0.2,0.8,0.8; $R "$K1" 2 600 100 0,0.5
  $R "$K3" 2 600 100 0,0.5; } > $O/s13_replica_rebuilds.txt 2>&1
FROZEN=/tmp/s13_after python benchmarks/issue19/frozen_run.py benchmarks/issue19/runner_overhead.py 3000 300 2 "$K4" skin=0.65 skin_steps=0 > $O/s13_runner.txt 2>&1
