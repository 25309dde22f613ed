"""The report renders in a real browser: headless Chromium (Debian's ``chromium`` package, see
scripts/install_test_deps.sh) loads every image, and a screenshot shows them."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_report import write_fake_workspace

from mvs_pipeline.report import build_report

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser") if shutil.which(n)), None)
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="chromium not installed: run scripts/install_test_deps.sh (apt-get install chromium)")


def _chromium(tmp: Path, page: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
           f"--user-data-dir={tmp / 'chromium-profile'}", *args, page.resolve().as_uri()]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=90)


def _image_counts(tmp: Path, page: Path) -> tuple[int, int]:
    """(loaded, broken) images as counted by the page's own load check in the live DOM."""
    dom = _chromium(tmp, page, "--dump-dom").stdout
    body = re.search(r"<body[^>]*>", dom)
    assert body, f"no <body> in chromium's DOM dump: {dom[:300]!r}"
    loaded = re.search(r'data-images-loaded="(\d+)"', body.group(0))
    broken = re.search(r'data-images-broken="(\d+)"', body.group(0))
    assert loaded and broken, f"the page's image check did not run: {body.group(0)}"
    return int(loaded.group(1)), int(broken.group(1))


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    ws = write_fake_workspace(tmp_path_factory.mktemp("run"), width=160, height=120)
    return ws, build_report(ws)


def test_every_image_loads_in_chromium(report, tmp_path):
    ws, page = report
    n_img = len(re.findall(r"<img ", page.read_text(encoding="utf-8")))
    assert n_img >= 20
    assert _image_counts(tmp_path, page) == (n_img, 0)


def test_missing_image_is_detected(report, tmp_path):
    """The check above can fail: remove one file and the browser reports it broken."""
    ws, page = report
    copy = tmp_path / "copy"
    shutil.copytree(ws.root, copy)
    (copy / "report" / "sfm_top.png").unlink()
    n_img = len(re.findall(r"<img ", page.read_text(encoding="utf-8")))
    assert _image_counts(tmp_path, copy / "report.html") == (n_img - 1, 1)
    assert "image not found" in _chromium(tmp_path, copy / "report.html", "--dump-dom").stdout


def _screenshot(tmp: Path, page: Path, name: str) -> np.ndarray:
    shot = tmp / f"{name}.png"
    res = _chromium(tmp, page, f"--screenshot={shot}", "--window-size=1280,2200")
    assert shot.is_file(), res.stderr[-2000:]
    img = cv2.imread(str(shot))
    assert img.shape[:2] == (2200, 1280)
    return img


def _colours(img: np.ndarray) -> int:
    packed = img.reshape(-1, 3).astype(np.int32) @ np.array([1 << 16, 1 << 8, 1], np.int32)
    return len(np.unique(packed))


def test_screenshot_shows_the_images(report, tmp_path):
    """Photos, plots and colour maps bring thousands of colours that text and tables do not:
    compare with the same page whose image files were removed."""
    ws, page = report
    img = _screenshot(tmp_path, page, "with_images")
    bare = tmp_path / "bare"
    shutil.copytree(ws.root, bare, ignore=shutil.ignore_patterns("*.png", "*.jpg"))
    img_bare = _screenshot(tmp_path, bare / "report.html", "without_images")
    assert img.std() > 20
    assert _colours(img) > 3 * _colours(img_bare), (_colours(img), _colours(img_bare))
    assert _colours(img) > 5000
