"""The package as users and packagers install it: a wheel, installed without -e into a fresh virtual
environment, run from outside the clone (presets and weights must come from inside the package)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "toy_orbit" / "images"


def _run(cmd: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A wheel built from a copy of the sources, installed (not editable) into a new venv that reuses
    this environment's dependencies through a .pth file; returns the venv's bin folder."""
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    shutil.copytree(REPO / "mvs_pipeline", src / "mvs_pipeline",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    # this environment's setuptools when it has one (no download); else pip's isolated build fetches it
    isolation = ["--no-build-isolation"] if _has_module("setuptools") else []
    build = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", *isolation, "-w", str(root / "dist"), str(src)],
                 cwd=root)
    assert build.returncode == 0, build.stdout[-2000:] + build.stderr[-2000:]
    wheels = list((root / "dist").glob("mvs_pipeline-*.whl"))
    assert len(wheels) == 1, wheels
    members = zipfile.ZipFile(wheels[0]).namelist()
    for needed in ("mvs_pipeline/presets/default.yaml", "mvs_pipeline/presets/fast.yaml",
                   "mvs_pipeline/presets/high.yaml", "mvs_pipeline/report/viewer.js"):
        assert needed in members, f"{needed} is not in the wheel"
    assert any(m.startswith("mvs_pipeline/weights/") and m.endswith(".pt") for m in members)

    env_dir = root / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    query = "import sysconfig; print(sysconfig.get_paths()['purelib'])"
    site = Path(_run([str(env_dir / "bin" / "python"), "-c", query], cwd=root).stdout.strip())
    # the dependencies of this environment, after the new venv's own site-packages on sys.path
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    install = _run([sys.executable, "-m", "pip", "--python", str(env_dir / "bin" / "python"), "install",
                    "--no-deps", "--no-index", str(wheels[0])], cwd=root)
    assert install.returncode == 0, install.stdout[-2000:] + install.stderr[-2000:]
    return env_dir / "bin"


def _has_module(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is not None


def _photos(tmp_path: Path) -> Path:
    photos = tmp_path / "photos"
    photos.mkdir()
    for name in sorted(os.listdir(EXAMPLE))[:3]:
        shutil.copy2(EXAMPLE / name, photos / name)
    return photos


def test_installed_package_is_not_the_clone(installed, tmp_path):
    out = _run([str(installed / "python"), "-c", "import mvs_pipeline, sys; print(mvs_pipeline.__file__)"],
               cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    location = Path(out.stdout.strip()).resolve()
    assert REPO not in location.parents, f"the test venv imports the clone: {location}"
    assert installed.parent in location.parents


@pytest.mark.parametrize("preset", [None, "fast"])
def test_wheel_runs_sfm_with_shipped_presets(installed, tmp_path, preset):
    photos = _photos(tmp_path)
    out = tmp_path / "out"
    cmd = [str(installed / "mvs-recon"), str(photos), str(out), "--until", "sfm"]
    if preset:
        cmd += ["--config", preset]
    res = _run(cmd, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    assert (out / "sfm" / "summary.json").is_file()
    assert (out / "sfm" / "sparse" / "cameras.bin").is_file()
    recorded = (out / "sfm" / "config.yaml").read_text()
    expected = 800 if preset == "fast" else 1600  # the presets' sfm.max_image_size
    assert f"max_image_size: {expected}" in recorded


def test_wheel_lists_presets_and_shows_config(installed, tmp_path):
    res = _run([str(installed / "mvs-recon"), "config", "--config", "fast", "--set", "fuse.min_views=2"], cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "min_views: 2" in res.stdout and "# --set" in res.stdout
    assert "# preset fast" in res.stdout
    bad = _run([str(installed / "mvs-recon"), "config", "--config", "nosuch"], cwd=tmp_path)
    assert bad.returncode != 0
    assert "presets: default, fast, high" in bad.stderr
