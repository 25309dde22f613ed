"""Shared fixtures: the ../shared datasets (tests skip with a reason when absent)."""

from __future__ import annotations

from pathlib import Path

# numpy and cv2 before pycolmap: importing pycolmap first in a fresh process makes a later
# cv2.imencode('.png') abort with 'free(): invalid pointer' (seen with pycolmap 4.2.1).
import cv2  # noqa: F401
import numpy  # noqa: F401
import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
DATASETS = SHARED / "datasets"


@pytest.fixture
def dataset():
    """Return a function giving the path of a shared dataset, or skipping the test if it is absent."""

    def get(name: str) -> Path:
        path = DATASETS / name
        if not path.is_dir():
            pytest.skip(f"shared dataset {name} not found at {path} (tests read ../shared/datasets)")
        return path

    return get
