"""Two-view disparity metrics and the disparity readers, on the Middlebury pairs and on made-up maps."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from recon.cli import main
from recon.eval.stereo import evaluate_disparity
from recon.io.maps import read_disparity, read_pfm, write_pfm
from tests.conftest import dataset


def test_pfm_round_trip_keeps_inf_and_orientation(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    a[0, 0] = np.inf
    write_pfm(tmp_path / "a.pfm", a)
    b = read_pfm(tmp_path / "a.pfm")
    assert np.array_equal(a, b)
    assert (tmp_path / "a.pfm").read_bytes().startswith(b"Pf\n4 3\n-1.0\n")


def test_metrics_on_known_errors():
    gt = np.full((10, 10), 20.0, np.float32)
    est = gt.copy()
    est[:5] += 1.5          # half the pixels off by 1.5 px
    est[9, :] = np.inf       # one row without estimate
    r = evaluate_disparity(est, gt)
    assert r["bad_1"] == pytest.approx(60.0)
    assert r["bad_2"] == pytest.approx(10.0)
    assert r["coverage"] == pytest.approx(0.9)
    assert r["a99"] == np.inf
    assert r["avgerr"] == pytest.approx(1.5 * 50 / 90)
    skip = evaluate_disparity(est, gt, missing="skip")
    assert skip["bad_2"] == 0.0 and skip["bad_1"] == pytest.approx(100 * 50 / 90)


@pytest.mark.parametrize("name, gt_file, scale", [("teddy", "disp2.pgm", 4), ("cones", "disp2.pgm", 4)])
def test_middlebury_gt_scale_and_one_pixel_shift(data_dir, tmp_path, capsys, name, gt_file, scale):
    folder = dataset(data_dir, "stereo_teddy_cones") / name
    gt = read_disparity(folder / gt_file, scale)
    # The scale is right when the GT warps the right view onto the left one.
    left = cv2.imread(str(folder / "im2.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    right = cv2.imread(str(folder / "im6.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    h, w = gt.shape
    xs = np.arange(w)[None, :] - np.where(np.isfinite(gt), gt, 0)
    warped = cv2.remap(right, xs.astype(np.float32), np.repeat(np.arange(h, dtype=np.float32)[:, None], w, 1),
                       cv2.INTER_LINEAR)
    valid = np.isfinite(gt) & (xs >= 0)
    assert np.mean(np.abs(warped - left)[valid]) < 10
    write_pfm(tmp_path / "shifted.pfm", gt + 1)
    assert main(["eval", "stereo", str(tmp_path / "shifted.pfm"), "--gt", str(folder / gt_file),
                 "--scale", str(scale), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["bad_0.5"] == 100.0 and r["bad_2"] == 0.0 and r["bad_4"] == 0.0
    assert r["avgerr"] == pytest.approx(1.0) and r["coverage"] == 1.0


def test_tsukuba_scale_sixteen(data_dir):
    folder = dataset(data_dir, "stereo_tsukuba")
    gt = read_disparity(folder / "truedisp.row3.col3.pgm", 16)
    finite = gt[np.isfinite(gt)]
    assert 0 < finite.min() and finite.max() <= 16  # tsukuba's disparities are 0–15 px


def test_stereo_cli_rejects_mismatched_sizes(tmp_path, capsys):
    write_pfm(tmp_path / "a.pfm", np.ones((4, 4), np.float32))
    write_pfm(tmp_path / "b.pfm", np.ones((5, 4), np.float32))
    assert main(["eval", "stereo", str(tmp_path / "a.pfm"), "--gt", str(tmp_path / "b.pfm")]) == 1
    assert "a.pfm" in capsys.readouterr().err
