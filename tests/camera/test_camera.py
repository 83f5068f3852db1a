"""Camera models: projection/unprojection round trips and analytic Jacobians, for every model."""

import numpy as np
import pytest

from recon.camera import CAMERA_MODELS
from recon.camera.projection import from_unified, project, to_unified, unproject

PARAMS = {
    "SIMPLE_PINHOLE": [800, 320, 240],
    "PINHOLE": [800, 790, 320, 240],
    "SIMPLE_RADIAL": [800, 320, 240, -0.08],
    "RADIAL": [800, 320, 240, -0.08, 0.02],
    "OPENCV": [800, 790, 320, 240, -0.08, 0.02, 0.001, -0.0015],
}


@pytest.mark.parametrize("model", list(CAMERA_MODELS))
def test_projection_round_trip_and_matches_pycolmap(model):
    import pycolmap

    model_id = CAMERA_MODELS[model][0]
    unified = to_unified(model_id, PARAMS[model])
    np.testing.assert_allclose(from_unified(model_id, unified), PARAMS[model])
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-1, 1, (50, 2)), rng.uniform(2, 5, 50)]
    pix = project(X, unified)
    normalised = unproject(pix, unified)
    np.testing.assert_allclose(normalised, X[:, :2] / X[:, 2:], atol=1e-9)
    cam = pycolmap.Camera(model=model, width=640, height=480, params=PARAMS[model])
    np.testing.assert_allclose(pix, cam.img_from_cam(X), atol=1e-9)


def test_unprojection_of_a_pixel_does_not_depend_on_its_batch():
    """Each pixel's Gauss-Newton stops on its own step: the mapper unprojects the same keypoint in
    batches of different sizes, and its models must not depend on which batch it was in."""
    unified = to_unified(CAMERA_MODELS["OPENCV"][0], PARAMS["OPENCV"])
    pixels = np.random.default_rng(0).uniform(0, 640, (500, 2))
    together = unproject(pixels, unified)
    alone = np.array([unproject(p, unified)[0] for p in pixels[:100]])
    np.testing.assert_array_equal(together[:100], alone)  # with a batch-wide stop, 9 of these 100 differed
    np.testing.assert_array_equal(together[:250], unproject(pixels[:250], unified))


@pytest.mark.parametrize("model", list(CAMERA_MODELS))
def test_analytic_jacobians_match_finite_differences(model):
    unified = to_unified(CAMERA_MODELS[model][0], PARAMS[model])
    X = np.array([[0.3, -0.2, 3.0], [-0.5, 0.4, 2.0]])
    _, J_X, J_P = project(X, unified, jacobians=True)
    eps = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        num = (project(X + d, unified) - project(X - d, unified)) / (2 * eps)
        np.testing.assert_allclose(J_X[:, :, k], num, rtol=1e-5, atol=1e-6)
    for k in range(8):
        d = np.zeros(8)
        d[k] = eps
        num = (project(X, unified + d) - project(X, unified - d)) / (2 * eps)
        np.testing.assert_allclose(J_P[:, :, k], num, rtol=1e-5, atol=1e-5)


def test_integer_centred_moves_the_principal_point_half_a_pixel():
    """A point projecting to the centre of pixel (3, 4) is at (3.5, 4.5) with our K and at (3, 4) with
    OpenCV's, as cv2.projectPoints gives from the converted K."""
    import cv2

    from recon.camera import integer_centred

    K = np.array([[500.0, 0, 320.0], [0, 510.0, 240.0], [0, 0, 1]])
    X = np.array([[(3.5 - 320.0) / 500.0, (4.5 - 240.0) / 510.0, 1.0]]) * 2.0
    ours = (K @ X[0])[:2] / X[0, 2]
    theirs, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), integer_centred(K), None)
    assert np.allclose(ours, [3.5, 4.5]) and np.allclose(theirs.ravel(), [3.0, 4.0])
    assert K[0, 2] == 320.0 and K[1, 2] == 240.0  # the given K is not changed
