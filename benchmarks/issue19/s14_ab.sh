#!/usr/bin/env bash
# Fourteenth session (issue 19): the build's cells in C and the capacity's layout from
# every cost at once. The benchmark before (b4fc45f, the session's start) and after,
# alternating, campaign stopped, each from a frozen copy of the package (git archive REV
# torchrings conf | tar -x -C /tmp/s14_VERSION, conf moved into the package); then the
# pieces of a rebuild and the cells A/B in one process, and the bench's replica pair.
# Usage: bash benchmarks/issue19/s14_ab.sh OUTDIR
set -x
O=${1:-/tmp/s14}
source "$(dirname "$0")/frozen_bench.sh"
bench() { frozen_bench "/tmp/s14_$1" "${@:2}"; }  # VERSION ARGS...
bench before --sizes 10000,100000 --modes compiled --out $O/s14_before_1.json
bench after --sizes 10000,100000 --modes compiled --out $O/s14_after_1.json
bench after --sizes 10000,100000 --modes compiled --out $O/s14_after_2.json
bench before --sizes 10000,100000 --modes compiled --out $O/s14_before_2.json
bench after --sizes 500 --replicas 16 --modes compiled --out $O/s14_after_16x500.json
bench after --sizes 8000 --modes compiled --out $O/s14_after_8000.json
python benchmarks/issue19/bench_pair_alternating.py 2 8 60 > $O/s14_pair_final.txt 2>&1
python benchmarks/issue19/cell_ids_ab.py 2 8 > $O/s14_cell_ids_ab_final.txt 2>&1
python benchmarks/issue19/replica_build_pieces.py 2 6 > $O/s14_build_pieces.txt 2>&1
