"""Writers and readers: checkpoints, H5MD trajectory segments, TensorBoard."""
