"""Export helpers that need no pipeline run: images as the model sees them."""

from __future__ import annotations

import numpy as np
from PIL import Image

from recon.stages.export import _export_image


def test_exported_images_are_as_the_model_sees_them(tmp_path):
    """An image EXIF rotates (orientation 6: a portrait phone photo) is written rotated, as ingest uses
    it; any other is copied byte for byte."""
    pixels = (np.random.default_rng(0).random((40, 60, 3)) * 255).astype(np.uint8)
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(pixels).save(tmp_path / "portrait.jpg", exif=exif, quality=95)
    Image.fromarray(pixels).save(tmp_path / "plain.png")
    rotated = _export_image(tmp_path / "portrait.jpg", tmp_path / "out" / "portrait.jpg")
    with Image.open(rotated) as image:
        assert image.size == (40, 60) and image.getexif().get(0x0112, 1) == 1
    copied = _export_image(tmp_path / "plain.png", tmp_path / "out" / "sub" / "plain.png")
    assert copied.read_bytes() == (tmp_path / "plain.png").read_bytes()
