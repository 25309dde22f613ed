"""`mvs-recon export OUT --format ply|obj|glb`: the files load back (trimesh), the GLBs are valid
glTF 2.0 (header and JSON chunk checked here; the Khronos validator when installed), and the
command lists what it wrote."""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scenes import render_scene, write_workspace

from mvs_pipeline.errors import InputError
from mvs_pipeline.export.layouts import describe_files, export
from mvs_pipeline.io.ply import read_point_ply
from mvs_pipeline.pipeline import run_stage
from mvs_pipeline.stages.fuse import FuseConfig
from mvs_pipeline.stages.mesh.stage import MeshConfig
from mvs_pipeline.workspace import Workspace

fuse = partial(run_stage, "fuse")
mesh_run = partial(run_stage, "mesh")

REPO = Path(__file__).resolve().parents[2]
NODE_MODULES = REPO / ".test_deps" / "node_modules"


@pytest.fixture(scope="module")
def textured(tmp_path_factory):
    scene = render_scene("object", num_cams=10, width=160, height=120)
    ws = write_workspace(scene, tmp_path_factory.mktemp("ws") / "ws")
    fuse(ws, FuseConfig(min_views=2))
    mesh_run(ws, MeshConfig(depth=6, texture_size=256, texture_photos=6, texture_max_triangles=5000))
    return ws


@pytest.fixture
def plain(textured, tmp_path):
    """The same workspace without the textured mesh (as with mesh.texture: false)."""
    ws = Workspace(tmp_path / "plain")
    shutil.copytree(textured.root, ws.root)
    for p in ws.mesh_dir.glob("textured.*"):
        p.unlink()
    return ws


def glb_json(path: Path) -> dict:
    """The JSON chunk of a GLB, after checking the 12-byte header and the chunk layout."""
    data = path.read_bytes()
    magic, version, length = struct.unpack("<4sII", data[:12])
    assert (magic, version, length) == (b"glTF", 2, len(data)), path
    chunk_len, chunk_type = struct.unpack("<I4s", data[12:20])
    assert chunk_type == b"JSON" and chunk_len % 4 == 0
    doc = json.loads(data[20:20 + chunk_len])
    if len(data) > 20 + chunk_len:
        bin_len, bin_type = struct.unpack("<I4s", data[20 + chunk_len:28 + chunk_len])
        assert bin_type == b"BIN\x00" and 28 + chunk_len + bin_len == len(data)
        assert doc["buffers"][0]["byteLength"] <= bin_len
    assert doc["asset"]["version"] == "2.0"
    return doc


def test_glb_export_textured_mesh_and_cloud(textured, tmp_path):
    res = export(textured, "glb", tmp_path / "glb")
    assert res["files"] == ["cloud.glb", "textured.glb"]
    doc = glb_json(tmp_path / "glb" / "textured.glb")
    prim = doc["meshes"][0]["primitives"][0]
    assert {"POSITION", "TEXCOORD_0"} <= set(prim["attributes"]) and doc["images"] and doc["textures"]
    tm = trimesh.load(str(tmp_path / "glb" / "textured.glb"), force="mesh")
    assert isinstance(tm.visual, trimesh.visual.TextureVisuals)
    width, height = tm.visual.material.baseColorTexture.size  # the atlas: texture_size wide, as tall as it needs
    assert width == 256 and 0 < height <= 256
    cloud_doc = glb_json(tmp_path / "glb" / "cloud.glb")
    cprim = cloud_doc["meshes"][0]["primitives"][0]
    assert cprim.get("mode") == 0 and "COLOR_0" in cprim["attributes"]  # glTF points with colours
    cloud = trimesh.load(str(tmp_path / "glb" / "cloud.glb"))
    geom = next(iter(cloud.geometry.values())) if isinstance(cloud, trimesh.Scene) else cloud
    n = len(read_point_ply(textured.fused_ply_path)["x"])
    assert len(geom.vertices) == n
    assert len(np.unique(np.asarray(geom.colors)[:, :3], axis=0)) > 10


def test_glb_export_without_texture_has_vertex_colours(plain, tmp_path):
    res = export(plain, "glb", tmp_path / "glb")
    assert res["files"] == ["cloud.glb", "mesh.glb"]
    assert "COLOR_0" in glb_json(tmp_path / "glb" / "mesh.glb")["meshes"][0]["primitives"][0]["attributes"]


def _validator() -> list[str]:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node not installed: the Khronos glTF validator (npm gltf-validator) cannot run")
    if not (NODE_MODULES / "gltf-validator" / "package.json").is_file():
        pytest.skip("npm package gltf-validator not in .test_deps/: run scripts/install_test_deps.sh")
    return [node, str(Path(__file__).with_name("gltf_validate.js"))]


@pytest.mark.parametrize("texture", [True, False])
def test_glbs_pass_the_khronos_validator(textured, plain, tmp_path, texture):
    cmd = _validator()
    res = export(textured if texture else plain, "glb", tmp_path / "glb")
    for name in res["files"]:
        out = subprocess.run([*cmd, str(tmp_path / "glb" / name)], capture_output=True, text=True, timeout=120,
                             env={"NODE_PATH": str(NODE_MODULES), "PATH": "/usr/bin:/bin"})
        assert out.returncode == 0, out.stderr
        report = json.loads(out.stdout)
        assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
        assert report["issues"]["numWarnings"] == 0, report["issues"]["messages"][:5]


def test_validator_finds_a_broken_glb(textured, tmp_path):
    """The validation above can fail: a GLB whose declared length lies is reported."""
    cmd = _validator()
    data = bytearray(textured.textured_glb_path.read_bytes())
    data[8:12] = struct.pack("<I", len(data) + 100)
    bad = tmp_path / "bad.glb"
    bad.write_bytes(bytes(data))
    out = subprocess.run([*cmd, str(bad)], capture_output=True, text=True, timeout=120,
                         env={"NODE_PATH": str(NODE_MODULES), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["issues"]["numErrors"] > 0


def test_obj_export_textured(textured, tmp_path):
    res = export(textured, "obj", tmp_path / "obj")
    assert res["files"] == ["textured.mtl", "textured.obj", "textured.png"]
    tm = trimesh.load(str(tmp_path / "obj" / "textured.obj"), force="mesh")
    assert isinstance(tm.visual, trimesh.visual.TextureVisuals)
    width, height = tm.visual.material.image.size  # the atlas: texture_size wide, as tall as it needs
    assert width == 256 and 0 < height <= 256


def test_obj_export_without_texture_keeps_vertex_colours(plain, tmp_path):
    res = export(plain, "obj", tmp_path / "obj")
    assert res["files"] == ["mesh.obj"]
    tm = trimesh.load(str(tmp_path / "obj" / "mesh.obj"), force="mesh", process=False)
    cols = np.asarray(tm.visual.vertex_colors)[:, :3]
    assert len(tm.vertices) == len(trimesh.load(str(plain.mesh_ply_path), force="mesh", process=False).vertices)
    assert len(np.unique(cols, axis=0)) > 10


def test_ply_export_copies_cloud_and_mesh(textured, tmp_path):
    res = export(textured, "ply", tmp_path / "ply")
    assert res["files"] == ["fused.ply", "mesh.ply"]
    assert (tmp_path / "ply" / "mesh.ply").read_bytes() == textured.mesh_ply_path.read_bytes()
    assert (tmp_path / "ply" / "fused.ply").read_bytes() == textured.fused_ply_path.read_bytes()


def test_export_errors(textured, tmp_path):
    empty = Workspace(tmp_path / "empty")
    empty.root.mkdir()
    with pytest.raises(InputError, match="nothing to export as glb"):
        export(empty, "glb")
    with pytest.raises(InputError, match="unknown export format 'stl'"):
        export(textured, "stl")
    with pytest.raises(InputError, match="depth-map exports"):
        export(textured, "glb", tmp_path / "x", filtered=True)
    dest = tmp_path / "busy"
    dest.mkdir()
    (dest / "keep.txt").write_text("x")
    with pytest.raises(InputError, match="not empty"):
        export(textured, "ply", dest)
    assert (dest / "keep.txt").is_file()
    assert export(textured, "ply", dest, overwrite=True)["files"] == ["fused.ply", "mesh.ply"]


def test_cli_export_lists_what_it_wrote(textured, tmp_path, capsys):
    from mvs_pipeline.cli import main

    for fmt, names in (("glb", ["cloud.glb", "textured.glb"]), ("obj", ["textured.obj", "textured.png"]),
                       ("ply", ["fused.ply", "mesh.ply"])):
        assert main(["export", str(textured.root), "--format", fmt, "--to", str(tmp_path / fmt)]) == 0
        out = capsys.readouterr().out
        assert f"as {fmt} -> {tmp_path / fmt}" in out
        for name in names:
            assert f"  {name}  (" in out, out
    assert main(["export", str(textured.root), "--format", "glb", "--to", str(tmp_path / "glb")]) != 0
    assert "not empty" in capsys.readouterr().err


def test_describe_files_groups_big_folders(tmp_path):
    (tmp_path / "images").mkdir()
    for i in range(8):
        (tmp_path / "images" / f"{i}.jpg").write_bytes(b"x" * 1024)
    (tmp_path / "pair.txt").write_text("1")
    files = sorted(["pair.txt"] + [f"images/{i}.jpg" for i in range(8)])
    assert describe_files(tmp_path, files) == ["pair.txt  (1 B)", "images/  (8 files, 8.0 KB)"]


def test_glb_is_y_up_in_metres_when_the_frame_is_z_up(plain, tmp_path):
    """glTF is +Y up: with frame.json saying z up, (x, y, z) of mesh.ply and fused.ply come out as
    (x, z, -y), and the unit is in asset.extras; without frame.json the coordinates are unchanged."""
    from mvs_pipeline.io.frame import write_frame
    from mvs_pipeline.io.ply import read_header_comments

    assert {"unit unknown", "up unknown"} <= set(read_header_comments(plain.mesh_ply_path))
    assert {"unit unknown", "up unknown"} <= set(read_header_comments(plain.fused_ply_path))
    export(plain, "glb", tmp_path / "before")
    assert glb_json(tmp_path / "before" / "mesh.glb")["asset"]["extras"]["up"] == "unknown"
    write_frame(plain.frame_json_path, {"unit": "metre", "up": "+z", "scale_source": "gps"})
    export(plain, "glb", tmp_path / "after")
    assert glb_json(tmp_path / "after" / "mesh.glb")["asset"]["extras"] == {
        "unit": "metre", "up": "+y", "scale_source": "gps", "generator": "mvs_pipeline"}
    ply = trimesh.load(str(plain.mesh_ply_path), process=False, force="mesh").vertices
    for folder, want in (("before", ply), ("after", ply[:, [0, 2, 1]] * [1, 1, -1])):
        glb = trimesh.load(str(tmp_path / folder / "mesh.glb"), process=False, force="mesh").vertices
        assert np.allclose(glb, want, atol=1e-5), folder
    pts = read_point_ply(plain.fused_ply_path)
    cloud = trimesh.load(str(tmp_path / "after" / "cloud.glb"))
    geom = next(iter(cloud.geometry.values())) if isinstance(cloud, trimesh.Scene) else cloud
    assert np.allclose(geom.vertices, np.stack([pts["x"], pts["z"], -pts["y"]], 1), atol=1e-5)
