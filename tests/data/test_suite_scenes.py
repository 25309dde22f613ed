import json

import numpy as np
import pytest

from mvs_pipeline.data.render import pixel_rays
from mvs_pipeline.data.suite_scenes import (
    KINDS,
    SuiteRender,
    part_of_triangles,
    render_suite_scene,
    scene_name,
    split,
    write_suite_scene,
)

TINY = SuiteRender(views=3, height=36, width=48, supersample=1)


def test_same_kind_and_seed_give_the_same_scene():
    a, b = render_suite_scene("object", 3, TINY), render_suite_scene("object", 3, TINY)
    c = render_suite_scene("object", 5, TINY)
    assert all(np.array_equal(x, y) for x, y in zip(a["images"], b["images"], strict=True))
    assert np.array_equal(a["depths"], b["depths"]) and np.array_equal(a["cam_from_world"], b["cam_from_world"])
    assert np.array_equal(np.asarray(a["mesh"].vertices), np.asarray(b["mesh"].vertices))
    assert not np.array_equal(a["depths"], c["depths"])


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_renders_a_surface_and_its_parts_cover_the_mesh(kind):
    data = render_suite_scene(kind, 0, TINY)
    assert all((d > 0).mean() > 0.3 for d in data["depths"])
    n = len(data["mesh"].triangles)
    covered = np.concatenate([np.arange(lo, hi) for ranges in data["parts"].values() for lo, hi in ranges])
    assert np.array_equal(np.sort(covered), np.arange(n))
    assert (part_of_triangles(data["parts"], np.arange(n)) != "").all()
    # one camera per capture: SfM shares the intrinsics of photos of one size
    assert np.allclose(data["K"], data["K"][:1])


def test_gt_mesh_gives_the_rendered_depth(tmp_path):
    """The written true surface is what the views saw: rays cast on gt_mesh.ply hit at the rendered depth."""
    import open3d as o3d

    data = render_suite_scene("block", 1, TINY)
    write_suite_scene(tmp_path, data, TINY)
    assert json.loads((tmp_path / "scene.json").read_text())["split"] == "check"
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "gt_mesh.ply"))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    for i in range(TINY.views):
        origins, dirs = pixel_rays(data["K"][i], data["cam_from_world"][i], TINY.height, TINY.width)
        t = rc.cast_rays(o3d.core.Tensor(np.concatenate([origins, dirs], 1).astype(np.float32)))["t_hit"].numpy()
        depth = np.where(np.isfinite(t), t, 0).reshape(TINY.height, TINY.width)
        stored = np.load(tmp_path / "depths" / f"{i:08d}.npy")
        assert np.array_equal(depth > 0, stored > 0)
        np.testing.assert_allclose(depth, stored, rtol=1e-4, atol=1e-3)


def test_split_by_seed_and_names():
    assert [split(s) for s in range(4)] == ["tune", "check", "tune", "check"]
    assert scene_name("thin", 7) == "thin-7"
    with pytest.raises(ValueError, match="unknown suite kind"):
        render_suite_scene("castle", 0, TINY)
