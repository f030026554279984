# submitit's local executor (pip install -e ".[slurm]"): each job of a sweep runs in its own
# process on this machine, ALL AT ONCE, under the same submitit machinery as on SLURM
# (USR2 -> checkpoint -> requeue with identical arguments -> resume). Use it to try a
# cluster sweep on a workstation, or for a handful of jobs; for a real sweep on a
# workstation use hydra/launcher=pool, which caps the jobs running at once.
#   python -m torchrings.run -m hydra/launcher=local Pe=0.2,0.4 threads=1
#
# max_num_timeout is fixed at submitit's 3 for the local executor, and its USR2 comes
# 30 s before timeout_min.
defaults:
  - submitit_local
  - _self_

submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 1440        # after this the job gets USR2, checkpoints and is requeued (3 times)
gpus_per_node: 0         # 0 hides the GPUs (CUDA_VISIBLE_DEVICES=""); 1 to run device=cuda
tasks_per_node: 1
nodes: 1
cpus_per_task: null      # not enforced by the local executor: use threads=K
mem_gb: null
name: torchrings
stderr_to_stdout: false
