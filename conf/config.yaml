# The default job of `python -m torchrings.run`: 300 rings, Lambda = 10, 50 tau_R.
# Every key, its unit and meaning: README.md, "Configuration reference".
# The schema (types, defaults) is torchrings/config.py:RunConfig.
defaults:
  - run_schema
  - override hydra/job_logging: torchrings
  - _self_

hydra:
  # .hydra/ and run.log are written by the runner once it holds the job's lock and has
  # accepted the config (torchrings/run.py), never by a refused run
  output_subdir: null
  callbacks:
    jobdir_check:  # an impossible or unwritable job directory: one line, exit 2
      _target_: torchrings.jobdir_check.JobDirCheck
  job:
    chdir: false
    config:
      override_dirname:
        # the run length, output intervals, device and performance knobs do not
        # define a job: changing them resumes/extends the same job directory
        exclude_keys: ${tr_non_identity:}
  run:
    dir: ${out}/${tr_jobdir:${hydra.job.override_dirname}}
  sweep:
    dir: ${out}
    subdir: ${tr_jobdir:${hydra.job.override_dirname}}
