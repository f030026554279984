# Sourced by the per-session A/B scripts (s13_ab.sh on): the benchmark run from /tmp,
# importing a frozen copy of the package, with the settings every session's A/B used.
#   frozen_bench DIR ARGS...   (DIR holds torchrings/, made by git archive)
FROZEN_BENCH="python -m torchrings.bench --dtypes float32 --warmup 1000 --settle 80 --steps 60 --repeats 3 --threads 2"
frozen_bench() {
  local dir=$1; shift
  env -C /tmp env PYTHONPATH="$dir" $FROZEN_BENCH "$@"
}
