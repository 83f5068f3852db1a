"""Chessboard calibration of one camera or a stereo rig (OpenCV), with outlier views dropped by RMS.

Pixel coordinates follow OpenCV (pixel centres at integers). Object points are in the units of
``square_size`` (metres when given in metres).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from recon import ReconError
from recon.io.atomic import write_text

SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)


@dataclass
class CalibrationOptions:
    pattern: tuple[int, int] = (9, 6)   # inner corners per row, per column
    square_size: float = 1.0            # edge of one square, in the output units
    max_view_rms: float = 1.0           # views whose RMS reprojection error exceeds this are dropped (px)
    rational_model: bool = False        # 8 distortion coefficients instead of 5


@dataclass
class CameraCalibration:
    K: list
    dist: list
    width: int
    height: int
    rms: float


@dataclass
class Calibration:
    left: CameraCalibration
    right: CameraCalibration | None = None
    R: list | None = None               # right_from_left rotation
    T: list | None = None               # right_from_left translation (square units)
    baseline: float | None = None
    rms: float | None = None            # stereo RMS reprojection error over both views (px)
    views: list[str] = field(default_factory=list)
    per_view_rms: list[float] = field(default_factory=list)
    dropped: dict[str, str] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)

    @staticmethod
    def from_file(path: Path) -> Calibration:
        path = Path(path)
        try:
            raw = json.loads(path.read_text())
            left = CameraCalibration(**raw.pop("left"))
            right = raw.pop("right")
            return Calibration(left, CameraCalibration(**right) if right else None, **raw)
        except FileNotFoundError:
            raise ReconError(f"{path}: no such calibration file") from None
        except (ValueError, TypeError, KeyError) as exc:
            raise ReconError(f"{path}: not a recon calibration file ({exc})") from None


def object_points(options: CalibrationOptions) -> np.ndarray:
    cols, rows = options.pattern
    grid = np.zeros((rows * cols, 3), np.float32)
    grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * options.square_size
    return grid


def find_corners(gray: np.ndarray, pattern: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel chessboard corners (N×1×2 float32), or None when the whole pattern is not found."""
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, pattern, flags=flags)
    if not found:
        return None
    return cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), SUBPIX_CRITERIA)


def _read_gray(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ReconError(f"{path}: not a readable image")
    return img


def _view_rms(obj, img, K, dist, rvec, tvec) -> float:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    return float(np.sqrt(np.mean(np.sum((proj - img) ** 2, axis=2))))


def _mono(obj, corners, size, flags):
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, corners, size, None, None, flags=flags)
    per_view = [_view_rms(o, c, K, dist, r, t) for o, c, r, t in zip(obj, corners, rvecs, tvecs)]
    return rms, K, dist, per_view


def calibrate(left: list[Path], right: list[Path] | None, options: CalibrationOptions) -> Calibration:
    """Mono calibration of ``left`` or, with ``right`` (the same views in the same order), of the rig."""
    if right is not None and len(right) != len(left):
        raise ReconError(f"{len(left)} left images but {len(right)} right images: pairs must match")
    flags = cv2.CALIB_RATIONAL_MODEL if options.rational_model else 0
    names, obj, cl, cr, dropped = [], [], [], [], {}
    size = None
    grid = object_points(options)
    for i, lp in enumerate(left):
        gl = _read_gray(lp)
        if size is None:
            size = gl.shape[::-1]
        elif gl.shape[::-1] != size:
            raise ReconError(f"{lp}: size {gl.shape[1]}x{gl.shape[0]} differs from the first image's")
        corners_l = find_corners(gl, options.pattern)
        corners_r = None
        if right is not None:
            gr = _read_gray(right[i])
            corners_r = find_corners(gr, options.pattern)
        if corners_l is None or (right is not None and corners_r is None):
            dropped[lp.name] = "chessboard not found" + ("" if corners_l is None else f" in {right[i].name}")
            continue
        names.append(lp.name)
        obj.append(grid)
        cl.append(corners_l)
        if corners_r is not None:
            cr.append(corners_r)
    if len(names) < 3:
        raise ReconError(f"the {options.pattern[0]}x{options.pattern[1]} chessboard was found in only "
                         f"{len(names)} views; at least 3 are needed")
    # Drop views that fit badly (blur, a wrong detection), then calibrate again on the rest.
    while True:
        calib = _fit(obj, cl, cr, size, flags)
        calib.views, calib.dropped = list(names), dropped
        bad = [i for i, e in enumerate(calib.per_view_rms) if e > options.max_view_rms]
        if not bad or len(names) - len(bad) < 3:
            return calib
        for i in reversed(bad):
            dropped[names[i]] = f"RMS reprojection error {calib.per_view_rms[i]:.2f} px > {options.max_view_rms}"
            del names[i], obj[i], cl[i]
            if cr:
                del cr[i]


def _fit(obj, cl, cr, size, flags) -> Calibration:
    rms1, K1, d1, per_left = _mono(obj, cl, size, flags)
    if not cr:
        left = CameraCalibration(K1.tolist(), d1.ravel().tolist(), size[0], size[1], float(rms1))
        return Calibration(left, per_view_rms=per_left)
    rms2, K2, d2, _ = _mono(obj, cr, size, flags)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6)
    rms, K1, d1, K2, d2, R, T, _, _, _, _, per_view = cv2.stereoCalibrateExtended(
        obj, cl, cr, K1, d1, K2, d2, size, np.eye(3), np.zeros((3, 1)),
        flags=cv2.CALIB_USE_INTRINSIC_GUESS | flags, criteria=criteria)
    per_view = np.asarray(per_view).reshape(-1, 2)
    return Calibration(
        CameraCalibration(K1.tolist(), d1.ravel().tolist(), size[0], size[1], float(rms1)),
        CameraCalibration(K2.tolist(), d2.ravel().tolist(), size[0], size[1], float(rms2)),
        R.tolist(), T.ravel().tolist(), float(np.linalg.norm(T)), float(rms),
        per_view_rms=np.sqrt((per_view**2).mean(axis=1)).tolist())


def write_calibration(path: Path, calib: Calibration) -> None:
    """JSON (``.json``) or OpenCV YAML (``.yml``/``.yaml``, readable by cv2.FileStorage), atomically."""
    path = Path(path)
    if path.suffix.lower() == ".json":
        write_text(path, calib.to_json())
        return
    if path.suffix.lower() not in (".yml", ".yaml"):
        raise ReconError(f"{path}: calibration files are .json or .yml")
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", calib.left.width)
    fs.write("image_height", calib.left.height)
    for side, cam in (("1", calib.left), ("2", calib.right)):
        if cam is not None:
            fs.write(f"K{side}", np.array(cam.K))
            fs.write(f"D{side}", np.array(cam.dist))
    if calib.R is not None:
        fs.write("R", np.array(calib.R))
        fs.write("T", np.array(calib.T).reshape(3, 1))
        fs.write("baseline", calib.baseline)
        fs.write("rms_stereo", calib.rms)
    fs.write("rms_left", calib.left.rms)
    fs.release()
    tmp.replace(path)


def corners_picture(image: Path, pattern: tuple[int, int]) -> np.ndarray | None:
    """The image with its detected corners drawn (BGR), or None when the pattern is not found."""
    gray = _read_gray(image)
    corners = find_corners(gray, pattern)
    if corners is None:
        return None
    colour = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    cv2.drawChessboardCorners(colour, pattern, corners, True)
    return colour
