"""Reading photographs: discovery, EXIF, orientation, pixel formats, and the reasons a file is refused.

Every image is returned as it should be viewed (EXIF orientation applied) as 8-bit RGB, whatever its
storage: 8/16-bit, float, grayscale, palette, RGBA (alpha dropped) or CMYK.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import ExifTags, Image, ImageOps, UnidentifiedImageError

IMAGE_EXTENSIONS = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}
Image.MAX_IMAGE_PIXELS = None  # we check the pixel count ourselves, before decoding

_EXIF_IFD = 0x8769
_EXIF_KEYS = {
    "FocalLength", "FocalLengthIn35mmFilm", "FocalPlaneXResolution", "FocalPlaneYResolution",
    "FocalPlaneResolutionUnit", "ExifImageWidth", "ExifImageHeight",
}


class ImageError(Exception):
    """A file that cannot be used as an image; the message is the reason, for the user."""


@dataclass
class ImageInfo:
    width: int  # after EXIF orientation
    height: int
    orientation: int = 1
    make: str = ""
    model: str = ""
    exif: dict = field(default_factory=dict)


@dataclass
class FolderScan:
    """Image files under a folder, sorted by relative path, and the entries named like images that are
    not usable files, with the reason (relative path → reason)."""

    paths: list[Path]
    rejected: dict[str, str]


def scan_images(root: Path, exclude: Path | None = None) -> FolderScan:
    """Image files under ``root`` (recursive, extensions case-insensitive; hidden entries skipped).

    Symbolic links are followed, each folder visited once (a link loop ends there). An entry named
    like an image that is not a regular file (a folder, a broken link, a link loop, a device) is
    listed in ``rejected``; a folder is searched all the same. Unreadable folders are rejected too.
    """
    import errno
    import os
    import stat

    root = Path(root)
    excluded = os.path.realpath(exclude) if exclude else None
    found: list[Path] = []
    rejected: dict[str, str] = {}
    seen: set[tuple[int, int]] = set()

    def visit(folder: Path) -> None:
        try:
            st = os.stat(folder)
        except OSError as exc:
            rejected[folder.relative_to(root).as_posix()] = f"folder cannot be read ({exc.strerror})"
            return
        if (st.st_dev, st.st_ino) in seen or (excluded and os.path.realpath(folder) == excluded):
            return
        seen.add((st.st_dev, st.st_ino))
        try:
            entries = sorted(os.scandir(folder), key=lambda e: e.name)
        except OSError as exc:
            rejected[folder.relative_to(root).as_posix() or "."] = f"folder cannot be read ({exc.strerror})"
            return
        for entry in entries:
            if entry.name.startswith("."):
                continue
            path = folder / entry.name
            name = path.relative_to(root).as_posix()
            looks_like_image = Path(entry.name).suffix.lower() in IMAGE_EXTENSIONS
            try:
                mode = os.stat(path).st_mode
            except OSError as exc:
                if looks_like_image or entry.is_symlink():
                    rejected[name] = ("symbolic link loop" if exc.errno == errno.ELOOP else
                                      "broken symbolic link" if entry.is_symlink() else f"cannot be read ({exc.strerror})")
                continue
            if stat.S_ISDIR(mode):
                if looks_like_image:
                    rejected[name] = "a folder, not an image file (searched as a folder)"
                visit(path)
            elif looks_like_image:
                if stat.S_ISREG(mode):
                    found.append(path)
                else:
                    rejected[name] = "not a regular file"

    visit(root)
    return FolderScan(sorted(found, key=lambda p: p.relative_to(root).as_posix()), rejected)


def _rational(value) -> float | None:
    try:
        return float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None


def _read_exif(img: Image.Image) -> tuple[int, str, str, dict]:
    try:
        exif = img.getexif()
    except Exception:  # corrupt EXIF blocks must not make the image unusable
        return 1, "", "", {}
    orientation = int(exif.get(0x0112, 1) or 1)
    make = str(exif.get(0x010F, "") or "").strip("\x00 ")
    model = str(exif.get(0x0110, "") or "").strip("\x00 ")
    values = {}
    try:
        sub = exif.get_ifd(_EXIF_IFD)
    except Exception:
        sub = {}
    for tag, value in sub.items():
        name = ExifTags.TAGS.get(tag)
        if name in _EXIF_KEYS:
            number = _rational(value)
            if number is not None:
                values[name] = number
    return orientation if 1 <= orientation <= 8 else 1, make, model, values


def _open(path: Path, max_pixels: int) -> Image.Image:
    if not path.is_file():
        raise ImageError("not a file")
    if path.stat().st_size == 0:
        raise ImageError("empty file (0 bytes)")
    try:
        img = Image.open(path)
    except UnidentifiedImageError:
        raise ImageError(f"not an image that can be decoded (extension {path.suffix!r})") from None
    except OSError as exc:
        raise ImageError(f"cannot be opened: {exc}") from None
    w, h = img.size
    if w * h > max_pixels:
        img.close()
        raise ImageError(f"{w}×{h} pixels exceeds the limit of {max_pixels} (possible decompression bomb)")
    if w < 8 or h < 8:
        img.close()
        raise ImageError(f"too small ({w}×{h} pixels)")
    return img


def _to_rgb8(img: Image.Image) -> np.ndarray:
    mode = img.mode
    if mode in ("I;16", "I;16L", "I;16B", "I;16N", "I", "F"):
        a = np.asarray(img, dtype=np.float64)
        top = 65535.0 if mode.startswith("I;16") or a.max() > 255 else 255.0
        if mode == "F":
            top = max(float(np.nanmax(a)), 1e-12) if np.nanmax(a) > 1.0 else 1.0
        a = np.clip(np.nan_to_num(a) / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return np.repeat(a[:, :, None], 3, axis=2)
    if mode != "RGB":
        img = img.convert("RGB")
    return np.asarray(img, dtype=np.uint8)


def _decode_with_opencv(path: Path) -> np.ndarray:
    """Fallback for formats Pillow cannot decode (e.g. 16-bit RGB TIFF); returns RGB8 with orientation applied."""
    import cv2

    data = np.fromfile(str(path), dtype=np.uint8)
    a = cv2.imdecode(data, cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    if a is None:
        raise ImageError("cannot be decoded by Pillow or OpenCV")
    if a.dtype != np.uint8:
        a = a.astype(np.float64)
        top = 65535.0 if a.max() > 255 else 255.0
        a = np.clip(a / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    elif a.shape[2] == 4:
        a = cv2.cvtColor(a, cv2.COLOR_BGRA2RGB)
    else:
        a = cv2.cvtColor(a, cv2.COLOR_BGR2RGB)
    return a


def read_image(path: Path, max_pixels: int) -> tuple[np.ndarray, ImageInfo]:
    """Decode a whole image (raising ImageError with the reason) as an (H, W, 3) uint8 RGB array."""
    path = Path(path)
    try:
        img = _open(path, max_pixels)
    except ImageError as exc:
        if path.suffix.lower() in (".tif", ".tiff") and "not an image" in str(exc):
            rgb = _decode_with_opencv(path)  # e.g. 16-bit RGB or compressed TIFFs Pillow does not know
            return rgb, ImageInfo(rgb.shape[1], rgb.shape[0])
        raise
    with img:
        orientation, make, model, exif = _read_exif(img)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                img.load()
            oriented = ImageOps.exif_transpose(img) if orientation != 1 else img
            rgb = _to_rgb8(oriented)
        except (OSError, ValueError, SyntaxError) as exc:
            message = str(exc)
            if "truncated" in message or "broken" in message or "image file" in message:
                raise ImageError(f"truncated or corrupt image data ({message})") from None
            try:
                rgb = _decode_with_opencv(path)
            except ImageError:
                raise ImageError(f"cannot be decoded ({message})") from None
    height, width = rgb.shape[:2]
    return rgb, ImageInfo(width, height, orientation, make, model, exif)


def to_gray(rgb: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def write_png(path: Path, image: np.ndarray) -> None:
    """An 8- or 16-bit image (grey, or BGR as OpenCV holds it) as PNG, atomically."""
    import cv2

    from recon import ReconError
    from recon.io.atomic import write_bytes

    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise ReconError(f"{path}: PNG encoding failed")
    write_bytes(Path(path), data.tobytes())


def thumbnail(path: Path, size: int) -> np.ndarray:
    """The image at ``path`` as it should be viewed (EXIF orientation applied), RGB8, its longest side at
    most ``size`` px; JPEGs are decoded at reduced scale."""
    with Image.open(path) as img:
        img.draft("RGB", (size, size))
        small = ImageOps.exif_transpose(img).convert("RGB")
        small.thumbnail((size, size))
        return np.asarray(small)
