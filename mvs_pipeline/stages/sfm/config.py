"""The sfm stage's options (:class:`SfmConfig`) and the limits every sfm module shares."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

from ...config import Bounds, check_bounds

MIN_REGISTERED = 3
"""Fewest registered images the stage accepts (and the mappers' smallest model)."""
VIDEO_KEYS = ("max_frames", "frame_motion", "blur_ratio", "blur_window")
"""Options that only apply to video input (recorded for it only)."""


@dataclass
class SfmConfig:
    max_image_size: int = 1600
    """Working resolution: longest image side of OUT/images (photos larger than this are downscaled
    before SfM). -1 keeps the full resolution."""
    feature_max_image_size: int = 1600
    """Longest side SIFT sees; larger images are downscaled for feature extraction only."""
    max_num_features: int = 8192
    """Most SIFT features per image."""
    matcher: Literal["auto", "exhaustive", "sequential", "retrieval"] = "auto"
    """Pairs to match: every pair (small sets), neighbours in file-name order (video-like ordered
    captures), or each photo's most similar photos by visual-word retrieval (big unordered sets; pairs
    grow linearly with the photo count). auto: video frames sequential; photos exhaustive up to
    exhaustive_max_images, else retrieval."""
    exhaustive_max_images: int = 30
    """Image count up to which matcher=auto matches every pair: n(n-1)/2 pairs stay below what retrieval
    matches (about n (retrieval_neighbors + retrieval_expansion)) plus its vocabulary and queries."""
    retrieval_neighbors: int = 12
    """Retrieval: most similar images each photo is matched with."""
    retrieval_expansion: int = 4
    """Retrieval: after the retrieved pairs are verified, each photo is also matched with up to this many
    neighbours of its verified neighbours (0: off)."""
    retrieval_bridge: int = 3
    """Retrieval: when the verified pairs still form separate groups (a walk past two different
    buildings, two sets of photos that only a few views link), each photo outside the largest group is
    queried again 4x deeper and matched with up to this many of its best images in other groups, and
    the 2x this many least-linked photos of each group (a split chain's ends) with those of the other
    groups, a few rounds while that joins groups (0: off)."""
    retrieval_sequence_overlap: int = 3
    """Retrieval: when file names are numbered and the retrieved neighbours agree with that order, each
    photo is also matched with this many next ones in name order (0: off)."""
    retrieval_words: int = 2048
    """Retrieval: visual words of the vocabulary built from the photos' own SIFT descriptors (fewer when
    the sample is small: at least 40 descriptors per word)."""
    retrieval_train_descriptors: int = 50_000
    """Retrieval: most SIFT descriptors sampled (evenly over the photos) to build the vocabulary."""
    retrieval_train_per_image: int = 500
    """Retrieval: descriptors sampled per photo, up to retrieval_train_descriptors. The k-means time
    grows with the square of the sample (the words grow with it) and fewer photos need fewer words to
    tell apart: DTU's 49 photos, 24,500 descriptors, 1.1 s against 3.7 s, the same pairs found."""
    retrieval_max_features: int = 1024
    """Retrieval: largest-scale features per image indexed and queried (-1: all). 1,024 of 3,885 found
    as many verified pairs as 4,096 on 300 rendered street photos in 9 s against 43 s (DTU: 1.2 s
    against 4.1 s)."""
    mapper: Literal["incremental", "global"] = "incremental"
    """Pose estimation: incremental (COLMAP: register images one by one, bundle adjustment as it grows)
    or global (GLOMAP: rotation averaging, global positioning, one bundle adjustment)."""
    mapping_time_per_image: float = 20.0
    """Incremental mapper: the whole mapping stops after 60 s plus this many seconds per photo (the
    largest model found by then is kept, with a warning). Measured mapping took 0.3 s per photo on DTU's
    49 and 1.8 s per photo on 300 rendered photos, so only a mapper that keeps retrying reaches it."""
    mapping_retry_time: float = 1.0
    """Incremental mapper, once its first model is kept and photos are left outside it: its further
    attempts (new models from the photos outside, COLMAP's relaxed initialisations) stop when they have
    run this many times as long as the first model took, or 2 s per photo left out when that is longer
    (0: no further attempt). Bounds a split set of photos to about 2x the time of its larger group."""
    mapping_retry_attempts: int = -1
    """Incremental mapper: most initial pairs tried after the first model is kept (each may build a model
    and discard it); -1: one per 3 photos left outside the first model (a model needs 3), at least 3."""
    prune_global_ba: Literal["auto", "always", "never"] = "auto"
    """Incremental mapper: each global bundle adjustment refines the cameras with only the 3D points
    needed to cover every image well, not all of them (COLMAP's
    ``mapper.ba_global_ignore_redundant_points3D``). Measured on 300 rendered photos: mapping 307 s
    against 540 s, camera centres 0.21 % against 0.17 % of their spread; on DTU's 49 photos 11 s
    against 13 s, 0.33 % against 0.31 %. auto: from prune_min_images photos, where the global
    adjustments are most of the SfM time."""
    prune_min_images: int = 100
    """prune_global_ba=auto: the photo count from which global bundle adjustments are pruned."""
    guided_matching: Literal["auto", "always", "never"] = "auto"
    """Re-match each verified pair guided by its epipolar geometry: more matches on weakly textured or
    wide-baseline photos (needed to register all of Middlebury's templeSparseRing) but ~10x slower per
    pair at 8000 features. auto: decided per group of similar photos (mutual retrieval neighbours and
    verified pairs link photos into groups, :mod:`~mvs_pipeline.stages.sfm.guided`): on for the pairs of a
    group whose photos have at most guided_max_features features on average. A single scene is one group
    (the folder's mean decides); two scenes mixed in one folder each decide for themselves."""
    guided_max_features: int = 3000
    """guided_matching=auto: the mean feature count per image of a group of similar photos up to which its
    pairs are matched guided."""
    verify_max_trials: int = 2000
    """Geometric verification: most RANSAC trials per pair (COLMAP's default: 10,000). A pair that fails
    verification runs to the cap, one that passes stops long before it. On DTU's 49 photos (800 px) a
    failing pair took 349 ms at 10,000 trials and 128 ms at 2,000, a verified one 23 ms at both, and the
    same pairs of a sample of 50 were verified (verified pairs: median 89 inliers of 120 putative
    matches; 2,000 trials find an inlier ratio of 0.4 with 96 % probability)."""
    sequential_overlap: int = 10
    """Sequential matcher: match each image with this many following ones (in name order)."""
    camera_model: Literal["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"] = "SIMPLE_RADIAL"
    """COLMAP camera model estimated during SfM (images are undistorted to PINHOLE afterwards)."""
    intrinsics: Literal["auto", "shared", "per_image"] = "auto"
    """shared: one camera for all photos (same camera and zoom); per_image: own intrinsics per photo;
    auto: shared when all photos have the same size, else per_image."""
    num_threads: int = -1
    """Threads for pycolmap (-1: all cores)."""
    seed: int = 0
    """Random seed of the mapper (same photos + seed -> same model)."""
    extraction: dict[str, Any] = field(default_factory=dict)
    """Extra pycolmap FeatureExtractionOptions, e.g. {"sift.peak_threshold": 0.004}."""
    matching: dict[str, Any] = field(default_factory=dict)
    """Extra pycolmap FeatureMatchingOptions, e.g. {"sift.max_ratio": 0.85}."""
    verification: dict[str, Any] = field(default_factory=dict)
    """Extra pycolmap TwoViewGeometryOptions of the verification, e.g. {"ransac.max_error": 2.0}."""
    mapping: dict[str, Any] = field(default_factory=dict)
    """Extra pycolmap options of the mapper: IncrementalPipelineOptions, e.g. {"mapper.init_min_tri_angle": 8},
    or with mapper=global GlobalPipelineOptions, e.g. {"mapper.ba_num_iterations": 5}."""
    mask_dir: str | None = None
    """Folder of object masks, one per photo (``--masks``): COLMAP's ``<photo name>.png`` or the photo's stem
    with any image extension; non-zero (white) = keep, an RGBA cut-out keeps its opaque pixels. Any size of
    the photo's aspect (resized); turned with the photo's EXIF orientation when it has the stored pixels'
    shape. Used by every stage: features, depth (where the dilated mask is), fusion, mesh and texture."""
    masks_optional: bool = False
    """With mask_dir: a photo without a mask is kept whole instead of stopping the run (``--masks-optional``)."""
    recursive: bool = False
    """Also search the subfolders of PHOTOS; image names keep the subfolder (``a/b.jpg``), as COLMAP's."""
    frame: Literal["auto", "sfm"] = "auto"
    """Frame of every output: auto turns the model so that z points up (from the cameras held level and,
    with GPS, the fixes) and scales it to metres from scale_distance or the photos' EXIF GPS when one
    of them can (OUT/sfm/frame.json says which, and how well); sfm keeps the mapper's arbitrary frame."""
    gps: bool = True
    """frame=auto: scale and orient by the photos' EXIF GPS when at least 3 registered photos carry a fix
    and a robust fit of the camera centres to them (outliers rejected) pins the scale within
    gps_max_scale_error; otherwise a warning and no scale."""
    gps_max_scale_error: float = 0.05
    """frame=auto: the largest estimated relative error of a GPS scale that is used (fixes 2-5 m off
    over a few metres of walking give no usable scale)."""
    scale_distance: list[Any] | None = None
    """frame=auto: [IMG_A, IMG_B, METRES], the distance between two photos' camera positions (e.g.
    measured with a tape); sets the scale, before GPS. ``--scale-distance IMG_A IMG_B METRES``."""
    max_frames: int = 120
    """Video input: most frames kept for SfM (the spacing between kept frames grows to fit)."""
    frame_motion: float = 0.05
    """Video input: image motion between kept frames, as a fraction of the frame diagonal (median
    optical-flow displacement of tracked corners): frames are spaced by how far the view moved, not by
    time, so a pause adds no frames and a fast pan is not undersampled."""
    blur_ratio: float = 0.6
    """Video input: a frame is rejected as blurred when its sharpness (variance of the Laplacian) is
    below this fraction of the median sharpness of the frames around it (``blur_window``)."""
    blur_window: int = 15
    """Video input: frames on each side of a frame that its sharpness is compared with."""

    BOUNDS: ClassVar[dict[str, Bounds]] = {
        "max_image_size": Bounds(64, 16384, also=(-1,)), "feature_max_image_size": Bounds(64, 16384),
        "max_num_features": Bounds(100, 10_000_000), "exhaustive_max_images": Bounds(2),
        "guided_max_features": Bounds(0), "verify_max_trials": Bounds(10, 1_000_000),
        "prune_min_images": Bounds(2), "sequential_overlap": Bounds(1),
        "retrieval_neighbors": Bounds(1, 1000), "retrieval_expansion": Bounds(0, 1000),
        "retrieval_bridge": Bounds(0, 1000), "mapping_time_per_image": Bounds(0, lo_open=True),
        "mapping_retry_time": Bounds(0), "mapping_retry_attempts": Bounds(0, also=(-1,)),
        "retrieval_sequence_overlap": Bounds(0, 1000), "retrieval_words": Bounds(16, 1 << 20),
        "retrieval_train_descriptors": Bounds(1000, 100_000_000),
        "retrieval_train_per_image": Bounds(1, 1_000_000), "retrieval_max_features": Bounds(16, also=(-1,)),
        "num_threads": Bounds(1, 1024, also=(-1,)),
        "seed": Bounds(0), "max_frames": Bounds(3, 100_000), "frame_motion": Bounds(0, 1, lo_open=True),
        "blur_ratio": Bounds(0, 1, hi_open=True), "blur_window": Bounds(1, 1000),
        "gps_max_scale_error": Bounds(0, 1, lo_open=True),
    }

    def __post_init__(self) -> None:
        check_bounds(self)
        d = self.scale_distance
        if d is not None and (len(d) != 3 or not all(isinstance(v, str) and v for v in d[:2])
                              or isinstance(d[2], bool) or not isinstance(d[2], (int, float)) or not d[2] > 0
                              or d[0] == d[1]):
            raise ValueError(f"scale_distance must be [IMG_A, IMG_B, METRES] with two different photo names and "
                             f"a distance > 0, got {d}")
