"""Where a stage's per-item work runs when it is not this process: :mod:`.ray_depth` runs the depth
stage's images on the actors of a Ray cluster (``depth.executor: ray``)."""
