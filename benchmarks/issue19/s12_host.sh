#!/usr/bin/env bash
# Twelfth session (issue 19): the targets measured on this session's host (AMD EPYC,
# Zen 4 class, AVX-512, 2 vCPUs) with the campaign paused (kill -STOP), code 07c62b0.
# Usage: bash benchmarks/issue19/s12_host.sh OUTDIR
set -x
O=${1:-/tmp/s12}
mkdir -p "$O"
B="python -m torchrings.bench --dtypes float32 --warmup 1000 --settle 80 --steps 60 --repeats 3 --threads 2"
cd /tmp
$B --sizes 1000,10000,100000 --modes compiled --out $O/s12_sizes.json
$B --sizes 10000 --modes compiled --out $O/s12_10k_2.json
$B --sizes 10000 --modes eager --out $O/s12_10k_eager.json
$B --sizes 500 --replicas 16 --modes compiled --out $O/s12_16x500.json
$B --sizes 8000 --modes compiled --out $O/s12_8000.json
cd /tmp && python -m torchrings.bench --dtypes float32 --warmup 1000 --settle 80 --steps 60 --repeats 3 --threads 2 --sizes 10000,100000 --modes compiled --out $O/s12_sizes_2.json
