"""Camera models against OpenCV's own implementations, and undistortion against the analytic scene."""

import cv2
import numpy as np
import pytest

from converters import camera
from datasets.synthetic import AnalyticScene, orbit_cameras


def _points(n=200, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.uniform([-1, -0.8, 0.5], [1, 0.8, 3], size=(n, 3))
    return p


def test_opencv_model_matches_cv2_projectpoints():
    m = camera.OpenCV(640, 480, 500, 510, 320.3, 239.7, k1=-0.2, k2=0.05, p1=0.001, p2=-0.002, k3=0.01)
    pts = _points()
    K = m.pinhole_K()
    dist = np.array([m.k1, m.k2, m.p1, m.p2, m.k3])
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, dist)
    np.testing.assert_allclose(m.project(pts), ref[:, 0], atol=1e-6)


def test_fisheye_model_matches_cv2_fisheye():
    m = camera.OpenCVFisheye(640, 480, 300, 301, 320.0, 240.0, k1=0.05, k2=-0.01, k3=0.002, k4=-0.0005)
    pts = _points()
    ref, _ = cv2.fisheye.projectPoints(pts[None], np.zeros(3), np.zeros(3), m.pinhole_K(),
                                       np.array([m.k1, m.k2, m.k3, m.k4]))
    np.testing.assert_allclose(m.project(pts), ref[0], atol=1e-6)


def test_from_colmap_shifts_principal_point():
    m = camera.from_colmap("OPENCV_FISHEYE", 100, 80, [50, 51, 50.0, 40.0, 0.1, 0, 0, 0])
    assert (m.cx, m.cy) == (49.5, 39.5) and isinstance(m, camera.OpenCVFisheye)
    with pytest.raises(ValueError, match="not supported"):
        camera.from_colmap("FOV", 10, 10, [1, 2, 3, 4, 5])


def test_undistorted_depth_matches_the_pinhole_render():
    # Render a fisheye view of the analytic scene, undistort it, and compare with a direct pinhole render.
    scene = AnalyticScene.room()
    T = orbit_cameras(1)[0]
    fish = camera.OpenCVFisheye(96, 72, 45, 45, 47.5, 35.5, k1=0.08, k2=-0.02)
    # Source depth: each fisheye pixel's ray, found by inverting the model with cv2.
    u, v = np.meshgrid(np.arange(96.0), np.arange(72.0))
    und = cv2.fisheye.undistortPoints(np.stack([u, v], -1).reshape(1, -1, 2), fish.pinhole_K(),
                                      np.array([fish.k1, fish.k2, 0, 0]))[0]
    rays = np.concatenate([und, np.ones((len(und), 1))], 1)
    _, z_fish = scene.render_camera_rays(rays.reshape(72, 96, 3), T)
    K_new = np.array([[40.0, 0, 47.5], [0, 40.0, 35.5], [0, 0, 1]])
    maps = camera.undistortion_maps(fish, K_new, 96, 72)
    depth = camera.remap_nearest(z_fish.astype(np.float32), maps)
    _, z_true = scene.render(K_new, T, 96, 72)
    ok = maps.valid & (depth > 0)
    assert ok.mean() > 0.9
    rel = np.abs(depth[ok] - z_true[ok]) / z_true[ok]
    assert np.median(rel) < 0.01


def test_remap_depth_drops_edges_and_keeps_slanted_planes():
    src = camera.Pinhole(40, 30, 30.0, 30.0, 19.5, 14.5)
    K = np.array([[30.0, 0, 19.2], [0, 30.0, 14.1], [0, 0, 1]])  # a sub-pixel shift: rays fall between pixels
    maps = camera.undistortion_maps(src, K, 40, 30)
    u, v = np.meshgrid(np.arange(40.0), np.arange(30.0))
    plane = 1.0 / (0.2 + 0.004 * u + 0.002 * v)  # a slanted plane: 1/z affine in pixels
    out = camera.remap_depth(plane.astype(np.float32), maps)
    assert (out[1:-1, 1:-1] > 0).all()
    assert np.isin(out[out > 0], plane.astype(np.float32)).all()  # never interpolated
    step = np.where(u < 20, 2.0, 10.0).astype(np.float32)  # an occlusion edge
    out = camera.remap_depth(step, maps)
    assert (out[:, 19] == 0).all() and (out[:, 17] == 2.0).all() and (out[:, 22] == 10.0).all()
    holes = step.copy()
    holes[10, 10] = 0
    assert camera.remap_depth(holes, maps)[10, 10] == 0 and camera.remap_depth(holes, maps)[10, 11] == 0
