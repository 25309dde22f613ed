"""``OUT/sfm/frame.json``: the frame every file after SfM is in (unit, up axis, where the scale came
from and how well it is known) and the similarity that took the mapped model there.

Layout (version 1)::

    {
      "version": 1,
      "unit": "metre" | "unknown",          # of every coordinate from OUT/sfm/sparse on
      "up": "+z" | "unknown",               # +z: z points up (against gravity)
      "scale_source": "gps" | "distance" | "none",
      "scale_uncertainty": 0.004 | null,    # relative standard error of the scale (0.004 = 0.4 %)
      "up_source": "gps+cameras" | "gps" | "cameras" | "none",
      "up_uncertainty_deg": 0.1 | null,
      "world_from_sfm": {"scale": s, "rotation": [[3x3]], "translation": [3]},
                                            # x_out = s R x_model + t, x_model in OUT/sfm/model
      "gps": {...} | null,                  # fixes found, used, outliers, rms residual, ENU origin
      "distance": {...} | null,             # the two photos and the metres given
      "cameras": {...},                     # the cameras' up and roll
      "warnings": [...]
    }

With GPS the frame is the local east-north-up frame at ``gps.origin`` (x east, y north, z up,
metres), levelled by the cameras where they were held level. The file is written before the
undistorted model, so a model in OUT/sfm/sparse always has the frame.json that describes it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .atomic import write_text_atomic

VERSION = 1
UNKNOWN = {"version": VERSION, "unit": "unknown", "up": "unknown", "scale_source": "none",
           "scale_uncertainty": None, "up_source": "none", "up_uncertainty_deg": None}
"""What a workspace without frame.json (made before it existed, or from known cameras) is in."""


def write_frame(path: Path | str, frame: dict[str, Any]) -> None:
    """Write ``frame`` (the layout above) atomically."""
    write_text_atomic(path, json.dumps({"version": VERSION, **frame}, indent=1))


def read_frame(path: Path | str) -> dict[str, Any]:
    """The frame in ``path``, or :data:`UNKNOWN` when there is none (or it cannot be read)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return dict(UNKNOWN)
    return {**UNKNOWN, **data} if isinstance(data, dict) else dict(UNKNOWN)


def describe_frame(frame: dict[str, Any]) -> str:
    """One line for ``mvs-recon info`` and the report: unit, the scale's source and uncertainty, up.

    >>> describe_frame({"unit": "metre", "scale_source": "gps", "scale_uncertainty": 0.004,
    ...                 "gps": {"used": 28, "with_gps": 30, "outliers": ["a.jpg", "b.jpg"], "rms_m": 3.1},
    ...                 "up": "+z", "up_source": "gps+cameras", "up_uncertainty_deg": 0.12})
    'unit metre: scale from GPS (28 of 30 fixes, 2 outliers, rms 3.1 m), +-0.40 %; z up (gps+cameras, +-0.12 deg)'
    """
    unit = frame.get("unit", "unknown")
    source = frame.get("scale_source", "none")
    unc = frame.get("scale_uncertainty")
    if source == "gps":
        g = frame.get("gps") or {}
        how = (f"GPS ({g.get('used')} of {g.get('with_gps')} fixes, {len(g.get('outliers') or [])} outliers, "
               f"rms {g.get('rms_m', float('nan')):.1f} m)")
    elif source == "distance":
        d = frame.get("distance") or {}
        how = f"the distance {' - '.join(d.get('images') or [])} = {d.get('metres')} m"
    else:
        how = "nothing (no usable GPS, no sfm.scale_distance): arbitrary SfM units"
    text = f"unit {unit}: scale from {how}"
    if unc is not None:
        text += f", +-{100 * unc:.2f} %"
    if frame.get("up") == "+z":
        u = frame.get("up_uncertainty_deg")
        text += f"; z up ({frame.get('up_source')}" + (f", +-{u:.2f} deg)" if u is not None else ")")
    else:
        text += "; up unknown (the input model's frame)"
    return text


def ply_comments(frame: dict[str, Any]) -> list[str]:
    """PLY header comments that carry the frame: ``unit metre``, ``up +z``, the scale's source.

    >>> ply_comments({"unit": "metre", "up": "+z", "scale_source": "gps", "scale_uncertainty": 0.004})
    ['unit metre', 'up +z', 'scale_source gps', 'scale_uncertainty 0.004']
    """
    out = [f"unit {frame.get('unit', 'unknown')}", f"up {frame.get('up', 'unknown')}",
           f"scale_source {frame.get('scale_source', 'none')}"]
    if frame.get("scale_uncertainty") is not None:
        out.append(f"scale_uncertainty {frame['scale_uncertainty']:.3g}")
    return out
