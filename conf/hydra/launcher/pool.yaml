# A local pool through hydra-joblib-launcher (pip install -e ".[joblib]"): at most n_jobs
# jobs of a sweep at once, each in its own worker process, the rest queued. For a
# workstation sweep:
#   python -m torchrings.run -m hydra/launcher=pool hydra.launcher.n_jobs=4 threads=4 \
#       +experiment=fig3
# Threads: joblib starts each worker with OMP_NUM_THREADS / MKL_NUM_THREADS =
# cores // n_jobs (unless those are set in your environment), which is torch's default
# thread count there, so the pool does not oversubscribe the cores; `threads=K` sets
# torch's thread count per job explicitly (keep n_jobs x threads <= cores).
#
defaults:
  - joblib
  - _self_

n_jobs: -1               # -1 = one job per CPU core (then one torch thread per job)
batch_size: 1            # one job per dispatch: jobs are long and of unequal length
