#!/usr/bin/env bash
# Tenth session (issue 19): the benchmark, the A/B on the settled state and the runner,
# campaign paused, from a frozen copy of the package (FROZEN=/tmp/frozen10, copied from
# the working tree with conf/ inside before the run; benchmarks/issue19/frozen_run.py).
# Usage: bash benchmarks/issue19/s10_final.sh CHECKPOINT
set -x
CK=$(realpath "${1:?the settled N = 10^4 checkpoint}")
O=$(realpath benchmarks/issue19)
export PYTHONPATH=$FROZEN
R="python $O/frozen_run.py"
$R $O/native_ab.py "$CK" 2 4 150 one compiled > $O/s10_ab_10k_2threads.txt 2>&1
# the benchmark from another folder, so that `-m` does not import the tree's package
B="env -C /tmp python -m torchrings.bench --dtypes float32 --warmup 1000 --settle 80 --steps 60 --repeats 3 --threads 2"
$B --sizes 10000,100000 --modes compiled --out $O/s10_native_10k_100k.json
TORCHRINGS_NATIVE=0 $B --sizes 10000 --modes compiled --out $O/s10_torch_10k.json
$B --sizes 10000 --modes eager --out $O/s10_native_10k_eager.json
$B --sizes 500 --replicas 16 --modes compiled --out $O/s10_native_16x500.json
$B --sizes 8000 --modes compiled --out $O/s10_native_8000.json
$R $O/runner_overhead.py 3000 300 2 "$CK" skin=0.65 skin_steps=0 > $O/s10_runner.txt 2>&1
