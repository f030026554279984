# Hydra configs of torchrings (installed as the package torchrings.conf).
