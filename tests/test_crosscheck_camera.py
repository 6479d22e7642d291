"""The core's camera model h against OpenCV's ``projectPoints`` and the numpy ``farnav.camera``.

Conversion of the spec's pixel-unit coefficients to OpenCV's normalised ones, for square pixels
(fx = fy = f). With x' = X/Z, y' = Y/Z, the spec distorts the pixel offsets xu = f x', yu = f y'
with r2 = xu^2 + yu^2 = f^2 r'^2, so

    k  = 1 + k1 f^2 r'^2 + k2 f^4 r'^4 + k3 f^6 r'^6        -> k1_cv = k1 f^2, k2_cv = k2 f^4,
                                                               k3_cv = k3 f^6
    xd = f (x' k + 2 (p1 f) x'y' + (p2 f)(r'^2 + 2 x'^2))   -> p1_cv = p1 f, p2_cv = p2 f
    yd = f (y' k + (p1 f)(r'^2 + 2 y'^2) + 2 (p2 f) x'y')

which is OpenCV's model term by term (OpenCV: x'' = x' k + 2 p1 x'y' + p2 (r^2 + 2x'^2),
y'' = y' k + p1 (r^2 + 2y'^2) + 2 p2 x'y'; the spec uses the same roles of p1 and p2). With
non-square pixels the two models differ (the spec's r2 mixes the axes in pixels), so the VBS
camera itself is checked against the numpy twin instead.
"""

import math

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2", reason="OpenCV (opencv-python-headless) is the reference")
_core = pytest.importorskip("farnav._core", reason="the Rust extension is not built")

from farnav.camera import Camera  # noqa: E402

# A square-pixel camera with every distortion term on, strong enough to matter (a few pixels).
SQUARE = dict(width=752, height=580, principal_point=(396.3, 288.7), focal_length_mm=20.187,
              pixel_size_um=(8.6, 8.6), radial=(2.6e-8, 1.0e-14, 1.0e-20),
              tangential=(3.0e-6, -2.0e-6), saturation=4095.0)


def _core_camera(p):
    return _core.CameraModel(p["width"], p["height"], p["principal_point"], p["focal_length_mm"],
                             p["pixel_size_um"], p["radial"], p["tangential"], p["saturation"])


def _opencv_project(p, dirs, swap_tangential=False):
    f = p["focal_length_mm"] / (p["pixel_size_um"][0] * 1e-3)
    cx, cy = p["principal_point"]
    k1, k2, k3 = p["radial"]
    p1, p2 = p["tangential"]
    if swap_tangential:
        p1, p2 = p2, p1
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    dist = np.array([k1 * f**2, k2 * f**4, p1 * f, p2 * f, k3 * f**6])
    px, _ = cv2.projectPoints(dirs.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    return px.reshape(-1, 2)


def _directions_over_image(p, n, rng, margin_px=30.0):
    """Unit directions whose ideal pixels cover the image and a margin around it."""
    f = p["focal_length_mm"] / (p["pixel_size_um"][0] * 1e-3)
    cx, cy = p["principal_point"]
    u = rng.uniform(-margin_px, p["width"] + margin_px, n)
    v = rng.uniform(-margin_px, p["height"] + margin_px, n)
    d = np.stack([(u - cx) / f, (v - cy) / f, np.ones(n)], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _angle(a, b):
    """Angle between unit vectors, radians (well conditioned for tiny angles, unlike arccos)."""
    return 2.0 * np.arcsin(np.clip(np.linalg.norm(a - b, axis=-1) / 2.0, 0.0, 1.0))


def _border_and_grid(width, height, step=8.0):
    xs = np.append(np.arange(-0.5, width - 0.5, step), width - 0.5)
    ys = np.append(np.arange(-0.5, height - 0.5, step), height - 0.5)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def test_project_matches_opencv_project_points_for_square_pixels():
    rng = np.random.default_rng(1)
    dirs = _directions_over_image(SQUARE, 2000, rng)
    ours = _core_camera(SQUARE).project(dirs)
    ref = _opencv_project(SQUARE, dirs)
    err = np.abs(ours - ref).max()
    assert err < 1e-6, f"max |core - OpenCV| = {err:.3g} px"
    # The comparison discriminates: the distortion is pixels, and swapping p1/p2 breaks it.
    pinhole = _opencv_project({**SQUARE, "radial": (0, 0, 0), "tangential": (0, 0)}, dirs)
    assert np.abs(ref - pinhole).max() > 1.0
    swapped = _opencv_project(SQUARE, dirs, swap_tangential=True)
    assert np.abs(ours - swapped).max() > 0.1


def test_project_matches_opencv_with_each_coefficient_alone():
    rng = np.random.default_rng(2)
    dirs = _directions_over_image(SQUARE, 500, rng)
    names = [("radial", 0), ("radial", 1), ("radial", 2), ("tangential", 0), ("tangential", 1)]
    for name, i in names:
        p = {**SQUARE, "radial": [0.0, 0.0, 0.0], "tangential": [0.0, 0.0]}
        p[name][i] = SQUARE[name][i]
        p = {**p, "radial": tuple(p["radial"]), "tangential": tuple(p["tangential"])}
        err = np.abs(_core_camera(p).project(dirs) - _opencv_project(p, dirs)).max()
        assert err < 1e-6, f"{name}[{i}] alone: max |core - OpenCV| = {err:.3g} px"


def test_unproject_round_trips_below_1e_3_px_over_whole_image():
    for cam in (_core_camera(SQUARE), _core.CameraModel.vbs()):
        px = _border_and_grid(cam.width, cam.height)
        back = cam.project(cam.unproject(px))
        err = np.linalg.norm(back - px, axis=1).max()
        assert err < 1e-3, f"{cam}: round trip {err:.3g} px"
        dirs = cam.unproject(px)
        np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)


def test_unproject_matches_opencv_undistort_points_for_square_pixels():
    cam = _core_camera(SQUARE)
    px = _border_and_grid(cam.width, cam.height, step=37.0)
    f = cam.fx
    cx, cy = SQUARE["principal_point"]
    k1, k2, k3 = SQUARE["radial"]
    p1, p2 = SQUARE["tangential"]
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    dist = np.array([k1 * f**2, k2 * f**4, p1 * f, p2 * f, k3 * f**6])
    # OpenCV's fixed-point inverse runs to convergence only with an explicit EPS criterion.
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    und = cv2.undistortPoints(px.reshape(-1, 1, 2), K, dist, criteria=crit).reshape(-1, 2)
    ref = np.column_stack([und, np.ones(len(und))])
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    ang = _angle(cam.unproject(px), ref)
    # 1e-7 rad is 2e-4 px at this focal length.
    assert ang.max() < 1e-7, f"max angle to OpenCV undistortPoints {ang.max():.3g} rad"


def test_vbs_camera_matches_numpy_camera():
    core = _core.CameraModel.vbs()
    ref = Camera.vbs()
    assert core.width == ref.width and core.height == ref.height
    assert core.fx == pytest.approx(ref.fx, rel=1e-12)
    assert core.fy == pytest.approx(ref.fy, rel=1e-12)
    assert core.saturation == ref.saturation
    rng = np.random.default_rng(3)
    dirs = np.column_stack([rng.uniform(-0.2, 0.2, 1000), rng.uniform(-0.15, 0.15, 1000),
                            np.ones(1000)])
    np.testing.assert_allclose(core.project(dirs), ref.project(dirs), atol=1e-9, rtol=0)
    px = _border_and_grid(ref.width, ref.height, step=16.0)
    ang = _angle(core.unproject(px), ref.unproject(px))
    assert ang.max() < 1e-9
    np.testing.assert_array_equal(core.in_image(px, 2.0), ref.in_image(px, 2.0))


def test_non_square_camera_with_all_terms_matches_numpy_camera():
    p = {**SQUARE, "pixel_size_um": (8.6, 8.3)}
    core = _core_camera(p)
    ref = Camera(**p)
    rng = np.random.default_rng(4)
    dirs = _directions_over_image(p, 1000, rng)
    np.testing.assert_allclose(core.project(dirs), ref.project(dirs), atol=1e-8, rtol=0)


def test_project_behind_camera_is_nan_and_single_rows_keep_rank():
    cam = _core.CameraModel.vbs()
    out = cam.project(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(out[0], [396.0, 289.0], atol=1e-12)
    assert np.isnan(out[1:]).all()
    assert cam.project([0.0, 0.0, 1.0]).shape == (2,)
    assert cam.unproject([396.0, 289.0]).shape == (3,)
    np.testing.assert_allclose(cam.unproject([396.0, 289.0]), [0.0, 0.0, 1.0], atol=1e-12)


def test_half_diagonal_fov_contains_every_corner():
    cam = _core.CameraModel.vbs()
    w, h = cam.width, cam.height
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    ang = np.arccos(Camera.vbs().unproject(corners)[:, 2]).max()
    fov = cam.half_diagonal_fov_rad()
    assert ang <= fov <= ang + math.radians(0.1)
