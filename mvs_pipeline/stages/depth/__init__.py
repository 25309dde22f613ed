"""The depth stage: images + views -> ``OUT/depth/*.npy`` (:mod:`.stage`), with the depth-method protocol
(:mod:`.method`), its two methods' adapters (:mod:`.mvster`, :mod:`.planesweep`) and the Ray executor
(:mod:`.ray`)."""

from .config import DepthConfig
from .stage import STAGE, run

__all__ = ["STAGE", "DepthConfig", "run"]
