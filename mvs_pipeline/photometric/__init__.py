"""Photometric depth: the windowed NCC of depth hypotheses (:mod:`.ncc`, a fused CPU kernel and a tensor
version), the local search around a depth (:mod:`.search`), the plane sweep over the whole depth range
(:mod:`.sweep`, the planesweep depth method's core) and the refinement with neighbour propagation
(:mod:`.refinement`) that turns the network's depth into the default depth method's maps."""
