#!/usr/bin/env bash
# Ninth session (issue 19), second round (22261d0): the A/B on the settled state, the
# benchmark and the runner, campaign paused, from a frozen copy of the package
# (PYTHONPATH=/tmp/frozen, copied from the working tree before the run).
set -x
export PYTHONPATH=/tmp/frozen
CK="experiments/campaign/fig4/+experiment=fig4,Pe=0.4,replicas=2/checkpoints/ckpt_000000600000.pt"
O=benchmarks/issue19
python /tmp/frozen/native_ab.py "$CK" 1 6 150 one compiled > $O/s9b_ab_10k_1thread.txt 2>&1
python /tmp/frozen/native_ab.py "$CK" 2 6 150 one compiled > $O/s9b_ab_10k_2threads.txt 2>&1
python /tmp/frozen/native_ab.py "$CK" 1 4 100 all compiled > $O/s9b_ab_10k_x2_1thread.txt 2>&1
python /tmp/frozen/native_ab.py "$CK" 2 4 40 one eager > $O/s9b_ab_10k_eager_2threads.txt 2>&1
B="python -m torchrings.bench --dtypes float32 --warmup 1000 --settle 80 --steps 60 --repeats 3 --threads 2"
$B --sizes 10000,100000 --modes compiled --out $O/s9b_native_10k_100k.json
$B --sizes 10000 --modes eager --out $O/s9b_native_10k_eager.json
$B --sizes 500 --replicas 16 --modes compiled --out $O/s9b_native_16x500.json
$B --sizes 8000 --modes compiled --out $O/s9b_native_8000.json
TORCHRINGS_NATIVE=0 $B --sizes 10000 --modes compiled --out $O/s9b_torch_10k.json
python /tmp/frozen/runner_overhead.py 5000 300 2 "$CK" skin=0.65 skin_steps=0 > $O/s9b_runner.txt 2>&1
