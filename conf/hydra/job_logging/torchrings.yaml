# The job log: the console only here. The runner adds the job's run.log itself once it
# holds the job's lock, so that a refused run (a second writer, a different config)
# writes nothing into the job directory.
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
  handlers: [console]
disable_existing_loggers: false
