"""``OUT/views/pairs.json``: per reference image, its source views, their scores and its depth range.

Schema (version 1)::

    {"version": 1,
     "images": {"<name>": {"sources": ["<name>", ...], "scores": [float, ...],
                            "depth_min": float, "depth_max": float,
                            "range_source": "sparse" | "fallback" | "cams",
                            "num_points": int}}}

Sources are best first. Everything is keyed by image name.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..errors import InputError
from .atomic import write_text_atomic
from .mvsnet import write_pair_txt

VERSION = 1


@dataclass
class ViewInfo:
    """Views and depth range of one reference image."""

    sources: list[str]
    scores: list[float]
    depth_min: float
    depth_max: float
    range_source: str = "sparse"
    num_points: int = 0
    notes: list[str] = field(default_factory=list)


def write_views(path: Path | str, views: dict[str, ViewInfo]) -> None:
    data = {"version": VERSION, "images": {name: asdict(v) for name, v in views.items()}}
    write_text_atomic(path, json.dumps(data, indent=2))


def read_views(path: Path | str) -> dict[str, ViewInfo]:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"no view selection at {path}; run the 'views' stage first")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return {name: ViewInfo(**v) for name, v in data["images"].items()}
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"cannot read view selection {path}: {exc}") from None


def write_views_pair_txt(path: Path | str, views: dict[str, ViewInfo], names: list[str]) -> None:
    """MVSNet ``pair.txt`` with ids = index of each name in ``names`` (the order of ``cams/``)."""
    index = {n: i for i, n in enumerate(names)}
    pairs = {index[ref]: [(index[s], sc) for s, sc in zip(v.sources, v.scores, strict=True)]
             for ref, v in views.items()}
    write_pair_txt(path, pairs)
