"""Stage sfm with pycolmap: registration on real photos, resume after an interruption, failure modes."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from frame_fixtures import write_images

from mvs_pipeline.config import from_dict
from mvs_pipeline.errors import ConfigError, StageError
from mvs_pipeline.geometry.similarity import apply_similarity, umeyama
from mvs_pipeline.io.colmap import load_reconstruction, read_sparse_model
from mvs_pipeline.pipeline import run_stage
from mvs_pipeline.stages.sfm import colmap, inputs, pairing
from mvs_pipeline.stages.sfm import stage as sfm
from mvs_pipeline.workspace import Workspace

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "bench"))
from bench_sfm import center_errors, middlebury_centers, projection_centers, strecha_centers  # noqa: E402

TEMPLE = "middlebury_templeSparseRing"
# reduced config for the default test run: temple at 480 px
SMALL = {"max_image_size": 480, "feature_max_image_size": 480, "max_num_features": 4000}


@pytest.fixture(scope="module")
def temple_small(tmp_path_factory):
    """One clean SfM run of templeSparseRing at 480 px, shared by the tests of this module."""
    from conftest import DATASETS

    data = DATASETS / TEMPLE
    if not data.is_dir():
        pytest.skip(f"shared dataset {TEMPLE} not found")
    ws = Workspace(tmp_path_factory.mktemp("temple") / "out")
    summary = run_stage("sfm", ws, from_dict(sfm.SfmConfig, SMALL), photos=data)
    return data, ws, summary


def test_temple_small_registers_and_aligns(temple_small):
    data, ws, summary = temple_small
    assert summary["num_images"] == 16
    assert summary["num_registered"] >= 15, summary["left_out"]
    assert summary["unreadable"] == []
    errors = center_errors(ws.sparse_dir, middlebury_centers(data / "templeSR_par.txt"))
    assert errors["rms_pct"] < 3.0, errors
    rec = load_reconstruction(ws.sparse_dir)
    assert {c.model_name for c in rec.cameras.values()} == {"PINHOLE"}
    names = sorted(p.name for p in ws.images_dir.iterdir())
    assert names == summary["registered"]
    assert max(rec.cameras[1].width, rec.cameras[1].height) <= 480
    log = ws.colmap_log_path.read_text()
    assert "Feature extraction" in log and "incremental" in log.lower()
    # what each step took, and what verification made of the pairs (OUT/sfm/matching.json)
    assert set(summary["steps_s"]) == {"staging", "features", "pairing_and_matching", "mapping", "frame",
                                       "undistortion"}
    assert all(v >= 0 for v in summary["steps_s"].values())
    stats = summary["matching_steps"]["exhaustive"]
    assert stats["pairs"] == 16 * 15 // 2 and stats["verified"] + stats["failed"] + stats["below_floor"] == 120
    assert stats["verified"] >= 15 and stats["time_s"] > 0
    assert stats["guided_pairs"] in (0, 120)  # one scene: one decision for every pair


def test_benchmark_camera_readers(tmp_path):
    """bench_sfm's Strecha and projection-matrix readers give the centre the cameras were written with."""
    rng = np.random.default_rng(3)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    C = np.array([1.5, -2.0, 7.25])
    K = np.array([[700.0, 0, 320], [0, 710, 240], [0, 0, 1]])
    rows = [*K, np.zeros(3), *R, C]
    (tmp_path / "0000.jpg.camera").write_text("".join(" ".join(map(str, r)) + "\n" for r in rows) + "640 480\n")
    P = K @ np.hstack([R, (-R @ C)[:, None]])
    np.savetxt(tmp_path / "00001_P.txt", 3.0 * P)  # any scale of P has the same centre
    assert strecha_centers(tmp_path, ["0000.jpg", "missing.jpg"]).keys() == {"0000.jpg"}
    np.testing.assert_allclose(strecha_centers(tmp_path, ["0000.jpg"])["0000.jpg"], C)
    np.testing.assert_allclose(projection_centers(tmp_path, ["00001._g.png"])["00001._g.png"], C, atol=1e-9)


def test_rerun_is_skipped(temple_small):
    data, ws, summary = temple_small
    stamp = (ws.sparse_dir / "images.bin").stat().st_mtime_ns
    again = run_stage("sfm", ws, from_dict(sfm.SfmConfig, SMALL), photos=data)
    assert again == summary
    assert (ws.sparse_dir / "images.bin").stat().st_mtime_ns == stamp
    with pytest.raises(ConfigError, match="different config"):
        run_stage("sfm", ws, from_dict(sfm.SfmConfig, {**SMALL, "max_num_features": 3000}), photos=data)
    assert (ws.sparse_dir / "images.bin").stat().st_mtime_ns == stamp


class Interrupt(Exception):
    pass


def test_resume_after_interruptions(temple_small, tmp_path, monkeypatch):
    """Interrupted while staging photos, then while extracting features: the rerun keeps finished
    items (same files, features not recomputed) and ends with the same reconstruction."""
    import pycolmap

    data, clean_ws, clean = temple_small
    ws = Workspace(tmp_path / "out")
    cfg = from_dict(sfm.SfmConfig, SMALL)

    staged: list[str] = []

    def stop_after_five(name):
        staged.append(name)
        if len(staged) == 5:
            raise Interrupt("killed while staging")

    monkeypatch.setattr(inputs, "_after_stage_hook", stop_after_five)
    with pytest.raises(Interrupt):
        run_stage("sfm", ws, cfg, photos=data)
    assert not ws.is_done("sfm")
    first = {n: (ws.sfm_input_dir / n).stat().st_mtime_ns for n in staged}
    assert len(first) == 5 and not list(ws.sfm_input_dir.glob(".*"))  # no half-written temp files

    real_extract = pycolmap.extract_features
    calls: list[list[str]] = []

    def extract_then_die(*args, image_names=(), **kwargs):
        calls.append(list(image_names))
        if len(calls) == 2:
            raise Interrupt("killed while extracting")
        return real_extract(*args, image_names=image_names, **kwargs)

    monkeypatch.setattr(inputs, "_after_stage_hook", lambda name: None)
    monkeypatch.setattr(pycolmap, "extract_features", extract_then_die)
    with pytest.raises(Interrupt):
        run_stage("sfm", ws, cfg, photos=data)
    extracted_before = set(calls[0])
    assert {n: (ws.sfm_input_dir / n).stat().st_mtime_ns for n in staged} == first

    calls.clear()
    monkeypatch.setattr(pycolmap, "extract_features", lambda *a, image_names=(), **k: (
        calls.append(list(image_names)), real_extract(*a, image_names=image_names, **k))[1])

    real_match = pycolmap.match_image_pairs
    matched: list[list[str]] = []

    def match_then_die(*args, pairing_options, **kwargs):
        # one call matches every pair, committing a block at a time: match the first block, then die
        pairs = Path(pairing_options.match_list_path).read_text().splitlines()
        assert len(pairs) == 16 * 15 // 2
        part = tmp_path / "first_block.txt"
        part.write_text("".join(f"{p}\n" for p in pairs[:pairing_options.block_size]))
        matched.append(pairs[:pairing_options.block_size])
        pairing_options.match_list_path = part
        real_match(*args, pairing_options=pairing_options, **kwargs)
        raise Interrupt("killed while matching")

    monkeypatch.setattr(pycolmap, "match_image_pairs", match_then_die)
    with pytest.raises(Interrupt):
        run_stage("sfm", ws, cfg, photos=data)
    matched_before = set(matched[0])
    matched.clear()
    monkeypatch.setattr(pycolmap, "match_image_pairs", lambda *a, pairing_options, **k: (
        matched.append(Path(pairing_options.match_list_path).read_text().splitlines()),
        real_match(*a, pairing_options=pairing_options, **k))[1])
    summary = run_stage("sfm", ws, cfg, photos=data)
    matched_now = {p for c in matched for p in c}
    assert len(matched_before) == 64 and matched_now.isdisjoint(matched_before)  # matched pairs not redone
    assert len(matched_now | matched_before) == 16 * 15 // 2
    extracted_now = {n for c in calls for n in c}
    assert extracted_now.isdisjoint(extracted_before)  # finished features not recomputed
    assert extracted_now | extracted_before == set(clean["registered"]) | set(clean["left_out"])
    assert {n: (ws.sfm_input_dir / n).stat().st_mtime_ns for n in staged} == first

    assert summary["registered"] == clean["registered"]
    a = read_sparse_model(clean_ws.sparse_dir, with_points=False).cameras
    b = read_sparse_model(ws.sparse_dir, with_points=False).cameras
    names = sorted(set(a) & set(b))
    src = np.stack([b[n].center for n in names])
    dst = np.stack([a[n].center for n in names])
    s, R, t = umeyama(src, dst)
    radius = np.linalg.norm(dst - dst.mean(0), axis=1).mean()
    # multi-threaded matching / bundle adjustment is not bit-reproducible: same cameras up to noise
    # of the order of the SfM error itself (~1% of the radius at 480 px)
    assert np.linalg.norm(apply_similarity(s, R, t, src) - dst, axis=1).max() < 0.03 * radius
    assert center_errors(ws.sparse_dir, middlebury_centers(data / "templeSR_par.txt"))["rms_pct"] < 3.0


def test_too_few_registered_is_a_stage_error(tmp_path):
    photos = tmp_path / "noise"
    write_images(photos, [f"n{i}.png" for i in range(4)], width=200, height=200)
    ws = Workspace(tmp_path / "out")
    with pytest.raises(StageError, match=r"registered (only )?\d+ of 4 images|0 registered"):
        run_stage("sfm", ws, sfm.SfmConfig(max_num_features=500), photos=photos)
    assert not ws.is_done("sfm")
    assert ws.database_path.is_file()  # features kept for a retry


def test_pycolmap_option_passthrough_is_checked():
    import pycolmap

    opts = pycolmap.FeatureExtractionOptions()
    colmap.set_options(opts, {"sift.peak_threshold": 0.004, "max_image_size": 640}, "sfm.extraction")
    assert opts.sift.peak_threshold == pytest.approx(0.004) and opts.max_image_size == 640
    with pytest.raises(ConfigError, match="unknown pycolmap option 'sift.peak'.*peak_threshold"):
        colmap.set_options(opts, {"sift.peak": 1}, "sfm.extraction")
    with pytest.raises(ConfigError, match="bad value"):
        colmap.set_options(opts, {"max_image_size": "big"}, "sfm.extraction")


def test_sfm_config_validation():
    with pytest.raises(ConfigError, match="matcher"):
        from_dict(sfm.SfmConfig, {"matcher": "vocab"})
    with pytest.raises(ConfigError, match="max_image_size"):
        from_dict(sfm.SfmConfig, {"max_image_size": 10})


@pytest.mark.slow
def test_temple_full_resolution_accuracy(dataset, tmp_path):
    """Issue 2 acceptance: >= 15/16 registered, centres within 1% of the ring radius after alignment."""
    data = dataset(TEMPLE)
    ws = Workspace(tmp_path / "out")
    summary = run_stage("sfm", ws, sfm.SfmConfig(), photos=data)
    assert summary["num_registered"] >= 15, summary["left_out"]
    errors = center_errors(ws.sparse_dir, middlebury_centers(data / "templeSR_par.txt"))
    assert errors["rms_pct"] < 1.0, errors


def test_views_on_temple(temple_small):
    """View selection on real SfM output: ring neighbours first, tight valid depth ranges."""
    from mvs_pipeline.stages import views

    data, ws, summary = temple_small
    centers = middlebury_centers(data / "templeSR_par.txt")
    run_stage("views", ws, views.ViewsConfig(), overwrite=True)
    from mvs_pipeline.io.views import read_views

    selected = read_views(ws.pairs_json_path)
    assert set(selected) == set(summary["registered"])
    for name, v in selected.items():
        assert v.range_source == "sparse" and v.num_points >= 20
        assert 0 < v.depth_min < v.depth_max < 3 * v.depth_min
        # the best source is one of the 3 calibrated cameras closest to the reference
        nearest = sorted((n for n in centers if n != name), key=lambda n: np.linalg.norm(centers[n] - centers[name]))
        assert v.sources[0] in nearest[:3], (name, v.sources, nearest[:3])


@pytest.mark.slow
def test_sigkill_mid_sfm_then_resume(dataset, tmp_path):
    """A real kill (SIGKILL) of `mvs-recon sfm` while it extracts features; the rerun finishes and keeps
    the photos staged before the kill."""
    import signal
    import subprocess
    import time

    data = dataset(TEMPLE)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "mvs_pipeline", "sfm", str(data), str(out)]
    repo = Path(__file__).resolve().parents[3]
    proc = subprocess.Popen(cmd, cwd=repo, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ws = Workspace(out)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if ws.database_path.is_file() and ws.database_path.stat().st_size > 500_000:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "sfm finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not ws.is_done("sfm")
    staged = {p.name: p.stat().st_mtime_ns for p in ws.sfm_input_dir.iterdir() if not p.name.startswith(".")}
    rerun = subprocess.run(cmd, cwd=repo, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    assert "already extracted" in rerun.stderr
    summary = ws.read_summary("sfm")
    assert summary["num_registered"] >= 15
    assert all((ws.sfm_input_dir / n).stat().st_mtime_ns == t for n, t in staged.items())
    assert not [p for p in ws.root.rglob(".*") if p.name != ".write_test"]  # no temp files left


def test_rendered_orbit_sfm_and_depth_ranges(tmp_path):
    """No shared data needed: SfM on a rendered scene recovers the known cameras, and each image's
    depth range (scaled to the true units) covers the rendered depths of that image."""
    from frame_fixtures import render_orbit

    from mvs_pipeline.io.views import read_views
    from mvs_pipeline.stages import views

    cams, depths = render_orbit(tmp_path / "photos")
    ws = Workspace(tmp_path / "out")
    summary = run_stage("sfm", ws, from_dict(sfm.SfmConfig, {"max_num_features": 2000}), photos=tmp_path / "photos")
    assert summary["num_registered"] == len(cams), summary["left_out"]
    truth = {c.name: -c.cam_from_world[:3, :3].T @ c.cam_from_world[:3, 3] for c in cams}
    errors = center_errors(ws.sparse_dir, truth)
    assert errors["rms_pct"] < 1.0, errors
    model = read_sparse_model(ws.sparse_dir, with_points=False).cameras
    s, _, _ = umeyama(np.stack([model[n].center for n in truth]), np.stack(list(truth.values())))
    run_stage("views", ws, views.ViewsConfig())
    for name, v in read_views(ws.pairs_json_path).items():
        z = depths[name][np.isfinite(depths[name])]
        inside = ((z >= v.depth_min * s) & (z <= v.depth_max * s)).mean()
        assert v.range_source == "sparse" and inside > 0.8, (name, inside)


def test_names_with_spaces_are_matched(tmp_path):
    """COLMAP's pair-list file splits on whitespace: such names go through pycolmap's own pairing."""
    example = Path(__file__).resolve().parents[3] / "examples" / "toy_orbit" / "images"
    photos = tmp_path / "photos"
    photos.mkdir()
    for src in sorted(example.glob("*.jpg"))[:8]:
        (photos / f"my photo {src.name}").write_bytes(src.read_bytes())
    ws = Workspace(tmp_path / "out")
    cfg = from_dict(sfm.SfmConfig, {"max_image_size": 480, "feature_max_image_size": 480, "max_num_features": 2048})
    summary = run_stage("sfm", ws, cfg, photos=photos)
    assert summary["num_registered"] >= 6
    assert all(name.startswith("my photo ") for name in read_sparse_model(ws.sparse_dir).cameras)


def test_vocabulary_sample_grows_with_the_photos_up_to_its_cap():
    cfg = sfm.SfmConfig()
    assert pairing.train_descriptors(cfg, 49) == 49 * cfg.retrieval_train_per_image
    assert pairing.train_descriptors(cfg, 300) == cfg.retrieval_train_descriptors
    with pytest.raises(ConfigError, match="retrieval_train_per_image"):
        from_dict(sfm.SfmConfig, {"retrieval_train_per_image": 0})
