"""The classical NCC plane sweep: a depth method of its own (``depth.method: planesweep``, no learned
weights) and the coarse sweep that gives the photometric refinement (:mod:`mvs_pipeline.photometric`)
its second start."""
