"""Initial constant depth: sparse depth range, hint, MVSNet depth line, optical-axes point."""
import dataclasses
import os

import cv2
import numpy as np
import pytest

from dels_blender.core.errors import DelsError
from dels_blender.core.initial_depth import axes_closest_point, baseline, initial_depth, start_depth
from dels_blender.core.io.colmap import read_colmap
from dels_blender.core.scene import Scene, View

TEMPLE_BOX = (np.array([-0.073568, 0.021728, -0.012445]), np.array([0.028855, 0.181892, 0.062736]))


def _load(shared_data, name):
    root = shared_data(name)
    return root, read_colmap(os.path.join(root, "sparse"), os.path.join(root, "images"))


def _strip_points(scene):
    return Scene([dataclasses.replace(v, points3D=np.zeros((0, 3)),
                                      point_ids=np.zeros(0, np.int64)) for v in scene.views])


def _gt(root, view):
    g = cv2.imread(os.path.join(root, "depth_gt", view.name), cv2.IMREAD_UNCHANGED)
    g = g.astype(np.float64) / 1000.0
    return g[g > 0]


def test_sun3d_mean_of_sparse_range(shared_data):
    root, scene = _load(shared_data, "sun3d_room")
    for v in scene.views[::5]:
        d = v.point_depths()
        assert len(d) and np.all(d > 0)
        z, source = start_depth(v, scene, depth_hint=100.0)   # points win over the hint
        assert z == pytest.approx(0.5 * (d.min() + d.max())) and source == "sparse points"
        g = _gt(root, v)
        assert g.min() <= z <= g.max()


def test_points_behind_the_camera_are_ignored(shared_data):
    _, scene = _load(shared_data, "sun3d_room")
    v = scene.views[0]
    d = v.point_depths()
    behind = v.projection_center() - 3.0 * v.viewing_direction()
    w = dataclasses.replace(v, points3D=np.vstack([v.points3D, behind]),
                            point_ids=np.r_[v.point_ids, 10 ** 9])
    assert initial_depth(w, scene) == pytest.approx(0.5 * (d.min() + d.max()))


def test_temple_cameras_only(shared_data):
    _, scene = _load(shared_data, "middlebury_temple_ring")
    centre = 0.5 * (TEMPLE_BOX[0] + TEMPLE_BOX[1])
    X = axes_closest_point(scene.views)
    assert np.all(X > TEMPLE_BOX[0] - 0.02) and np.all(X < TEMPLE_BOX[1] + 0.02)
    for v in scene.views:
        z = initial_depth(v, scene)
        assert abs(z - 0.56) < 0.3 * 0.56
        assert z == pytest.approx((v.R @ centre + v.t)[2], rel=0.05)
    assert initial_depth(scene.views[0], scene, depth_hint=0.7) == 0.7


def test_sun3d_without_points_uses_the_axes_point(shared_data):
    root, scene = _load(shared_data, "sun3d_room")
    bare = _strip_points(scene)
    for v in bare.views[::5]:
        z = initial_depth(v, bare)
        g = _gt(root, v)
        assert g.min() <= z <= g.max()
        assert 0.7 < z / np.median(g) < 1.6


def test_hint_and_depth_range():
    v = View(name="a", K=np.eye(3), cam_from_world=np.eye(4), width=8, height=8,
             depth_range=(425.0, 935.0))
    scene = Scene([v])
    assert start_depth(v, scene) == (680.0, "depth range")
    assert initial_depth(v, scene, depth_hint=500.0) == 500.0
    with pytest.raises(DelsError, match="positive"):
        initial_depth(dataclasses.replace(v, depth_range=None), scene, depth_hint=-1.0)
    with pytest.raises(DelsError, match="single camera"):
        initial_depth(dataclasses.replace(v, depth_range=None), scene)


def _cam(centre, direction, name):
    z = np.asarray(direction, float)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ np.asarray(centre, float)
    return View(name=name, K=np.eye(3), cam_from_world=T, width=8, height=8)


def test_parallel_or_diverging_axes_start_at_ten_baselines(caplog):
    # a sideways row of cameras: the axes never meet, so the start is 10 x the median distance to the
    # nearest cameras (here 0.5 and 1.0 from c0.0: 7.5), with a warning that says so
    parallel = Scene([_cam([x, 0, 0], [0, 0, 1], f"c{x}") for x in (0.0, 0.5, 1.0)])
    with pytest.raises(DelsError, match="parallel"):
        axes_closest_point(parallel.views)
    with caplog.at_level("WARNING", logger="dels_blender"):
        assert start_depth(parallel.views[0], parallel) == (pytest.approx(7.5), "baseline")
    assert "parallel" in caplog.text and "depth hint" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="dels_blender"):
        assert initial_depth(parallel.views[1], parallel, warn=False) == pytest.approx(5.0)
    assert caplog.text == ""
    assert start_depth(parallel.views[0], parallel, depth_hint=3.0) == (3.0, "depth hint")
    # the axes meet at (0, 0, -1): behind camera a, 1.41 in front of camera b
    a = _cam([0, 0, 0], [0, 0, 1], "a")
    b = _cam([1, 0, 0], [-1, 0, -1], "b")
    scene = Scene([a, b])
    np.testing.assert_allclose(axes_closest_point(scene.views), [0, 0, -1], atol=1e-12)
    with caplog.at_level("WARNING", logger="dels_blender"):
        assert initial_depth(a, scene) == pytest.approx(10.0)
    assert "behind" in caplog.text
    assert start_depth(b, scene) == (pytest.approx(np.sqrt(2)), "camera axes")
    # cameras turning about one centre see no parallax: no depth to start from
    turning = Scene([_cam([0, 0, 0], d, f"t{i}") for i, d in enumerate(([0, 0, 1], [0.01, 0, 1], [0, 0.01, 1]))])
    with pytest.raises(DelsError, match="share one centre"):
        initial_depth(turning.views[0], turning)


def test_the_pipeline_reconstructs_a_sideways_row_of_cameras_without_sparse_points():
    """Validation scene 9 (parallel axes, no sparse points) was refused before session 38. It now starts at the
    baseline guess and reconstructs (at 640x480 as well as from the true median depth: MODEL.md, Session 38)."""
    from dels_blender.core.config import DelsConfig, FusionOptions
    from dels_blender.core.pipeline import reconstruct
    from dels_blender.core.weights_io import load_weights
    from training.evaluate import validation_scenes
    scene, gts = next(validation_scenes(1, 160, 120, first=9))
    (r, gt), = gts.items()
    with pytest.raises(DelsError, match="parallel"):
        axes_closest_point(scene.views)
    cfg = DelsConfig(num_sources=4, max_size=0, device="cpu", refs=[r], threads=2, refine_cameras="off",
                     fusion=FusionOptions(beta=0.0, fuse_all=False))
    res = reconstruct(scene, cfg, model=load_weights(None, "cpu"))
    assert res.summary["initial_depth"][r] == pytest.approx(10 * baseline(scene.view(r), scene))
    assert res.summary["initial_depth_source"] == {r: "baseline"}
    d = res.views[0].depth
    assert np.mean((d > 0) & (np.abs(d - gt) <= 0.05 * gt)) > 0.3
