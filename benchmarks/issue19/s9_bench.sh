#!/usr/bin/env bash
# Ninth session (issue 19): the benchmark with the native loops (pair loop and table build),
# campaign paused, 2 threads, run from a frozen copy of the package
# (PYTHONPATH=/tmp/frozen, copied from the working tree before the run).
set -x
export PYTHONPATH=/tmp/frozen
B="python -m torchrings.bench --dtypes float32 --warmup 1000 --settle 80 --steps 60 --repeats 3 --threads 2"
$B --sizes 10000,100000 --modes compiled --out benchmarks/issue19/s9_native_10k_100k.json
$B --sizes 10000 --modes eager --out benchmarks/issue19/s9_native_10k_eager.json
$B --sizes 500 --replicas 16 --modes compiled --out benchmarks/issue19/s9_native_16x500.json
$B --sizes 8000 --modes compiled --out benchmarks/issue19/s9_native_8000.json
TORCHRINGS_NATIVE=0 $B --sizes 10000 --modes compiled,eager --out benchmarks/issue19/s9_torch_10k.json
