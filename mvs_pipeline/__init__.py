"""mvs_pipeline: photos to point cloud and mesh with MVSTER (ECCV 2022), built to run on a CPU."""

__version__ = "0.1.0"

from .errors import ConfigError, InputError, MVSError, StageError  # noqa: E402
from .workspace import Workspace  # noqa: E402

__all__ = ["ConfigError", "InputError", "MVSError", "StageError", "Workspace", "__version__"]
