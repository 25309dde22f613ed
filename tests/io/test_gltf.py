"""The GLB's +Y-up turn and the way back: what the mesh stage writes, the report reads in our frame."""

from __future__ import annotations

import numpy as np
import pytest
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


def test_textured_glb_reads_back_in_trimesh_and_the_report(tmp_path):
    """textured_glb_bytes: geometry turned +Y up, UVs with glTF's v down, the PNG stored as given."""
    import cv2

    from mvs_pipeline.io.gltf import textured_glb_bytes

    rng = np.random.default_rng(2)
    vertices = rng.uniform(-1, 1, (7, 3)) + (0, 0, 5)
    faces = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [6, 0, 3]])
    normals = rng.normal(size=(7, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    uvs = rng.uniform(size=(7, 2))
    texture = rng.integers(0, 255, (16, 32, 3), dtype=np.uint8)
    png = cv2.imencode(".png", texture[..., ::-1])[1].tobytes()
    path = tmp_path / "t.glb"
    path.write_bytes(textured_glb_bytes(vertices, faces, normals, uvs, png, {"up": "+z", "unit": "metre"}))
    assert glb_up(path.read_bytes()) == "+y"
    raw = trimesh.load(str(path), force="mesh", process=False)
    np.testing.assert_allclose(np.asarray(raw.vertices), vertices[:, [0, 2, 1]] * (1, 1, -1), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(raw.faces), faces)
    np.testing.assert_allclose(np.asarray(raw.visual.uv), uvs, atol=1e-6)  # trimesh flips v back
    np.testing.assert_array_equal(np.asarray(raw.visual.material.baseColorTexture.convert("RGB")), texture)
    assert raw.visual.material.doubleSided
    back = load_textured_mesh(path)  # the report's reader, in our frame
    np.testing.assert_allclose(back.vertices, vertices, atol=1e-5)
    np.testing.assert_array_equal(back.texture, texture)
    with pytest.raises(ValueError):
        textured_glb_bytes(vertices, faces + 10, normals, uvs, png, {})
