"""The sfm stage: photos, video frames or known cameras -> ``OUT/images`` and the sparse model
``OUT/sfm/sparse`` (:mod:`.stage`), with what only it uses: photo and camera input (:mod:`.inputs`),
video frames (:mod:`.video`), pair selection (:mod:`.pairing`) and undistortion (:mod:`.undistort`)."""

from .config import SfmConfig
from .stage import STAGE, run

__all__ = ["STAGE", "SfmConfig", "run"]
