"""Textured mesh: the baked texture reproduces the photos, exposure differences are evened out, the
OBJ and GLB load back in trimesh with their texture, and bad workspaces give one clear error."""

from __future__ import annotations

import doctest
import re
import shutil
from functools import partial

import cv2
import numpy as np
import open3d as o3d
import pycolmap
import pytest
import trimesh
from scenes import render_scene, write_workspace

from mvs_pipeline.errors import InputError, StageError
from mvs_pipeline.geometry.intrinsics import PinholeCamera
from mvs_pipeline.pipeline import run_stage
from mvs_pipeline.report.render import BACKGROUND, MeshRenderer
from mvs_pipeline.stages.fuse import FuseConfig
from mvs_pipeline.stages.mesh import texture
from mvs_pipeline.stages.mesh.stage import MeshConfig
from mvs_pipeline.workspace import Workspace

fuse = partial(run_stage, "fuse")
mesh_run = partial(run_stage, "mesh")

TEX = dict(depth=7, texture_size=512, texture_photos=8, texture_max_triangles=20_000)


@pytest.fixture(scope="module")
def obj():
    return render_scene("object", num_cams=16, width=240, height=180)


@pytest.fixture(scope="module")
def fused(obj, tmp_path_factory):
    """A workspace of the rendered torus with its fused cloud (copied by each test that changes it)."""
    ws = write_workspace(obj, tmp_path_factory.mktemp("fused") / "ws")
    fuse(ws, FuseConfig(min_views=2))
    return ws


@pytest.fixture(scope="module")
def textured(fused, tmp_path_factory):
    ws = Workspace(tmp_path_factory.mktemp("textured") / "ws")
    shutil.copytree(fused.root, ws.root)
    return ws, mesh_run(ws, MeshConfig(**TEX))


def _copy(ws: Workspace, dest) -> Workspace:
    shutil.copytree(ws.root, dest)
    return Workspace(dest)


def _render_from_photo(tm: trimesh.Trimesh, scene, name: str, flip: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Render of a textured trimesh [H,W,3] from photo ``name``'s camera, and where it hit [H,W]."""
    tex = np.asarray(tm.visual.material.baseColorTexture.convert("RGB"))
    faces = np.asarray(tm.faces)
    cam = PinholeCamera(name, scene.K[name], scene.cam_from_world[name], scene.width, scene.height)
    uvs = np.asarray(tm.visual.uv)[faces]
    img = MeshRenderer(tm.vertices, faces, None, uvs, tex[::-1] if flip else tex).render(cam)
    probe = MeshRenderer(tm.vertices, faces, np.full((len(tm.vertices), 3), 255.0)).render(cam)
    return img, np.any(probe != BACKGROUND, axis=-1)


def _photo_error(tm, scene, names, flip=False, photos=None) -> float:
    """Median colour difference [0..255] between renders of the texture and the photos, on the
    object (inner pixels: eroded hit and depth masks), after one least-squares gain per channel
    (the render's shading and the photos' own light differ by a smooth factor)."""
    errs = []
    for name in names:
        img, hit = _render_from_photo(tm, scene, name, flip)
        photo = (photos or scene.images)[name].astype(np.float64)
        mask = hit & (scene.depths[name] > 0)
        mask = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        a, b = img[mask].astype(np.float64), photo[mask]
        gain = (a * b).sum(0) / np.maximum((a * a).sum(0), 1e-9)
        errs.append(np.median(np.abs(a * gain - b)))
    return float(np.median(errs))


# --- the stage ----------------------------------------------------------------------------------
def test_textured_obj_and_glb_load_back_with_the_texture(textured):
    ws, summary = textured
    info = summary["texture"]
    for key in ("obj", "mtl", "png", "glb"):
        assert (ws.mesh_dir / f"textured.{key}").is_file()
    mtl = ws.textured_mtl_path.read_text()
    assert "map_Kd textured.png" in mtl and "Kd 1.0 1.0 1.0" in mtl  # MTL multiplies the texture by Kd
    assert re.search(r"^newmtl (\S+)", mtl, re.M).group(1) in ws.textured_obj_path.read_text()[:300]
    assert "mtllib textured.mtl" in ws.textured_obj_path.read_text()
    for path in (ws.textured_obj_path, ws.textured_glb_path):
        tm = trimesh.load(str(path), force="mesh")
        assert isinstance(tm.visual, trimesh.visual.TextureVisuals), path
        image = tm.visual.material.baseColorTexture if path.suffix == ".glb" else tm.visual.material.image
        assert image.size[0] == 512 and 8 <= image.size[1] <= 512, path  # as high as the charts need
        assert tm.visual.uv.shape == (len(tm.vertices), 2)
        assert len(tm.faces) == info["triangles"] > 1000
        assert 0 <= tm.visual.uv.min() and tm.visual.uv.max() <= 1
    glb = ws.textured_glb_path.read_bytes()
    assert glb[:4] == b"glTF" and int.from_bytes(glb[4:8], "little") == 2
    assert int.from_bytes(glb[8:12], "little") == len(glb)
    assert len(info["photos"]) == 8 and info["registered_photos"] == 16
    assert info["charts"] >= 1 and info["photo_area_fraction"] > 0.8 and info["texels_per_photo_pixel"] > 0.5


def test_texture_reproduces_the_photos(textured, obj):
    """Rendered from a photo's own camera, the textured mesh looks like the photo; the same texture
    read upside down (the other UV convention) does not: the check can fail."""
    ws, _ = textured
    tm = trimesh.load(str(ws.textured_glb_path), force="mesh")
    names = obj.names[::5]
    good = _photo_error(tm, obj, names)
    bad = _photo_error(tm, obj, names, flip=True)
    assert good < 12, good
    assert bad > 2 * good, (good, bad)


def test_plain_mesh_gets_vertex_colours_from_the_photos(textured, obj):
    ws, _ = textured
    m = o3d.io.read_triangle_mesh(str(ws.mesh_ply_path))
    assert m.has_vertex_colors()
    cols = np.asarray(m.vertex_colors) * 255
    v = np.asarray(m.vertices)
    name = obj.names[0]
    uv, z = texture.project(v, obj.K[name], obj.cam_from_world[name])
    ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    ok = (z > 0) & (ui >= 0) & (vi >= 0) & (ui < obj.width) & (vi < obj.height)
    depth = np.zeros(len(v))
    depth[ok] = obj.depths[name][vi[ok], ui[ok]]
    ok &= np.abs(depth - z) < 0.01 * z  # vertices this photo sees
    assert ok.sum() > 100
    diff = np.abs(cols[ok] - obj.images[name][vi[ok], ui[ok]].astype(float))
    assert np.median(diff) < 15, np.median(diff)


def test_exposure_differences_are_evened_out(fused, textured, obj, tmp_path):
    """Three of the eight photos used darkened to 60%: their gains come out ~1/0.6 and the texture
    matches the original photos better than without exposure compensation."""
    ws = _copy(fused, tmp_path / "ws")
    chosen = textured[1]["texture"]["photos"]  # the photo selection depends on geometry only
    dark = chosen[1:7:2]
    for name in dark:
        img = cv2.imread(str(ws.images_dir / name))
        cv2.imwrite(str(ws.images_dir / name), (img * 0.6).astype(np.uint8))
    # every photo (Poisson is multi-threaded, so a new mesh may pick other photos), cheaper atlas
    quick = dict(TEX, texture_size=256, texture_max_triangles=8000, texture_photos=0)
    on = mesh_run(ws, MeshConfig(**quick))["texture"]
    assert set(dark) <= set(on["photos"]), (dark, on["photos"])
    tm_on = trimesh.load(str(ws.textured_glb_path), force="mesh")
    gains = {n: np.mean(g) for n, g in on["gains"].items()}
    for name in dark:
        assert 1.45 < gains[name] < 1.9, gains[name]
    assert all(0.9 < g < 1.1 for n, g in gains.items() if n not in dark), gains
    mesh_run(ws, MeshConfig(**quick, texture_exposure=False), overwrite=True)
    tm_off = trimesh.load(str(ws.textured_glb_path), force="mesh")
    err_on, err_off = _photo_error(tm_on, obj, on["photos"]), _photo_error(tm_off, obj, on["photos"])
    assert err_on < 0.8 * err_off, (err_on, err_off)


def test_missing_photo_is_one_clear_error(fused, tmp_path):
    ws = _copy(fused, tmp_path / "ws")
    gone = sorted(p.name for p in ws.images_dir.iterdir())[3]
    (ws.images_dir / gone).unlink()
    with pytest.raises(InputError, match=f"1 registered photo.*missing from .*images.*{gone}") as err:
        mesh_run(ws, MeshConfig(**TEX))
    assert "\n" not in str(err.value)
    assert not ws.textured_glb_path.exists()


def test_missing_photo_through_the_cli(fused, tmp_path, capsys):
    from mvs_pipeline.cli import main

    ws = _copy(fused, tmp_path / "ws")
    (ws.images_dir / sorted(p.name for p in ws.images_dir.iterdir())[0]).unlink()
    assert main(["mesh", str(ws.root), "--depth", "7"]) != 0
    err = capsys.readouterr().err
    assert "missing from" in err and "Traceback" not in err


def test_no_registered_photo_is_refused(fused, tmp_path):
    ws = _copy(fused, tmp_path / "ws")
    shutil.rmtree(ws.sparse_dir)
    ws.sparse_dir.mkdir()
    pycolmap.Reconstruction().write(str(ws.sparse_dir))
    with pytest.raises(StageError, match="no registered photo"):
        mesh_run(ws, MeshConfig(**TEX))


def test_mesh_no_photo_sees_is_refused(fused, tmp_path):
    ws = _copy(fused, tmp_path / "ws")
    far = o3d.geometry.TriangleMesh.create_sphere(0.5).translate((100.0, 0, 0))
    far.compute_vertex_normals()
    with pytest.raises(StageError, match="none of the registered photos sees it"):
        texture.texture_mesh(ws, far, **MeshConfig(**TEX).texture_options())


def test_texture_off_keeps_the_plain_mesh(fused, tmp_path):
    ws = _copy(fused, tmp_path / "ws")
    summary = mesh_run(ws, MeshConfig(depth=7, texture=False))
    assert "texture" not in summary and not ws.textured_glb_path.exists() and ws.mesh_ply_path.is_file()


def test_bad_texture_config_is_rejected():
    from mvs_pipeline.config import from_dict
    from mvs_pipeline.errors import ConfigError

    with pytest.raises(ConfigError):
        from_dict(MeshConfig, {"texture_size": 100})
    with pytest.raises(ConfigError):
        from_dict(MeshConfig, {"texture_photos": -1})


def test_presets_texture_settings():
    from mvs_pipeline.pipeline import load_pipeline_config

    for preset in ("fast", "default", "high"):
        cfg = load_pipeline_config(preset, {})["mesh"]
        assert cfg.texture, preset
    assert load_pipeline_config("fast", {})["mesh"].texture_size < load_pipeline_config("high", {})["mesh"].texture_size


# --- pure helpers -------------------------------------------------------------------------------
def test_doctests():
    assert doctest.testmod(texture).failed == 0


def test_select_views_prefers_complementary_photos():
    w = np.zeros((4, 100))
    w[0, :60] = 1.0  # left part
    w[1, :55] = 1.1  # left part again, slightly better
    w[2, 50:] = 0.8  # right part
    w[3, 40:70] = 0.1
    assert texture.select_views(w, 2) == [1, 2]
    assert texture.select_views(w, 10)[:3] == [1, 2, 0]
    with pytest.raises(ValueError):
        texture.select_views(np.zeros(3), 1)


def test_exposure_gains_recover_known_gains():
    rng = np.random.default_rng(0)
    true = np.array([[1.0, 1.0, 1.0], [0.7, 0.75, 0.8], [1.0, 1.0, 1.0], [1.3, 1.2, 1.25], [1.0, 1.0, 1.0]])
    albedo = rng.uniform(0.1, 0.7, (500, 3))
    seen = rng.uniform(size=(5, 500)) < 0.6
    colors = np.clip(albedo[None] * true[:, None] + rng.normal(0, 0.005, (5, 500, 3)), 0, 1)
    g = texture.exposure_gains(colors, seen)
    np.testing.assert_allclose(g * true, np.ones_like(true), atol=0.03)
    # a photo that shares nothing keeps gain 1
    seen[4] = False
    seen[4, :3] = True
    assert np.allclose(texture.exposure_gains(colors, seen)[4], 1.0)
    with pytest.raises(ValueError):
        texture.exposure_gains(colors, seen[:, :10])


def test_unshare_uv_seams_round_trip():
    rng = np.random.default_rng(1)
    faces = rng.integers(0, 30, (50, 3))
    corner = rng.uniform(size=(50, 3, 2))
    corner[faces == 7] = (0.25, 0.5)  # vertex 7 has one UV everywhere: not split
    src, uvs, new = texture.unshare_uv_seams(faces, corner)
    np.testing.assert_array_equal(src[new], faces)
    np.testing.assert_allclose(uvs[new], corner, atol=1e-6)
    assert (src == 7).sum() == 1
    with pytest.raises(ValueError):
        texture.unshare_uv_seams(faces, corner[:, :2])


def test_view_quality_occlusion_and_frame():
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    pts = np.array([[0, 0, 2.0], [0, 0, 4.0], [5, 0, 2.0], [0, 0, -1.0]])
    nrm = np.array([[0, 0, -1.0]] * 4)
    w, _ = texture.view_quality(pts, nrm, K, np.eye(4), 101, 101)
    assert w[0] == pytest.approx(100 * 100 / 4) and w[1] == pytest.approx(w[0] / 4)
    assert w[2] == 0 and w[3] == 0  # outside the frame, behind the camera
    # a wall between camera and the far point hides it
    wall = o3d.geometry.TriangleMesh.create_box(2, 2, 0.01).translate((-1, -1, 3.0))
    vis = texture.Visibility(np.asarray(wall.vertices), np.asarray(wall.triangles), 1.0)
    photo = PinholeCamera("p", K, np.eye(4), 101, 101)
    w2, _ = vis.quality(pts, nrm, K, photo, 101, 101)
    assert w2[0] > 0 and w2[1] == 0


def test_streamed_vertex_colours_equal_the_blend():
    rng = np.random.default_rng(2)
    K = np.array([[50.0, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])
    pts = np.concatenate([rng.uniform(-0.5, 0.5, (200, 2)), np.full((200, 1), 3.0)], 1)
    nrm = np.tile([0, 0, -1.0], (200, 1))
    cams, images = [], []
    for i in range(3):
        T = np.eye(4)
        T[0, 3] = 0.3 * (i - 1)
        cams.append(PinholeCamera(f"p{i}", K, T, 64, 48))
        images.append(rng.uniform(size=(48, 64, 3)).astype(np.float32))
    wall = o3d.geometry.TriangleMesh.create_box(0.1, 0.1, 0.01).translate((5, 5, 5))  # occludes nothing
    vis = texture.Visibility(np.asarray(wall.vertices), np.asarray(wall.triangles), 1.0)
    got, seen, _ = texture.photo_vertex_colors(vis, pts, nrm, cams, images, [K] * 3)
    w = np.stack([vis.quality(pts, nrm, K, c, 64, 48)[0] for c in cams])
    cols = np.stack([texture.sample_colors(im, vis.quality(pts, nrm, K, c, 64, 48)[1])
                     for c, im in zip(cams, images, strict=True)])
    want, want_seen = texture.blend_colors(cols, w)
    np.testing.assert_array_equal(seen, want_seen)
    np.testing.assert_allclose(got[seen], want[seen], atol=1e-5)
    assert seen.mean() > 0.5


def test_unshare_uv_seams_matches_unique_rows():
    """The sort-based split gives np.unique(axis=0)'s rows, order and inverse."""
    rng = np.random.default_rng(3)
    faces = rng.integers(0, 40, (300, 3))
    corner = rng.choice(np.linspace(0, 1, 5), size=(300, 3, 2))  # few distinct UVs: many shared corners
    src, uvs, new = texture.unshare_uv_seams(faces, corner)
    q = np.round(corner.reshape(-1, 2) * (1 << 20)).astype(np.int64)
    keys = np.stack([faces.reshape(-1), q[:, 0], q[:, 1]], 1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    np.testing.assert_array_equal(src, uniq[:, 0])
    np.testing.assert_array_equal(new.reshape(-1), inverse.reshape(-1))
    np.testing.assert_allclose(uvs[new], corner, atol=1e-6)


def test_any_hit_occlusion_equals_the_first_hit_test():
    """Visibility.unoccluded (any hit on the segment shortened by tol) against the first-hit rule
    (t_hit * length >= length - tol) on random points around two walls."""
    walls = o3d.geometry.TriangleMesh.create_box(2, 2, 0.01).translate((-1, -1, 3.0))
    walls += o3d.geometry.TriangleMesh.create_box(1, 3, 0.01).translate((0, -1.5, 4.5))
    v, f = np.asarray(walls.vertices), np.asarray(walls.triangles)
    vis = texture.Visibility(v, f, 1.0)
    rng = np.random.default_rng(4)
    pts = rng.uniform((-2, -2, 1), (2, 2, 6), (5000, 3))
    pts[:300, 2] = 3.01  # on the first wall's top face: seen, within tol of the hit
    center = np.array([0.1, -0.2, 0.0])
    d = pts - center
    length = np.linalg.norm(d, axis=1)
    rays = np.concatenate([np.broadcast_to(center, d.shape), d], 1).astype(np.float32)
    t = vis.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    want = t * length >= length - vis.tol
    got = vis.unoccluded(pts, center)
    assert want.mean() > 0.2 and (~want).mean() > 0.2  # both kinds present
    assert (got != want).sum() <= 2  # float32 ties at the tolerance only


def test_sample_colors_is_bilinear():
    rng = np.random.default_rng(5)
    img = rng.uniform(size=(30, 40, 3)).astype(np.float32)
    uv = np.concatenate([rng.uniform(-3, 43, (5000, 2)), [[np.nan, 2.0], [39.0, 29.0], [0.0, 0.0]]])
    x = np.clip(np.nan_to_num(uv[:, 0]), 0, 39)
    y = np.clip(np.nan_to_num(uv[:, 1]), 0, 29)
    x0, y0 = np.minimum(np.floor(x), 38).astype(int), np.minimum(np.floor(y), 28).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    want = ((img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx) * (1 - fy)
            + (img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx) * fy)
    got = texture.sample_colors(img, uv)
    assert got.shape == (len(uv), 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-4)
    assert texture.sample_colors(img, np.zeros((0, 2))).shape == (0, 3)


def test_decimated_copy_sees_what_its_side_of_a_thin_slab_sees():
    """The texture copy takes each vertex's visibility from the nearest mesh vertex facing its way: on a
    slab thinner than its edges, the top's vertices never take the hidden bottom's weights."""
    slab = o3d.geometry.TriangleMesh.create_box(1, 1, 0.002).subdivide_midpoint(4)
    slab.compute_vertex_normals()
    copy = texture._texture_mesh_copy(slab, len(slab.triangles) // 3)
    assert 0 < len(copy.triangles) <= len(slab.triangles) // 3 and copy.has_vertex_normals()
    assert texture._texture_mesh_copy(slab, 0) is slab
    v, n = np.asarray(slab.vertices), np.asarray(slab.vertex_normals)
    cv, cn = np.asarray(copy.vertices), np.asarray(copy.vertex_normals)
    near = texture.nearest_alike(v, n, cv, cn)
    matched = near >= 0
    assert matched.mean() > 0.9
    assert (np.sum(n[near[matched]] * cn[matched], 1) > 0.5).all()
    top = cn[:, 2] > 0.9
    assert (v[near[matched & top], 2] > 0.001).all()  # tops map to tops
