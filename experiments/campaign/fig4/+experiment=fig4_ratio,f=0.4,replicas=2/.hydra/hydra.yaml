hydra:
  run:
    dir: ${out}/${tr_jobdir:${hydra.job.override_dirname}}
  sweep:
    dir: ${out}
    subdir: ${tr_jobdir:${hydra.job.override_dirname}}
  launcher:
    _target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params:
      f: 0.3,0.4,0.5
  help:
    app_name: ${hydra.job.name}
    header: '${hydra.help.app_name} is powered by Hydra.

      '
    footer: 'Powered by Hydra (https://hydra.cc)

      Use --hydra-help to view Hydra specific help

      '
    template: '${hydra.help.header}

      == Configuration groups ==

      Compose your configuration from those groups (group=option)


      $APP_CONFIG_GROUPS


      == Config ==

      Override anything in the config (foo.bar=value)


      $CONFIG


      ${hydra.help.footer}

      '
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    disable_existing_loggers: false
  env: {}
  mode: RUN
  searchpath: []
  callbacks:
    jobdir_check:
      _target_: torchrings.jobdir_check.JobDirCheck
  output_subdir: null
  overrides:
    hydra:
    - hydra.mode=RUN
    task:
    - +experiment=fig4_ratio
    - f=0.4
    - replicas=2
    - t_max=6000
    - compile=true
    - threads=1
    - checkpoint_every=50
    - frame_every=500
    - snapshot_every=500
    - keep_checkpoints=1
    - progress_every=60
    - out=/work/main/experiments/campaign/fig4
  job:
    name: run
    chdir: false
    override_dirname: +experiment=fig4_ratio,f=0.4,replicas=2
    id: ???
    num: ???
    config_name: config
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys: ${tr_non_identity:}
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /tmp/frozen_campaign
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: torchrings.conf
      schema: pkg
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: /work/main/experiments/campaign/fig4/+experiment=fig4_ratio,f=0.4,replicas=2
    choices:
      experiment: fig4_ratio
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: torchrings
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: basic
      hydra/output: default
  verbose: false
