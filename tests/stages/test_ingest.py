"""Image ingestion: EXIF focal priors, orientation, pixel formats, and every kind of bad input."""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from recon import ReconError
from recon.camera import focal_from_exif
from recon.io.images import ImageError, read_image
from tests.conftest import run_recon

LIMIT = 178_956_970


def textured(w=64, h=48, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


def save_jpeg_with_exif(path: Path, rgb: np.ndarray, **tags) -> None:
    img = Image.fromarray(rgb)
    exif = Image.Exif()
    sub = {}
    for name, value in tags.items():
        if name == "Orientation":
            exif[0x0112] = value
        elif name == "Make":
            exif[0x010F] = value
        elif name == "Model":
            exif[0x0110] = value
        else:
            from PIL import ExifTags

            tag = {v: k for k, v in ExifTags.TAGS.items()}[name]
            sub[tag] = value
    if sub:
        exif[0x8769] = sub
    img.save(path, exif=exif.tobytes(), quality=95)


def test_focal_from_35mm_equivalent():
    assert focal_from_exif({"FocalLengthIn35mmFilm": 35}, 1024, 768) == pytest.approx((35 * 1024 / 36, "exif_35mm"))


def test_focal_from_sensor_resolution():
    # 4.3 mm lens, sensor 1024 px over 4.8 mm (FocalPlaneXResolution in px per cm)
    exif = {"FocalLength": 4.3, "FocalPlaneXResolution": 1024 / 0.48, "FocalPlaneResolutionUnit": 3,
            "ExifImageWidth": 1024, "ExifImageHeight": 768}
    focal, source = focal_from_exif(exif, 1024, 768)
    assert source == "exif_sensor"
    assert focal == pytest.approx(4.3 / 4.8 * 1024)
    # the file was downscaled by 2 after capture: the focal in pixels halves
    assert focal_from_exif(exif, 512, 384)[0] == pytest.approx(4.3 / 4.8 * 512)


def test_no_exif_gives_none():
    assert focal_from_exif({}, 640, 480) is None


def test_exif_focal_becomes_trusted_prior(tmp_path):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for i in range(2):
        save_jpeg_with_exif(imgs / f"{i}.jpg", textured(seed=i), FocalLengthIn35mmFilm=35, FocalLength=4.3,
                            Make="Apple", Model="iPhone")
    ws = run_recon(imgs, tmp_path / "ws", until="ingest")
    (cam,) = ws.read_ingest()["cameras"]
    assert cam["prior_focal_length"] is True and cam["focal_source"] == "exif_35mm"
    assert cam["params"][0] == pytest.approx(35 * 64 / 36)


def test_default_prior_is_untrusted(tmp_path):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for i in range(2):
        Image.fromarray(textured(seed=i)).save(imgs / f"{i}.png")
    ws = run_recon(imgs, tmp_path / "ws", until="ingest")
    (cam,) = ws.read_ingest()["cameras"]
    assert cam["prior_focal_length"] is False and cam["params"][0] == pytest.approx(1.2 * 64)


def test_exif_orientation_is_applied(tmp_path):
    rgb = textured(64, 48)
    save_jpeg_with_exif(tmp_path / "rot.jpg", rgb, Orientation=6)  # 6: rotate 90° clockwise to view
    out, info = read_image(tmp_path / "rot.jpg", LIMIT)
    assert out.shape == (64, 48, 3) and (info.width, info.height) == (48, 64) and info.orientation == 6
    expected = np.rot90(np.asarray(Image.open(tmp_path / "rot.jpg").convert("RGB")), k=-1)
    assert np.abs(out.astype(int) - expected.astype(int)).mean() < 1.0


@pytest.mark.parametrize("mode", ["I;16", "RGBA", "L", "CMYK", "P", "LA", "F"])
def test_pixel_formats_decode_to_rgb8(tmp_path, mode):
    rgb = textured()
    base = Image.fromarray(rgb)
    if mode == "I;16":
        img = Image.fromarray((rgb[:, :, 0].astype(np.uint16) * 257))
        path = tmp_path / "x.png"
    elif mode == "F":
        img = Image.fromarray(rgb[:, :, 0].astype(np.float32) / 255.0)
        path = tmp_path / "x.tif"
    elif mode == "CMYK":
        img, path = base.convert("CMYK"), tmp_path / "x.jpg"
    elif mode == "P":
        img, path = base.convert("P"), tmp_path / "x.png"
    else:
        img, path = base.convert(mode), tmp_path / "x.png"
    img.save(path)
    out, info = read_image(path, LIMIT)
    assert out.dtype == np.uint8 and out.shape == (48, 64, 3)
    if mode in ("I;16", "L", "F", "LA"):
        gray = rgb[:, :, 0] if mode in ("I;16", "F") else np.asarray(base.convert("L"))
        assert np.abs(out[:, :, 0].astype(int) - gray.astype(int)).max() <= 1


def test_16bit_rgb_tiff(tmp_path):
    import cv2

    a = (textured().astype(np.uint16) * 257)
    cv2.imwrite(str(tmp_path / "x16.tiff"), a[:, :, ::-1])
    out, _ = read_image(tmp_path / "x16.tiff", LIMIT)
    assert out.shape == (48, 64, 3) and np.abs(out.astype(int) - textured().astype(int)).max() <= 1


def _png_with_header_size(width: int, height: int) -> bytes:
    """A valid tiny PNG whose header claims ``width × height`` (a decompression bomb's signature)."""
    buf = io.BytesIO()
    Image.new("L", (8, 8)).save(buf, format="PNG")
    data = bytearray(buf.getvalue())
    ihdr = data[16:29]
    ihdr[0:8] = struct.pack(">II", width, height)
    data[16:29] = ihdr
    data[29:33] = struct.pack(">I", zlib.crc32(b"IHDR" + bytes(ihdr)) & 0xFFFFFFFF)
    return bytes(data)


def _bad_inputs(folder: Path) -> dict[str, str]:
    """Files that must be refused, with a word their reason must contain."""
    (folder / "empty.jpg").write_bytes(b"")
    good = io.BytesIO()
    Image.fromarray(textured(256, 256)).save(good, format="JPEG")
    (folder / "truncated.jpg").write_bytes(good.getvalue()[: len(good.getvalue()) // 2])
    (folder / "notes.png").write_text("this is not an image\n")
    (folder / "broken.tif").write_bytes(b"II*\x00" + b"\xff" * 64)
    (folder / "bomb.png").write_bytes(_png_with_header_size(50_000, 50_000))
    return {"empty.jpg": "empty", "truncated.jpg": "truncated", "notes.png": "not an image",
            "broken.tif": "", "bomb.png": "decompression bomb"}


def test_each_bad_input_is_reported_and_good_ones_go_on(tmp_path):
    imgs = tmp_path / "my photos é"
    (imgs / "sub folder ü").mkdir(parents=True)
    expected = _bad_inputs(imgs)
    Image.fromarray(textured(64, 48, 1)).save(imgs / "a b.PNG")
    Image.fromarray(textured(80, 60, 2)).save(imgs / "sub folder ü" / "café.JPG")
    Image.fromarray(textured(64, 48, 3)).convert("RGBA").save(imgs / "c.tiff")
    ws = run_recon(imgs, tmp_path / "ws", until="ingest")
    record = ws.read_ingest()
    used = sorted(im["name"] for im in record["images"])
    assert used == ["a b.PNG", "c.tiff", "sub folder ü/café.JPG"]
    reasons = {r["name"]: r["reason"] for r in record["rejected"]}
    assert set(reasons) == set(expected)
    for name, word in expected.items():
        assert word in reasons[name], (name, reasons[name])
    assert len(record["cameras"]) == 2  # two image sizes
    with ws.database() as db:
        assert sorted(im.name for im in db.images()) == used


@pytest.mark.parametrize("case", ["empty.jpg", "truncated.jpg", "notes.png", "broken.tif", "bomb.png"])
def test_read_image_raises_image_error(tmp_path, case):
    _bad_inputs(tmp_path)
    with pytest.raises(ImageError):
        read_image(tmp_path / case, LIMIT)


def test_fewer_than_two_usable_images_fails_clearly(tmp_path):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    _bad_inputs(imgs)
    Image.fromarray(textured()).save(imgs / "only.png")
    with pytest.raises(ReconError, match="1 usable image"):
        run_recon(imgs, tmp_path / "ws", until="ingest")


def test_single_camera_needs_one_size(tmp_path):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    Image.fromarray(textured(64, 48)).save(imgs / "a.png")
    Image.fromarray(textured(80, 60)).save(imgs / "b.png")
    with pytest.raises(ReconError, match="one size"):
        run_recon(imgs, tmp_path / "ws", until="ingest", single_camera=True)
