"""Pseudo labels: consistent pixels kept, corrupted ones dropped; the scene loads as training data;
the command's bad inputs are one clear error with nothing written."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import render_scene, write_workspace

from mvs_pipeline.cli import main
from mvs_pipeline.data.datasets import DataConfig, MVSDataset, find_scenes
from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.io.views import read_views
from mvs_pipeline.stages.adapt.pseudo_labels import LabelConfig, label_maps


@pytest.fixture(scope="module")
def table():
    return render_scene("table", num_cams=10, width=200, height=150)


def _corrupted(table, seed=0):
    """GT depth with 20% of the pixels moved by +-15 %: those must never become labels."""
    rng = np.random.default_rng(seed)
    depths, bad = {}, {}
    for n in table.names:
        d = table.depths[n].copy()
        out = (d > 0) & (rng.random(d.shape) < 0.2)
        d[out] *= np.where(rng.random(out.sum()) < 0.5, 0.85, 1.15)
        depths[n], bad[n] = d, out
    return depths, bad


def test_labels_keep_consistent_pixels_only(table, tmp_path):
    depths, bad = _corrupted(table)
    ws = write_workspace(table, tmp_path / "ws", depths=depths)
    cams = read_sparse_model(ws.sparse_dir, with_points=False).cameras
    views = read_views(ws.pairs_json_path)
    maps = {n: (depths[n], (depths[n] > 0).astype(np.float32)) for n in table.names}
    labelled = list(label_maps(table.names, views, cams, maps.get, LabelConfig()))
    assert [n for n, _, _ in labelled] == table.names
    coverage, wrong = [], []
    for name, label, mask in labelled:
        good = (table.depths[name] > 0) & ~bad[name]
        assert (label[mask] > 0).all() and (label[~mask] == 0).all()
        wrong.append(float((mask & bad[name]).sum()) / max(1, mask.sum()))
        coverage.append(float((mask & good).sum()) / good.sum())
    # a pixel 15% off agrees with 3 views at 1% only by accident (it lands on another surface)
    assert max(wrong) < 0.005, wrong
    assert np.median(coverage) > 0.2, coverage  # bilinear source samples touching a bad pixel disagree too
    clean = {n: (table.depths[n], (table.depths[n] > 0).astype(np.float32)) for n in table.names}
    full = [float(m.sum()) / (table.depths[n] > 0).sum()
            for n, _, m in label_maps(table.names, views, cams, clean.get, LabelConfig())]
    assert np.median(full) > 0.6, full  # exact depth: what >= 3 other views see is labelled
    strict = list(label_maps(table.names, views, cams, maps.get, LabelConfig(min_views=30)))
    assert all(not m.any() for _, _, m in strict)  # fewer sources than required: nothing labelled


def test_command_writes_a_loadable_training_scene(table, tmp_path, capsys):
    ws = write_workspace(table, tmp_path / "ws")
    dest = tmp_path / "labels" / "table"
    assert main(["pseudo-labels", str(ws.root), str(dest)]) == 0
    assert "of pixels labelled" in capsys.readouterr().out
    assert (dest / "scene.json").is_file() and len(list((dest / "depths").glob("*.npy"))) == len(table.names)
    cfg = DataConfig(root=str(dest.parent), num_views=3, crop=[128, 192], scale_range=[1.0, 1.0])
    sample = MVSDataset(find_scenes(cfg), cfg, train=False)[0]
    assert sample["images"].shape == (3, 3, 128, 192) and sample["mask"].mean() > 0.2
    assert (sample["depth"][sample["mask"]] > 0).all()


def test_command_bad_inputs(table, tmp_path, capsys):
    dest = tmp_path / "dest"
    assert main(["pseudo-labels", str(tmp_path / "nowhere"), str(dest)]) != 0
    assert "not an mvs-recon workspace" in capsys.readouterr().err
    ws = write_workspace(table, tmp_path / "ws", with_depth=False)
    assert main(["pseudo-labels", str(ws.root), str(dest)]) != 0
    assert "no finished depth stage" in capsys.readouterr().err
    ws = write_workspace(table, tmp_path / "ws2")
    assert main(["pseudo-labels", str(ws.root), str(dest), "--method", "magic"]) != 0
    assert "unknown depth method 'magic'" in capsys.readouterr().err
    dest.mkdir()
    (dest / "mine.txt").write_text("keep")
    assert main(["pseudo-labels", str(ws.root), str(dest)]) != 0
    assert "not empty" in capsys.readouterr().err
    assert (dest / "mine.txt").read_text() == "keep" and not (dest / "scene.json").exists()
    assert not (tmp_path / "nowhere").exists()
