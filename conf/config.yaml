# The default job of `python -m torchrings.run`: 300 rings, Lambda = 10, 50 tau_R.
# Every key, its unit and meaning: README.md, "Configuration reference".
# The schema (types, defaults) is torchrings/config.py:RunConfig.
defaults:
  - run_schema
  - _self_

hydra:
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
