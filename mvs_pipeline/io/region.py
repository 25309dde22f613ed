"""``OUT/views/object.json``: the object region of ``--object`` (:class:`~mvs_pipeline.geometry.
object_region.ObjectRegion`) and what the views stage decided about it."""

from __future__ import annotations

import json
from pathlib import Path

from ..geometry.object_region import ObjectRegion
from .atomic import write_text_atomic


def write_object_region(path: Path, region: ObjectRegion, info: dict) -> None:
    """The region and ``info`` (how it was found, what it cut) as JSON, atomically."""
    write_text_atomic(path, json.dumps({**region.to_dict(), "info": info}, indent=1))


def read_object_region(path: Path) -> ObjectRegion | None:
    """The region stored at ``path``; None when there is none (``--object`` was not on)."""
    if not Path(path).is_file():
        return None
    return ObjectRegion.from_dict(json.loads(Path(path).read_text(encoding="utf-8")))
