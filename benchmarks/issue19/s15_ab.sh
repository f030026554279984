#!/usr/bin/env bash
# Fifteenth session (issue 19): the rest of the step in C (native.ring_step, then the
# whole step in one pass, native.step_fused, run eagerly) and the noise's normals in C.
# The benchmark before (b6dc72a, the session's start) and after, alternating, each from a
# frozen copy of the package (git archive REV torchrings conf | tar -x -C /tmp/s15_VERSION,
# conf moved into the package); then the one-process A/B/C of the ring step, the
# replica pair, the runner's overhead and the eager step.
# Usage: bash benchmarks/issue19/s15_ab.sh OUTDIR
set -x
O=${1:-/tmp/s15}
CK="experiments/campaign/fig4/+experiment=fig4,Pe=0.4,replicas=2/checkpoints/ckpt_000000600000.pt"
source "$(dirname "$0")/frozen_bench.sh"
bench() { frozen_bench "/tmp/s15_$1" "${@:2}"; }  # VERSION ARGS...
bench before --sizes 10000,100000 --modes compiled --out $O/s15_before_1.json
bench after --sizes 10000,100000 --modes compiled --out $O/s15_after_1.json
bench after --sizes 10000,100000 --modes compiled --out $O/s15_after_2.json
bench before --sizes 10000,100000 --modes compiled --out $O/s15_before_2.json
bench after --sizes 10000 --modes eager --out $O/s15_after_10k_eager.json
bench after --sizes 500 --replicas 16 --modes compiled --out $O/s15_after_16x500.json
bench after --sizes 8000 --modes compiled --out $O/s15_after_8000.json
python benchmarks/issue19/ring_step_ab.py "$CK" 2 10 100 > $O/s15_ring_step_ab.txt 2>&1
python benchmarks/issue19/bench_pair_alternating.py 2 8 60 > $O/s15_pair.txt 2>&1
python benchmarks/issue19/runner_overhead.py 3000 300 2 "$CK" skin=0.65 skin_steps=0 \
    > $O/s15_runner.txt 2>&1
