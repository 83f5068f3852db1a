"""Options of every stage, presets from ``pipelines/*.toml`` and ``--set section.key=value`` overrides."""

from __future__ import annotations

import dataclasses
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from recon import ReconError

# The repository's pipelines/ (editable install), or $RECON_PRESETS (the Docker image sets it).
PRESET_DIR = Path(os.environ.get("RECON_PRESETS") or Path(__file__).resolve().parent.parent / "pipelines")


@dataclass
class IngestOptions:
    """How a folder of photographs becomes images and cameras.

    ``camera_params`` (comma-separated, COLMAP's parameter order for ``camera_model``) fixes the
    intrinsics of every camera and marks them as trusted; otherwise the focal length prior comes
    from EXIF, or is ``default_focal_factor * max(width, height)`` pixels as in COLMAP.
    """

    camera_model: str = "SIMPLE_RADIAL"
    camera_params: str = ""
    single_camera: bool = False
    default_focal_factor: float = 1.2
    max_image_pixels: int = 178_956_970  # larger images are refused as decompression bombs


@dataclass
class FeatureOptions:
    """SIFT (OpenCV) with RootSIFT; ``peak_threshold`` in COLMAP/VLFeat units (DoG on [0, 1] images)."""

    max_num_features: int = 8192
    max_image_size: int = 3200  # processing size in pixels (longest side); keypoints stored at full size
    peak_threshold: float = 0.003  # COLMAP uses 0.02 / 3; lower keeps enough features on dark, low-contrast images
    edge_threshold: float = 10.0
    upright: bool = False
    root_sift: bool = True


@dataclass
class PairOptions:
    """Which image pairs are matched: ``auto`` = exhaustive up to ``exhaustive_limit`` images, else retrieval."""

    method: str = "auto"  # auto | exhaustive | sequential | retrieval | pairs-file
    exhaustive_limit: int = 120
    sequential_overlap: int = 10
    loop_closure: bool = True  # sequential: add retrieval neighbours too
    retrieval_k: int = 25
    vocab_size: int = 64
    pairs_file: str = ""


@dataclass
class MatchOptions:
    """Mutual nearest neighbours with Lowe's ratio test on L2-normalised (Root)SIFT descriptors."""

    ratio: float = 0.8
    max_distance: float = 0.7
    cross_check: bool = True
    matcher: str = "auto"  # auto | brute | flann
    flann_min_features: int = 20000  # auto: FLANN when both images have more descriptors than this
    coarse_features: int = 1024  # images with twice as many: first match these largest-scale ones (0: never)
    coarse_min_inliers: int = 30  # ... whose fundamental matrix needs this many inliers to guide the rest
    guided_max_error: float = 4.0  # Sampson distance (px) from the epipolar line of a guided match
    guided_epipole_margin: float = 0.5  # no guiding when an epipole is within the image grown by this


@dataclass
class GeometryOptions:
    """Robust two-view geometry with OpenCV USAC; thresholds in pixels of the full-size image."""

    method: str = "magsac"  # magsac | lo-ransac
    max_error: float = 4.0
    confidence: float = 0.9999
    max_iters: int = 10000
    min_num_inliers: int = 15
    min_inlier_ratio: float = 0.25
    min_e_f_inlier_ratio: float = 0.95
    max_h_inlier_ratio: float = 0.8
    panoramic_max_angle_deg: float = 1.0  # planar pairs whose baseline/depth is below this angle: pure rotation
    guided_matching: bool = True  # re-match weakly verified pairs along their epipolar lines
    guided_below: int = 200  # ... those with fewer inliers than this
    guided_epipole_margin: float = 0.5  # ... but not when an epipole is within the image grown by this (forward motion)
    self_calibrate: bool = True  # estimate an untrusted focal from the fundamental matrices
    self_calibration_sharpness: float = 3.0  # cost at focal ×/÷ 1.5 over the minimum needed to accept


@dataclass
class SfmOptions:
    """Incremental SfM with our bundle adjustment; thresholds in pixels and degrees."""

    max_reproj_error: float = 4.0
    min_tri_angle_deg: float = 1.5
    init_min_inliers: int = 50
    init_min_tri_angle_deg: float = 4.0
    init_max_candidates: int = 30
    abs_pose_max_error: float = 12.0  # PnP RANSAC threshold (pixels), as COLMAP's
    abs_pose_min_inliers: int = 30
    abs_pose_min_inlier_ratio: float = 0.25
    max_register_trials: int = 5  # next-best candidates tried per step
    max_tries_per_image: int = 2
    local_ba_images: int = 6
    global_ba_growth: float = 1.2  # global BA when the model grew by this factor
    ba_loss_scale: float = 0.3  # Cauchy scale (px): 1 px let inexact matches bias temple rotations by 0.2°
    ba_max_iterations: int = 50  # global bundle adjustment
    ba_function_tolerance: float = 1e-4  # global BAs while the model grows stop at this relative decrease
    final_ba_function_tolerance: float = 1e-6  # ... and the final one at this
    local_ba_max_iterations: int = 10
    refine_focal: bool = True
    refine_extra: bool = True  # distortion parameters
    refine_principal_point: bool = True  # in the final bundle adjustment only ...
    max_principal_point_shift: float = 0.05  # ... and kept only if it moved less than this × the image size
    fix_intrinsics: bool = False
    min_model_size: int = 3
    max_models: int = 10
    max_cluster_size: int = 300  # more images than this: overlapping clusters, in parallel, merged (0: never)
    cluster_overlap: int = 10    # images each cluster shares with its neighbours


@dataclass
class DenseOptions:
    """Depth maps: multi-view plane sweep (recon.mvs.planesweep) or rectified-pair SGBM (recon.mvs.sgbm)."""

    method: str = "planesweep"   # planesweep | sgbm
    max_image_size: int = 1600   # undistorted images: longest side in pixels
    num_sources: int = 4         # source views per reference (sgbm: one rectified pair each)
    window: int = 7              # planesweep: NCC window (px)
    pixels_per_depth: float = 1.0
    max_depths: int = 192
    min_ncc: float = 0.4
    slanted_planes: bool = True  # planesweep: also sweep planes parallel to a view's dominant slanted plane
    block_size: int = 5          # sgbm: matching window (px)
    all_models: bool = True      # densify every SfM model of 3+ images, not only sparse/0


@dataclass
class FusionOptions:
    """Geometric consistency and fusion (recon.mvs.fusion)."""

    min_consistent: int = 2
    max_depth_error: float = 0.01
    max_reproj_error: float = 1.0
    voxel_size: float = 0.0      # model units; 0 keeps every fused point
    confident: float = 0.8       # planesweep pixels with this NCC, framed by one other view only, need it only (0: off)
    min_merge_overlap: float = 0.2  # another model's cloud joins model 0's when this share of it overlaps
                                    # (and a quarter of that share of model 0 overlaps it)


@dataclass
class MeshOptions:
    """Meshing of the fused cloud (recon.mesh)."""

    method: str = "poisson"      # poisson | tsdf
    poisson_depth: int = 9
    trim_distance: float = 2.0   # poisson: drop vertices farther than this many octree cells from the cloud
    trim_quantile: float = 0.0   # poisson: also drop vertices of the lowest density quantile
    tsdf_voxel: float = 0.0      # tsdf: voxel size in model units (0: 1/256 of the cloud's extent)


@dataclass
class RunOptions:
    """Everything a run needs; one section per stage, as in the preset files."""

    workers: int = 0  # 0 = all cores
    executor: str = "local"  # local | dask
    scheduler: str = ""  # dask: tcp://HOST:PORT of a running scheduler; empty starts a LocalCluster
    check_colmap: bool = False
    ingest: IngestOptions = field(default_factory=IngestOptions)
    features: FeatureOptions = field(default_factory=FeatureOptions)
    pairs: PairOptions = field(default_factory=PairOptions)
    matches: MatchOptions = field(default_factory=MatchOptions)
    geometry: GeometryOptions = field(default_factory=GeometryOptions)
    sfm: SfmOptions = field(default_factory=SfmOptions)
    dense: DenseOptions = field(default_factory=DenseOptions)
    fusion: FusionOptions = field(default_factory=FusionOptions)
    mesh: MeshOptions = field(default_factory=MeshOptions)

    def section(self, name: str):
        return getattr(self, name)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def available_presets() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def _coerce(value: str | object, current: object, key: str):
    """Turn a command-line string into the type of the option it overrides."""
    if not isinstance(value, str) or isinstance(current, str):
        if isinstance(current, bool) and not isinstance(value, bool):
            raise ReconError(f"option {key}: expected true or false, got {value!r}")
        if isinstance(current, (int, float)) and not isinstance(current, bool) and isinstance(value, bool):
            raise ReconError(f"option {key}: expected a number, got {value!r}")
        if isinstance(current, float) and isinstance(value, int):
            return float(value)
        if isinstance(current, int) and not isinstance(current, bool) and isinstance(value, float):
            raise ReconError(f"option {key}: expected an integer, got {value!r}")
        return value
    if isinstance(current, bool):
        low = value.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ReconError(f"option {key}: expected true or false, got {value!r}")
    try:
        return type(current)(value)
    except ValueError:
        raise ReconError(f"option {key}: expected {type(current).__name__}, got {value!r}") from None


def set_option(options: RunOptions, key: str, value) -> None:
    """Set ``section.name`` (or a top-level name) to ``value``, checking that the option exists."""
    parts = key.split(".")
    target = options
    for part in parts[:-1]:
        if not dataclasses.is_dataclass(getattr(target, part, None)):
            raise ReconError(f"unknown option section {part!r} in {key!r}")
        target = getattr(target, part)
    name = parts[-1]
    names = {f.name for f in dataclasses.fields(target)}
    if name not in names or dataclasses.is_dataclass(getattr(target, name)):
        raise ReconError(f"unknown option {key!r}; known: {', '.join(sorted(names))}")
    setattr(target, name, _coerce(value, getattr(target, name), key))


def _apply_table(options: RunOptions, table: dict, prefix: str = "") -> None:
    for key, value in table.items():
        if isinstance(value, dict):
            _apply_table(options, value, f"{prefix}{key}.")
        else:
            set_option(options, prefix + key, value)


def load_options(preset: str = "default", overrides: list[str] | None = None) -> RunOptions:
    """Options of a preset (a name in ``pipelines/`` or a path to a TOML file) plus ``key=value`` overrides."""
    path = Path(preset) if preset.endswith(".toml") else PRESET_DIR / f"{preset}.toml"
    if not path.is_file():
        raise ReconError(f"preset {preset!r} not found (known: {', '.join(available_presets())})")
    try:
        table = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ReconError(f"{path}: not valid TOML: {exc}") from None
    options = RunOptions()
    try:
        _apply_table(options, table)
    except ReconError as exc:
        raise ReconError(f"{path}: {exc}") from None
    for item in overrides or []:
        if "=" not in item:
            raise ReconError(f"--set {item!r}: expected key=value")
        key, value = item.split("=", 1)
        set_option(options, key.strip(), value.strip())
    return options
