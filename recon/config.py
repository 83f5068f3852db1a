"""Options of every stage, presets (``recon/pipelines/*.toml``, package data) and ``--set section.key=value``
overrides.

Every option is a dataclass field declared with ``option(default, help, ...)``: its type is the
default's, and ``choices``, ``min`` (inclusive), ``above`` (exclusive) and ``max`` bound it. ``validate``
checks every field and the rules between fields, as COLMAP's ``Options::Check()``, before any work: a
bad value is an ``OptionError`` (exit 2) naming the option.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import importlib.util
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from recon import OptionError, ReconError

# The presets shipped in the package (any install: editable, wheel, Docker), or $RECON_PRESETS.
PRESET_DIR = Path(os.environ.get("RECON_PRESETS") or str(importlib.resources.files("recon") / "pipelines"))


def option(default, help: str, *, choices: tuple | None = None, min: float | None = None,
           above: float | None = None, max: float | None = None):
    """A dataclass field with its help text and the bounds ``validate`` checks."""
    return field(default=default, metadata={"help": help, "choices": choices, "min": min, "above": above, "max": max})


@dataclass
class IngestOptions:
    """How a folder of photographs becomes images and cameras.

    ``camera_params`` (comma-separated, COLMAP's parameter order for ``camera_model``) fixes the
    intrinsics of every camera and marks them as trusted; otherwise the focal length prior comes
    from EXIF, or is ``default_focal_factor * max(width, height)`` pixels as in COLMAP.
    """

    camera_model: str = option("SIMPLE_RADIAL", "COLMAP camera model of every camera",
                               choices=("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"))
    camera_params: str = option("", "known intrinsics in COLMAP's order for the model (trusted); empty: from EXIF")
    single_camera: bool = option(False, "one camera for all images")
    default_focal_factor: float = option(1.2, "focal prior without EXIF: this × the longest side (px)", above=0)
    max_image_pixels: int = option(178_956_970, "larger images are refused as decompression bombs", above=0)
    keep_duplicates: bool = option(False, "use exact duplicate files (same content) more than once")


@dataclass
class FeatureOptions:
    """SIFT (OpenCV) with RootSIFT; ``peak_threshold`` in COLMAP/VLFeat units (DoG on [0, 1] images)."""

    max_num_features: int = option(8192, "most keypoint locations per image", above=0)
    max_image_size: int = option(3200, "processing size, longest side (px); keypoints stored at full size", above=0)
    # COLMAP uses 0.02 / 3; lower keeps enough features on dark, low-contrast images
    peak_threshold: float = option(0.003, "DoG peak threshold (COLMAP units)", above=0)
    edge_threshold: float = option(10.0, "DoG edge threshold", above=0)
    upright: bool = option(False, "no orientation (all keypoints at angle 0)")
    root_sift: bool = option(True, "RootSIFT descriptors (as COLMAP)")


@dataclass
class PairOptions:
    """Which image pairs are matched: ``auto`` = exhaustive up to ``exhaustive_limit`` images, else retrieval."""

    method: str = option("auto", "pair selection",
                         choices=("auto", "exhaustive", "sequential", "retrieval", "pairs-file"))
    exhaustive_limit: int = option(120, "auto: exhaustive up to this many images", min=2)
    sequential_overlap: int = option(10, "sequential: neighbours on each side", min=1)
    loop_closure: bool = option(True, "sequential: add retrieval neighbours too")
    retrieval_k: int = option(25, "retrieval: nearest images per image", min=1)
    retrieval_cross_k: int = option(5, "retrieval: where the nearest images split the set into parts, "
                                       "each image's most similar images in the other parts", min=0)
    vocab_size: int = option(64, "retrieval: VLAD vocabulary size", min=2)
    pairs_file: str = option("", "pairs-file: the file of pairs (one 'name1 name2' per line)")


@dataclass
class MatchOptions:
    """Mutual nearest neighbours with Lowe's ratio test on L2-normalised (Root)SIFT descriptors."""

    ratio: float = option(0.8, "Lowe's ratio of the best to the second-best angle", above=0, max=1)
    max_distance: float = option(0.7, "largest angle between matched descriptors (radians)", above=0)
    cross_check: bool = option(True, "keep mutual best matches only")
    matcher: str = option("auto", "brute force, FLANN, or FLANN above flann_min_features",
                          choices=("auto", "brute", "flann"))
    flann_min_features: int = option(20000, "auto: FLANN when both images have more descriptors than this", min=0)
    coarse_features: int = option(1024, "images with twice as many: match these largest-scale ones first (0: never)",
                                  min=0)
    coarse_min_inliers: int = option(30, "... whose fundamental matrix needs this many inliers to guide the rest",
                                     min=8)
    guided_max_error: float = option(4.0, "Sampson distance (px) from the epipolar line of a guided match", above=0)
    guided_epipole_margin: float = option(0.5, "no guiding when an epipole is within the image grown by this", min=0)


@dataclass
class GeometryOptions:
    """Robust two-view geometry with OpenCV USAC; thresholds in pixels of the full-size image."""

    method: str = option("magsac", "robust estimator", choices=("magsac", "lo-ransac", "ransac"))
    max_error: float = option(4.0, "inlier threshold (px)", above=0)
    confidence: float = option(0.9999, "RANSAC confidence", above=0, max=1)
    max_iters: int = option(10000, "most RANSAC iterations", min=1)
    min_num_inliers: int = option(15, "fewest inliers of a verified pair", min=8)
    min_inlier_ratio: float = option(0.25, "smallest inlier share of a verified pair", min=0, max=1)
    min_e_f_inlier_ratio: float = option(0.95, "E's inliers over F's to call a pair calibrated", min=0, max=1)
    max_h_inlier_ratio: float = option(0.8, "H's inliers over F's above which a pair is planar", min=0, max=1)
    panoramic_max_angle_deg: float = option(1.0, "planar pairs whose baseline/depth is below this angle: pure "
                                            "rotation", min=0)
    guided_matching: bool = option(True, "re-match weakly verified pairs along their epipolar lines")
    guided_below: int = option(200, "... those with fewer inliers than this", min=0)
    guided_epipole_margin: float = option(0.5, "... but not when an epipole is within the image grown by this "
                                          "(forward motion)", min=0)
    self_calibrate: bool = option(True, "estimate an untrusted focal from the fundamental matrices")
    self_calibration_sharpness: float = option(3.0, "cost at focal ×/÷ 1.5 over the minimum needed to accept",
                                               above=0)


@dataclass
class SfmOptions:
    """Incremental (or global) SfM with our bundle adjustment; thresholds in pixels and degrees."""

    mapper: str = option("incremental", "incremental (next best view) or global (rotation averaging, then "
                                        "all positions at once; recon.sfm.global_mapper)",
                         choices=("incremental", "global"))
    global_min_pair_inliers: int = option(30, "global: fewest inliers of a pair in the view graph", min=5)
    global_max_rotation_error_deg: float = option(5.0, "global: pairs whose rotation disagrees more with the "
                                                       "averaged ones are dropped (degrees)", above=0)
    max_reproj_error: float = option(4.0, "largest reprojection error of an observation (px)", above=0)
    min_tri_angle_deg: float = option(1.5, "smallest triangulation angle of a point (degrees)", min=0, max=90)
    init_min_inliers: int = option(50, "fewest inliers of the initial pair", min=8)
    init_min_tri_angle_deg: float = option(4.0, "initial pair: median triangulation angle (degrees)", min=0, max=90)
    init_max_candidates: int = option(30, "initial pairs tried", min=1)
    abs_pose_max_error: float = option(12.0, "PnP RANSAC threshold (px), as COLMAP's", above=0)
    abs_pose_min_inliers: int = option(30, "fewest PnP inliers to register an image", min=4)
    abs_pose_min_inlier_ratio: float = option(0.25, "smallest PnP inlier share", min=0, max=1)
    max_register_trials: int = option(5, "next-best candidates tried per step", min=1)
    max_pair_contradiction: float = option(
        0.5, "a PnP pose is rejected, and the structure-less registration tried instead, where the "
        "inliers of its registered pairs that it contradicts exceed this × those it fits (0: off)", min=0)
    max_tries_per_image: int = option(2, "registration tries per image while the model does not grow", min=1)
    local_ba_images: int = option(6, "images in a local bundle adjustment", min=1)
    global_ba_growth: float = option(1.2, "global BA when the model grew by this factor", above=1)
    # Cauchy scale: 1 px let inexact matches bias temple rotations by 0.2°
    ba_loss_scale: float = option(0.3, "Cauchy loss scale of the final bundle adjustment, at least (px)", above=0)
    ba_loss_scale_sigmas: float = option(
        2.4, "... or this many times the residuals' robust σ, if larger (2.4: Cauchy's 95 % efficiency "
        "under Gaussian noise; 0: off)", min=0)
    growth_ba_loss_scale: float = option(3.0, "... and of the BAs while the model grows (px)", above=0)
    final_max_reproj_error_sigmas: float = option(
        5.0, "the incremental mapper's final rounds drop observations over this many times the residuals' "
        "robust σ where that is below max_reproj_error (5: a Gaussian error beyond it has odds 4e-6; 0: off)", min=0)
    ba_max_iterations: int = option(50, "iterations of a global bundle adjustment", min=1)
    ba_function_tolerance: float = option(1e-4, "global BAs while the model grows stop at this relative decrease",
                                          above=0)
    final_ba_function_tolerance: float = option(1e-6, "... and the final one at this", above=0)
    local_ba_max_iterations: int = option(10, "iterations of a local bundle adjustment", min=1)
    refine_focal: bool = option(True, "refine focal lengths")
    refine_extra: bool = option(True, "refine distortion parameters")
    refine_principal_point: bool = option(True, "refine the principal point in the final bundle adjustment only ...")
    max_principal_point_correlation: float = option(
        0.99, "... but not a coordinate whose multiple correlation with the other intrinsics is above this",
        min=0, max=1)
    max_principal_point_deviation: float = option(0.01, "... nor one whose standard deviation is above this × the "
                                                  "image size", min=0)
    max_principal_point_shift: float = option(0.05, "... and keep it only if it moved less than this × the image size",
                                              min=0)
    fix_intrinsics: bool = option(False, "keep the intrinsics fixed in bundle adjustment")
    min_model_size: int = option(3, "fewest images of a model that is kept", min=2)
    max_models: int = option(10, "most models", min=1)
    max_cluster_size: int = option(300, "more images than this: overlapping clusters, in parallel, merged (0: never)",
                                   min=0)
    cluster_overlap: int = option(10, "images each cluster shares with its neighbours", min=1)


@dataclass
class DenseOptions:
    """Depth maps: multi-view plane sweep (recon.mvs.planesweep), PatchMatch (recon.mvs.patchmatch) or
    rectified-pair SGBM (recon.mvs.sgbm)."""

    method: str = option("planesweep", "depth map method", choices=("planesweep", "patchmatch", "sgbm"))
    max_image_size: int = option(1600, "undistorted images: longest side (px)", above=0)
    num_sources: int = option(4, "source views per reference (sgbm: one rectified pair each)", min=1)
    window: int = option(7, "planesweep: NCC window (px, odd)", min=3)
    pixels_per_depth: float = option(1.0, "planesweep: depth planes spaced by this disparity (px)", above=0)
    max_depths: int = option(192, "most depth planes", min=2)
    min_ncc: float = option(0.4, "planesweep, patchmatch: smallest NCC of a kept depth", min=-1, max=1)
    slanted_planes: bool = option(True, "planesweep: also sweep planes parallel to a view's dominant slanted plane")
    patch_window: int = option(9, "patchmatch: NCC patch (px, odd), sampled every other pixel", min=3)
    patch_iterations: int = option(2, "patchmatch: red-black iterations at full resolution", min=1)
    patch_levels: int = option(2, "patchmatch: resolution levels, coarse to fine (1: full resolution only)",
                               min=1, max=4)
    geometric_iterations: int = option(0, "patchmatch: iterations of the geometric-consistency pass, from every "
                                       "view's photometric map (0: no such pass)", min=0)
    block_size: int = option(5, "sgbm: matching window (px, odd)", min=1)
    all_models: bool = option(True, "densify every SfM model of 3+ images, not only sparse/0")


@dataclass
class FusionOptions:
    """Geometric consistency and fusion (recon.mvs.fusion)."""

    min_consistent: int = option(2, "fewest views agreeing on a fused point", min=1)
    max_depth_error: float = option(0.01, "relative depth difference of agreeing views", above=0)
    max_reproj_error: float = option(1.0, "reprojection difference of agreeing views (px)", above=0)
    voxel_size: float = option(0.0, "model units; 0 keeps every fused point", min=0)
    confident: float = option(0.8, "planesweep pixels with this NCC, framed by one other view only, need it only "
                              "(0: off)", min=0, max=1)
    # another model's cloud joins model 0's when this share of it overlaps (and a quarter of that share of
    # model 0 overlaps it)
    min_merge_overlap: float = option(0.2, "share of another model's cloud overlapping model 0's to merge it",
                                      min=0, max=1)


@dataclass
class MeshOptions:
    """Meshing of the fused cloud (recon.stages.mesh)."""

    method: str = option("poisson", "meshing method", choices=("poisson", "tsdf"))
    poisson_depth: int = option(9, "poisson: octree depth", min=1, max=16)
    poisson_threads: int = option(0, "poisson: threads (0: all cores; 1 gives the same mesh on every run)", min=0)
    trim_distance: float = option(2.0, "poisson: drop vertices farther than this many octree cells from the cloud",
                                  above=0)
    trim_quantile: float = option(0.0, "poisson: also drop vertices of the lowest density quantile", min=0, max=1)
    tsdf_voxel: float = option(0.0, "tsdf: voxel size in model units (0: 1/256 of the cloud's extent)", min=0)
    min_component: float = option(0.02, "remove connected parts with fewer faces than this share of the largest "
                                  "(floaters); 0 keeps them all", min=0, max=1)


@dataclass
class TextureOptions:
    """Texturing of the mesh (recon.mesh.texture): mesh/textured.glb, .obj, .mtl and the atlases."""

    enabled: bool = option(True, "texture the mesh from the photographs")
    target_faces: int = option(200_000, "decimate the mesh to about this many faces first (0: keep every face)",
                               min=0)
    atlas_size: int = option(4096, "side of a texture atlas (px); more atlases when one is full", min=256,
                             max=16384)
    smoothness: float = option(0.3, "weight of neighbouring faces taking the same view (fewer, larger charts)",
                               min=0)
    padding: int = option(2, "image pixels kept around each chart against bleeding (px)", min=0, max=64)
    level_exposure: bool = option(True, "a gain per view and channel levelling colours across seams")
    level_seams: bool = option(True, "close the colour steps left along the seams with corrections that fade "
                               "into each chart")
    image_format: str = option("jpg", "atlas image format", choices=("jpg", "png"))
    jpeg_quality: int = option(90, "jpg: quality", min=1, max=100)


UP_AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}


@dataclass
class ExportOptions:
    """The frame of the GLB and OBJ files (recon.stages.export); PLY files stay in the SfM frame."""

    up: str = option("auto", "the SfM direction that becomes glTF's +Y: auto (from the cameras: perpendicular to "
                     "their image rows), none (the SfM frame as it is) or an axis", choices=("auto", "none", *UP_AXES))


@dataclass
class RunOptions:
    """Everything a run needs; one section per stage, as in the preset files."""

    workers: int = option(0, "worker processes (0: all cores)", min=0)
    executor: str = option("local", "where parallel stages run", choices=("local", "dask"))
    scheduler: str = option("", "dask: tcp://HOST:PORT of a running scheduler; empty starts a LocalCluster")
    check_colmap: bool = option(False, "compare the sparse model with pycolmap's on the same images")
    ingest: IngestOptions = field(default_factory=IngestOptions)
    features: FeatureOptions = field(default_factory=FeatureOptions)
    pairs: PairOptions = field(default_factory=PairOptions)
    matches: MatchOptions = field(default_factory=MatchOptions)
    geometry: GeometryOptions = field(default_factory=GeometryOptions)
    sfm: SfmOptions = field(default_factory=SfmOptions)
    dense: DenseOptions = field(default_factory=DenseOptions)
    fusion: FusionOptions = field(default_factory=FusionOptions)
    mesh: MeshOptions = field(default_factory=MeshOptions)
    export: ExportOptions = field(default_factory=ExportOptions)
    texture: TextureOptions = field(default_factory=TextureOptions)

    def section(self, name: str):
        return getattr(self, name)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def describe_options(options: RunOptions, section: str | None = None) -> list[dict]:
    """Every ``--set`` key (of one section, or all; top-level keys have no section) with its type, its
    value in ``options``, what it may be and its help, for ``recon options``."""
    rows = []
    for f in dataclasses.fields(options):
        value = getattr(options, f.name)
        if dataclasses.is_dataclass(value):
            if section not in (None, f.name):
                continue
            rows += [_describe(f"{f.name}.{g.name}", g, getattr(value, g.name)) for g in dataclasses.fields(value)]
        elif section is None:
            rows.append(_describe(f.name, f, value))
    if section is not None and not rows:
        names = [f.name for f in dataclasses.fields(options) if dataclasses.is_dataclass(getattr(options, f.name))]
        raise OptionError(f"unknown section {section!r} (sections: {', '.join(names)})")
    return rows


def _describe(key: str, f: dataclasses.Field, value) -> dict:
    meta = f.metadata
    allowed = []
    if meta.get("choices"):
        allowed.append(" | ".join(map(str, meta["choices"])))
    if meta.get("min") is not None:
        allowed.append(f">= {meta['min']}")
    if meta.get("above") is not None:
        allowed.append(f"> {meta['above']}")
    if meta.get("max") is not None:
        allowed.append(f"<= {meta['max']}")
    return {"key": key, "type": type(f.default).__name__, "value": value, "allowed": ", ".join(allowed),
            "help": meta.get("help", "")}


def _check_field(value, f: dataclasses.Field, key: str) -> None:
    default = f.default
    kind = type(default)
    if kind is bool:
        if not isinstance(value, bool):
            raise OptionError(f"option {key}: expected true or false, got {value!r}")
    elif kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise OptionError(f"option {key}: expected an integer, got {value!r}")
    elif kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
            raise OptionError(f"option {key}: expected a number, got {value!r}")
    elif not isinstance(value, kind):
        raise OptionError(f"option {key}: expected {kind.__name__}, got {value!r}")
    meta = f.metadata
    if meta.get("choices") and value not in meta["choices"]:
        raise OptionError(f"option {key}: {value!r} is not one of {', '.join(meta['choices'])}")
    if meta.get("min") is not None and value < meta["min"]:
        raise OptionError(f"option {key}: {value!r} is below the minimum {meta['min']}")
    if meta.get("above") is not None and value <= meta["above"]:
        raise OptionError(f"option {key}: {value!r} must be greater than {meta['above']}")
    if meta.get("max") is not None and value > meta["max"]:
        raise OptionError(f"option {key}: {value!r} is above the maximum {meta['max']}")


def validate(options: RunOptions) -> RunOptions:
    """Check every option and the rules between options; raises ``OptionError`` naming the first bad one."""
    from recon.camera import CAMERA_MODELS, parse_params

    if isinstance(options.ingest.camera_model, str):
        options.ingest.camera_model = options.ingest.camera_model.upper()
    for f in dataclasses.fields(options):
        value = getattr(options, f.name)
        if dataclasses.is_dataclass(value):
            for sf in dataclasses.fields(value):
                _check_field(getattr(value, sf.name), sf, f"{f.name}.{sf.name}")
        else:
            _check_field(value, f, f.name)
    ingest = options.ingest
    if ingest.camera_params:
        names = CAMERA_MODELS[ingest.camera_model][1]
        try:
            values = parse_params(ingest.camera_model, ingest.camera_params)
        except ReconError as exc:
            raise OptionError(f"option ingest.camera_params: {exc}") from None
        for name, value in zip(names, values):
            if name in ("f", "fx", "fy", "cx", "cy") and not value > 0:
                raise OptionError(f"option ingest.camera_params: {name} = {value:g} must be positive")
    largest = options.dense.max_image_size + 2 * options.texture.padding  # a chart can span a whole image
    if options.texture.enabled and options.texture.atlas_size < largest:
        raise OptionError(f"option texture.atlas_size: {options.texture.atlas_size} is smaller than an undistorted "
                          f"image with its padding ({largest} px: dense.max_image_size + 2 × texture.padding)")
    if options.executor == "dask" and importlib.util.find_spec("distributed") is None:
        raise OptionError("option executor: dask needs Dask distributed, which is not installed "
                          "(pip install 'recon[dask]')")
    if options.scheduler and options.executor != "dask":
        raise OptionError("option scheduler: needs executor = dask (--executor dask)")
    pairs = options.pairs
    if pairs.method == "pairs-file":
        if not pairs.pairs_file:
            raise OptionError("option pairs.pairs_file: needed with pairs.method = pairs-file")
        if not Path(pairs.pairs_file).is_file():
            raise OptionError(f"option pairs.pairs_file: {pairs.pairs_file}: no such file")
    dense = options.dense
    if dense.window % 2 == 0:
        raise OptionError(f"option dense.window: {dense.window} must be odd")
    if dense.patch_window % 2 == 0:
        raise OptionError(f"option dense.patch_window: {dense.patch_window} must be odd")
    if dense.block_size % 2 == 0:
        raise OptionError(f"option dense.block_size: {dense.block_size} must be odd")
    if options.sfm.final_ba_function_tolerance > options.sfm.ba_function_tolerance:
        raise OptionError("option sfm.final_ba_function_tolerance: must not exceed sfm.ba_function_tolerance")
    return options


def available_presets() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def _coerce(value: str | object, current: object, key: str):
    """Turn a command-line string into the type of the option it overrides."""
    if not isinstance(value, str) or isinstance(current, str):
        if isinstance(current, bool) and not isinstance(value, bool):
            raise OptionError(f"option {key}: expected true or false, got {value!r}")
        if isinstance(current, (int, float)) and not isinstance(current, bool) and isinstance(value, bool):
            raise OptionError(f"option {key}: expected a number, got {value!r}")
        if isinstance(current, float) and isinstance(value, int):
            return float(value)
        if isinstance(current, int) and not isinstance(current, bool) and isinstance(value, float):
            raise OptionError(f"option {key}: expected an integer, got {value!r}")
        return value
    if isinstance(current, bool):
        low = value.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise OptionError(f"option {key}: expected true or false, got {value!r}")
    try:
        return type(current)(value)
    except ValueError:
        raise OptionError(f"option {key}: expected {type(current).__name__}, got {value!r}") from None


def set_option(options: RunOptions, key: str, value) -> None:
    """Set ``section.name`` (or a top-level name) to ``value``, checking that the option exists."""
    parts = key.split(".")
    target = options
    for part in parts[:-1]:
        if not dataclasses.is_dataclass(getattr(target, part, None)):
            raise OptionError(f"unknown option section {part!r} in {key!r}")
        target = getattr(target, part)
    name = parts[-1]
    names = {f.name for f in dataclasses.fields(target)}
    if name not in names or dataclasses.is_dataclass(getattr(target, name)):
        raise OptionError(f"unknown option {key!r}; known: {', '.join(sorted(names))}")
    setattr(target, name, _coerce(value, getattr(target, name), key))


def _apply_table(options: RunOptions, table: dict, prefix: str = "") -> None:
    for key, value in table.items():
        if isinstance(value, dict):
            _apply_table(options, value, f"{prefix}{key}.")
        else:
            set_option(options, prefix + key, value)


def load_options(preset: str = "default", overrides: list[str] | None = None) -> RunOptions:
    """Options of a preset (a name in ``PRESET_DIR`` or a path to a TOML file) plus ``key=value`` overrides."""
    path = Path(preset) if preset.endswith(".toml") else PRESET_DIR / f"{preset}.toml"
    if not path.is_file():
        raise OptionError(f"preset {preset!r} not found (known: {', '.join(available_presets())})")
    try:
        table = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise OptionError(f"{path}: not valid TOML: {exc}") from None
    options = RunOptions()
    try:
        _apply_table(options, table)
    except OptionError as exc:
        raise OptionError(f"{path}: {exc}") from None
    for item in overrides or []:
        if "=" not in item:
            raise OptionError(f"--set {item!r}: expected key=value")
        key, value = item.split("=", 1)
        set_option(options, key.strip(), value.strip())
    return validate(options)
