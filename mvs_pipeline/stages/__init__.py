"""The stages of the pipeline, in order, as one static registry.

Each stage module is its config dataclass plus ``run(ws, cfg, **inputs) -> summary`` doing only its
own work, and a :class:`~mvs_pipeline.stages.base.Stage` record ``STAGE`` naming them; the lifecycle
around ``run`` (config recording and checks, skip when done, timing, summary) is
:func:`~mvs_pipeline.stages.base.execute`, the same for every stage.

    sfm    photos -> OUT/images, OUT/sfm/sparse          (stages/sfm/)
    views  sparse model -> OUT/views/pairs.json          (stages/views.py)
    adapt  images + views -> OUT/adapt/weights.pt        (stages/adapt/, with depth.adapt: on)
    depth  images + views -> OUT/depth/*.npy             (stages/depth/)
    fuse   depth maps -> OUT/fused/fused.ply             (stages/fuse.py)
    mesh   fused cloud -> OUT/mesh/mesh.ply              (stages/mesh/)
"""

from __future__ import annotations

from typing import Any

from ..workspace import STAGES as STAGE_NAMES
from . import adapt, depth, fuse, mesh, sfm, views
from .base import Stage, execute

STAGES: dict[str, Stage] = {s.name: s for s in (sfm.STAGE, views.STAGE, adapt.STAGE, depth.STAGE, fuse.STAGE,
                                                mesh.STAGE)}
assert tuple(STAGES) == STAGE_NAMES, "the registry and the workspace layout list the stages in one order"



def stage_inputs(name: str, cfgs: dict[str, Any], photos: Any = None, sfm_model: Any = None) -> dict[str, Any]:
    """What stage ``name`` takes besides its config in a whole run: sfm the photo folder (and a known
    model), adapt the depth stage's config (the weights it starts from, the views per depth map)."""
    if name == "sfm":
        return {"photos": photos, "sfm_model": sfm_model}
    if name == "adapt":
        return {"depth_cfg": cfgs.get("depth")}
    return {}


__all__ = ["STAGES", "Stage", "execute", "stage_inputs"]
