"""Which photos share one camera (intrinsics) in SfM, and the focal length EXIF gives each camera.

``sfm.intrinsics: auto`` gives one camera per device: photos with the same EXIF make, model and focal
length and the same staged size share a camera (a zoom setting or a second phone is a camera of its
own); photos without any of these EXIF fields share one only when every photo of the folder is alike
(same size, no EXIF: one camera took them, as before), else each gets its own.
"""

from __future__ import annotations

from dataclasses import dataclass

from ...io.photos import PhotoExif


@dataclass(frozen=True)
class CameraGroup:
    """Photos that share one camera, and what they share."""

    names: list[str]
    device: str
    size: tuple[int, int]
    focal_mm: float | None
    focal_px: float | None
    """The EXIF focal length in pixels at the staged size (None: EXIF does not tell)."""

    def record(self) -> dict:
        return {"device": self.device, "size": list(self.size), "focal_mm": self.focal_mm,
                "focal_px": None if self.focal_px is None else round(self.focal_px, 2), "photos": len(self.names)}


def camera_groups(names: list[str], sizes: dict[str, tuple[int, int]], exifs: dict[str, PhotoExif],
                  intrinsics: str, stored_widths: dict[str, int] | None = None) -> list[CameraGroup]:
    """The cameras of ``names`` (``sizes``: staged (width, height); ``exifs``: each photo's EXIF;
    ``stored_widths``: the source file's own pixel width, for a focal-plane resolution) for
    ``intrinsics`` auto / shared / per_image, in order of their first photo by name.

    >>> e = {"a": PhotoExif("A", "1", 4.2), "b": PhotoExif("A", "1", 4.2), "c": PhotoExif("B", "2", 6.0)}
    >>> [g.names for g in camera_groups(["a", "b", "c"], dict.fromkeys("abc", (64, 48)), e, "auto")]
    [['a', 'b'], ['c']]
    """
    stored_widths = stored_widths or {}

    def key(name: str) -> tuple:
        e = exifs.get(name, PhotoExif())
        return (e.make, e.model, e.focal_mm, e.focal_35mm, sizes[name])

    if intrinsics == "shared" or (intrinsics == "auto" and len({key(n) for n in names}) == 1):
        buckets = [sorted(names)]
    elif intrinsics == "per_image":
        buckets = [[n] for n in sorted(names)]
    else:
        by_key: dict[tuple, list[str]] = {}
        singles = []
        for name in sorted(names):
            e = exifs.get(name, PhotoExif())
            if e.make or e.model or e.focal_mm or e.focal_35mm:
                by_key.setdefault(key(name), []).append(name)
            else:
                singles.append([name])
        buckets = sorted([*by_key.values(), *singles], key=lambda g: g[0])
    out = []
    for group in buckets:
        first = group[0]
        e = exifs.get(first, PhotoExif())
        w, h = sizes[first]
        focals = [exifs.get(n, PhotoExif()).focal_px(*sizes[n], stored_widths.get(n)) for n in group]
        focal = focals[0] if focals and all(f is not None for f in focals) and len(set(focals)) == 1 else None
        out.append(CameraGroup(group, e.device, (w, h), e.focal_mm, focal))
    return out


def intrinsics_label(groups: list[CameraGroup], num_images: int) -> str:
    """'shared' (one camera), 'per_image' (one each) or 'per_device' (in between), for the summary."""
    if len(groups) == 1:
        return "shared"
    return "per_image" if len(groups) == num_images else "per_device"
