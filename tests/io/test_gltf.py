"""The GLB's +Y-up turn and the way back: what the mesh stage writes, the report reads in our frame."""

from __future__ import annotations

import numpy as np
import trimesh
from PIL import Image

from mvs_pipeline.io.gltf import glb_bytes, glb_up, to_z_up
from mvs_pipeline.report.data import load_textured_mesh


def _textured_box() -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    box.apply_translation((0.5, -1.0, 4.0))
    uv = np.random.default_rng(0).random((len(box.vertices), 2))
    image = Image.fromarray(np.full((8, 8, 3), 200, np.uint8))
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
    return box


def test_glb_is_y_up_and_reads_back_in_our_frame(tmp_path):
    box = _textured_box()
    z_up = tmp_path / "z_up.glb"
    z_up.write_bytes(glb_bytes(box, {"up": "+z", "unit": "metre"}))
    assert glb_up(z_up.read_bytes()) == "+y"
    raw = trimesh.load(str(z_up), force="mesh", process=False)
    # in the file the box's z extent (3) is along +y
    assert np.allclose(np.ptp(np.asarray(raw.vertices), axis=0), (1.0, 3.0, 2.0))
    back = load_textured_mesh(z_up)
    assert np.allclose(np.sort(back.vertices, axis=0), np.sort(np.asarray(box.vertices), axis=0))

    unknown = tmp_path / "unknown.glb"
    unknown.write_bytes(glb_bytes(box, {"up": "unknown"}))
    assert glb_up(unknown.read_bytes()) == "unknown"
    assert np.allclose(np.sort(load_textured_mesh(unknown).vertices, axis=0),
                       np.sort(np.asarray(box.vertices), axis=0))
    assert glb_up(b"not a glb") == "unknown"
    v = np.random.default_rng(1).random((4, 3))
    assert np.allclose(to_z_up(v[:, [0, 2, 1]] * (1, 1, -1)), v)
