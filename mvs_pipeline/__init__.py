"""mvs_pipeline: photos to point cloud and mesh with MVSTER (ECCV 2022), built to run on a CPU."""

__version__ = "0.1.0"

# cv2 before anything imports pycolmap: with pycolmap 4.2.1 loaded first, any later zlib compression
# (PNG writes in cv2/PIL, zlib.compress) aborts the process with "free(): invalid pointer".
import cv2  # noqa: E402, F401

from .errors import ConfigError, InputError, MVSError, StageError  # noqa: E402
from .workspace import Workspace  # noqa: E402

__all__ = ["ConfigError", "InputError", "MVSError", "StageError", "Workspace", "__version__"]
