# Cluster presets: a launcher plus the job keys it needs (+cluster=slurm).
