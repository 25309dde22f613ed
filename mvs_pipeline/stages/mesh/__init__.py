"""The mesh stage: the fused cloud -> ``OUT/mesh/mesh.ply`` by screened Poisson (:mod:`.stage`), and the
textured copy baked from the photos (:mod:`.texture`)."""

from .stage import STAGE, MeshConfig, run

__all__ = ["STAGE", "MeshConfig", "run"]
