"""Camera refinement through real pycolmap on real images: the bundled sample with turned cameras,
sun3d_room's real poses against its depth sensor, and the failure paths."""
import dataclasses
import os

import cv2
import numpy as np
import pytest

from dels_blender.core import camera_refinement
from dels_blender.core.camera_refinement import refine_cameras
from dels_blender.core.errors import Cancelled, DelsError
from dels_blender.core.io import read_colmap
from dels_blender.core.io.images import load_image

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SAMPLE = os.path.join(ROOT, "dels_blender", "samples", "synth_room")


def _sample():
    return read_colmap(os.path.join(SAMPLE, "sparse"), os.path.join(SAMPLE, "images"))


def _angle(R):
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _turned(scene, degrees, seed=0):
    """Every view but the first turned by `degrees` about a random axis through its centre."""
    rng = np.random.default_rng(seed)
    views = []
    for i, v in enumerate(scene.views):
        T = v.cam_from_world.copy()
        if i:
            axis = rng.normal(size=3)
            R = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(degrees))[0]
            c = v.projection_center()
            T[:3, :3] = R @ T[:3, :3]
            T[:3, 3] = -T[:3, :3] @ c
        views.append(dataclasses.replace(v, cam_from_world=T))
    return dataclasses.replace(scene, views=views)


def _relative_errors(scene, truth):
    """Angle (degrees) between each view's rotation relative to the first and the true one."""
    return [_angle((v.R @ scene.views[0].R.T) @ (t.R @ truth.views[0].R.T).T)
            for v, t in zip(scene.views[1:], truth.views[1:])]


def test_turned_cameras_come_back_and_the_frame_stays():
    truth = _sample()
    noisy = _turned(truth, 1.0)
    # half the views as in-memory pixels without a file (as the add-on hands over Blender images)
    views = list(noisy.views)
    for i in (3, 4, 5):
        views[i] = dataclasses.replace(views[i], image=load_image(views[i].image_path), image_path=None)
    noisy = dataclasses.replace(noisy, views=views)
    before = [v.cam_from_world.copy() for v in noisy.views]
    assert min(_relative_errors(noisy, truth)) > 0.99

    refined, rep = refine_cameras(noisy)

    errs = _relative_errors(refined, truth)
    assert max(errs) < 0.4 and np.median(errs) < 0.2, errs
    depth = float(np.median(np.concatenate([v.point_depths() for v in truth.views])))
    # the prior holds the centres: the scene keeps its frame and scale
    for v, t in zip(refined.views, truth.views):
        assert np.linalg.norm(v.projection_center() - t.projection_center()) < 0.02 * depth
    assert rep.refined == truth.names() and rep.kept == [] and rep.points >= 50
    assert rep.reprojection_after_px < 0.6 < rep.reprojection_before_px
    assert 0.5 < rep.rotation_change_deg[0] < 1.5
    # intrinsics, names and pixels are the given ones; sparse points are the triangulated features
    for v, n in zip(refined.views, noisy.views):
        assert v.name == n.name and np.array_equal(v.K, n.K) and (v.width, v.height) == (n.width, n.height)
        assert len(v.points3D) == len(v.point_ids) > 10
        Xc = v.points3D @ v.R.T + v.t
        assert (Xc[:, 2] > 0).all()
    # the input scene is untouched
    assert all(np.array_equal(b, v.cam_from_world) for b, v in zip(before, noisy.views))


def test_exact_cameras_stay_where_they_are():
    truth = _sample()
    refined, rep = refine_cameras(truth)
    # the floor of 163 SIFT points at 320×240: a tenth of a degree, under a pixel
    errs = _relative_errors(refined, truth)
    assert max(errs) < 0.3 and np.median(errs) < 0.12, errs
    assert rep.rotation_change_deg[1] < 0.3


def _sift_misalignment(scene, root, pairs):
    """Median distance (px) between SIFT matches and where the depth sensor's depth maps the
    reference keypoint with the scene's cameras: how well the poses agree with the pixels."""
    sift = cv2.SIFT_create(2000)
    errs = []
    for r, s in pairs:
        vr, vs = scene.view(r), scene.view(s)
        gr = cv2.imread(os.path.join(root, "images", r), cv2.IMREAD_GRAYSCALE)
        gs = cv2.imread(os.path.join(root, "images", s), cv2.IMREAD_GRAYSCALE)
        depth = cv2.imread(os.path.join(root, "depth_gt", r), cv2.IMREAD_UNCHANGED) / 1000.0
        kr, dr = sift.detectAndCompute(gr, None)
        ks, ds = sift.detectAndCompute(gs, None)
        for m, n in cv2.BFMatcher().knnMatch(dr, ds, k=2):
            if m.distance > 0.7 * n.distance:
                continue
            u, v = kr[m.queryIdx].pt  # OpenCV's first pixel centre is at 0: COLMAP's is at 0.5
            z = depth[int(v), int(u)]
            if z <= 0:
                continue
            X = vr.R.T @ (np.linalg.inv(vr.K) @ np.array([u + 0.5, v + 0.5, 1.0]) * z - vr.t)
            p = vs.K @ (vs.R @ X + vs.t)
            errs.append(np.linalg.norm(p[:2] / p[2] - np.array(ks[m.trainIdx].pt) - 0.5))
    return float(np.median(errs))


def test_sun3d_poses_agree_with_the_depth_sensor_after_refinement(shared_data):
    root = shared_data("sun3d_room")
    scene = read_colmap(os.path.join(root, "sparse"), os.path.join(root, "images"))
    # the second fragment's first 12 frames, and pairs of them a few frames apart
    names = sorted(scene.names())[21:33]
    sub = dataclasses.replace(scene, views=[scene.view(n) for n in names], pairs=None)
    pairs = [(names[i], names[i + 3]) for i in range(0, 9, 2)]
    refined, rep = refine_cameras(sub)
    given_px, refined_px = _sift_misalignment(sub, root, pairs), _sift_misalignment(refined, root, pairs)
    # 3.0 px given; refined 1.56-1.82 px over six runs (pycolmap is not bit-reproducible across runs)
    assert given_px > 2.0 and refined_px < 0.7 * given_px, (given_px, refined_px)
    assert len(rep.refined) >= 10


def test_textureless_photos_fail_with_one_line(tmp_path):
    truth = _sample()
    grey = [dataclasses.replace(v, image=np.full((v.height, v.width, 3), 128, np.uint8), image_path=None)
            for v in truth.views]
    with pytest.raises(DelsError) as e:
        refine_cameras(dataclasses.replace(truth, views=grey))
    msg = str(e.value)
    assert msg.startswith("camera refinement failed") and "\n" not in msg


def test_one_view_and_missing_pixels_are_refused():
    truth = _sample()
    with pytest.raises(DelsError, match="at least two views"):
        refine_cameras(dataclasses.replace(truth, views=truth.views[:1]))
    bare = [dataclasses.replace(truth.views[0], image_path=None)] + truth.views[1:]
    with pytest.raises(DelsError, match="neither a file nor loaded pixels"):
        refine_cameras(dataclasses.replace(truth, views=bare))


def test_cancel_stops_it():
    with pytest.raises(Cancelled):
        refine_cameras(_sample(), cancel=lambda: True)


def _ca2(depth, gt):
    import cv2 as _cv
    est = _cv.resize(depth, (gt.shape[1], gt.shape[0]), interpolation=_cv.INTER_NEAREST)
    V = gt > 0
    return float(((est > 0) & (np.abs(est - gt) < 0.02 * gt) & V).sum() / V.sum())


def test_the_pipeline_refines_first_and_the_depth_gains(tmp_path):
    """Turned cameras cost the search its matches; with refine_cameras the pipeline gets them back,
    reports the refinement, spends the first tenth of the progress on it and writes the cameras."""
    from dels_blender.core.config import DelsConfig, FusionOptions
    from dels_blender.core.outputs import write_result
    from dels_blender.core.pipeline import reconstruct
    from dels_blender.core.weights_io import load_weights

    truth = _sample()
    noisy = _turned(truth, 1.0, seed=1)
    ref = truth.views[2].name
    z = np.load(os.path.join(SAMPLE, "depth_gt.npz"))
    gt = dict(zip([str(n) for n in z["names"]], z["depth"]))[ref]
    net = load_weights(None, "cpu")
    base = DelsConfig(num_sources=3, device="cpu", refs=[ref], fusion=FusionOptions(fuse_all=False),
                      refine_cameras="off")
    plain = reconstruct(noisy, base, model=net)
    seen = []
    refined = reconstruct(noisy, dataclasses.replace(base, refine_cameras="on"), model=net,
                          progress=lambda f, m: seen.append((f, m)))
    assert plain.summary["camera_refinement"] is None and plain.refined_scene is None
    rep = refined.summary["camera_refinement"]
    # with refs given, only the views the job uses are refined: the reference and its 3 sources
    used = {ref, *refined.views[0].sources}
    assert rep["views"] == 4 and set(rep["refined"]) == used, rep
    assert {v.name for v in refined.refined_scene.views} == used
    assert rep["reprojection_after_px"] < rep["reprojection_before_px"]
    exact = _ca2(reconstruct(truth, base, model=net).views[0].depth, gt)
    got, lost = _ca2(refined.views[0].depth, gt), _ca2(plain.views[0].depth, gt)
    assert got > lost + 0.2 and got > exact - 0.05, (got, lost, exact)
    assert seen[0][1].startswith("Refining cameras") and seen[-1][0] == 1.0
    fracs = [f for f, _ in seen]
    assert fracs == sorted(fracs)
    assert max(f for f, m in seen if m.startswith("Refining cameras")) <= 0.1 + 1e-9
    # the refined cameras are written as a COLMAP model that reads back
    write_result(refined, str(tmp_path))
    back = read_colmap(str(tmp_path / "refined_cameras"), os.path.join(SAMPLE, "images"))
    for v in refined.refined_scene.views:
        np.testing.assert_allclose(back.view(v.name).cam_from_world, v.cam_from_world, atol=1e-9)
    assert not os.path.exists(str(tmp_path / "out_plain" / "refined_cameras"))
    # without refs every view is a reference, and every view is refined
    every = reconstruct(noisy, dataclasses.replace(base, refs=None, max_size=160, refine_cameras="on"), model=net)
    assert len(every.summary["camera_refinement"]["refined"]) == 6


def _corridor(n, spacing=0.5, wall=5.0):
    """n cameras in a row along x, all facing a wall `wall` ahead (about 4 m of it in view each)."""
    from dels_blender.core.scene import Scene, View
    K = np.array([[320.0, 0, 160], [0, 320.0, 120], [0, 0, 1]])
    views = []
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])   # camera z = world y
        T[:3, 3] = -T[:3, :3] @ np.array([i * spacing, 0.0, 0.0])
        views.append(View(f"v{i:03d}.png", K, T, 320, 240, depth_range=(wall, wall)))
    return Scene(views)


def test_matching_pairs_are_every_pair_for_small_scenes_and_overlapping_neighbours_above():
    assert camera_refinement.matching_pairs(_corridor(camera_refinement.MAX_EXHAUSTIVE)) is None
    n, k = 60, 6
    pairs = camera_refinement.matching_pairs(_corridor(n), max_exhaustive=40, neighbours=k)
    assert pairs == sorted(set(pairs)) and all(0 <= i < j < n for i, j in pairs)
    # each view is linked with the k views beside it (the only ones that see its part of the wall),
    # nothing farther: k·n/2 .. k·n pairs instead of n(n-1)/2
    assert all(j - i <= k for i, j in pairs)
    for v in range(n):
        assert len({j for i, j in pairs if i == v} | {i for i, j in pairs if j == v}) >= k
    assert len(pairs) < n * k


def test_turned_cameras_come_back_with_overlap_matching(monkeypatch):
    # the path large scenes take (a pair list for pycolmap), here forced on the 6-view sample
    monkeypatch.setattr(camera_refinement, "MAX_EXHAUSTIVE", 0)
    monkeypatch.setattr(camera_refinement, "MATCH_NEIGHBOURS", 3)
    truth = _sample()
    messages = []
    refined, rep = refine_cameras(_turned(truth, 1.0), progress=lambda f, m: messages.append(m))
    assert any("overlapping pairs" in m for m in messages), messages
    assert not any("matching 15 pairs" in m for m in messages)
    errs = _relative_errors(refined, truth)
    assert rep.refined == truth.names() and max(errs) < 0.4 and np.median(errs) < 0.2, errs


def test_auto_keeps_cameras_that_agree_with_the_photos_and_refines_turned_ones():
    """only_if_off_px (the pipeline's "auto"): the matches' median distance from the given epipolar
    lines decides; exact cameras come back untouched, a turned set is refined as with "on"."""
    truth = _sample()
    seen = []
    same, rep = refine_cameras(truth, only_if_off_px=camera_refinement.AUTO_OFF_PX,
                               progress=lambda f, m: seen.append(m))
    assert seen[0].startswith("Checking cameras") and seen[-1] == "Checking cameras: kept", seen
    assert rep.agree and rep.refined == [] and rep.kept == truth.names()
    assert rep.epipolar_px < 0.7 and same is truth and rep.line().startswith("cameras kept")
    noisy = _turned(truth, 1.0)
    refined, rep = refine_cameras(noisy, only_if_off_px=camera_refinement.AUTO_OFF_PX)
    assert not rep.agree and rep.epipolar_px > 3 and rep.refined == truth.names()
    errs = _relative_errors(refined, truth)
    assert max(errs) < 0.4, errs


def test_the_pipeline_default_checks_the_cameras_and_keeps_good_ones(monkeypatch):
    """DelsConfig's default ("auto") on the sample's exact cameras: checked, kept, nothing written;
    without pycolmap "auto" goes on with the given cameras where "on" stops with one line."""
    import builtins
    from dels_blender.core.config import DelsConfig, FusionOptions
    from dels_blender.core.pipeline import reconstruct
    from dels_blender.core.weights_io import load_weights

    truth = _sample()
    net = load_weights(None, "cpu")
    cfg = DelsConfig(num_sources=2, device="cpu", refs=[truth.views[1].name], max_size=160,
                     fusion=FusionOptions(fuse_all=False))
    assert cfg.refine_cameras == "auto"
    res = reconstruct(truth, cfg, model=net)
    rep = res.summary["camera_refinement"]
    assert rep["agree"] and rep["refined"] == [] and res.refined_scene is None
    real_import = builtins.__import__

    def no_pycolmap(name, *a, **k):
        if name == "pycolmap":
            raise ImportError("No module named 'pycolmap'")
        return real_import(name, *a, **k)
    monkeypatch.setattr(builtins, "__import__", no_pycolmap)
    res = reconstruct(truth, cfg, model=net)
    assert res.summary["camera_refinement"] is None and len(res.views) == 1
    with pytest.raises(DelsError, match="pycolmap"):
        reconstruct(truth, dataclasses.replace(cfg, refine_cameras="on"), model=net)
    with pytest.raises(DelsError, match="unknown camera refinement"):
        reconstruct(truth, dataclasses.replace(cfg, refine_cameras="sometimes"), model=net)


def test_the_check_measures_in_the_pixels_sift_saw():
    """Photos larger than the extraction size: the epipolar distance is measured at the size SIFT
    ran at, where its noise lives (here the 320 px sample extracted at 160 px: 0.3 px there, about
    0.6 px in the photos' pixels), and a half-degree turn still stands out."""
    truth = _sample()
    _, rep = refine_cameras(truth, only_if_off_px=camera_refinement.AUTO_OFF_PX, max_image_size=160)
    assert rep.agree and rep.epipolar_px < 0.45, rep.epipolar_px
    _, rep = refine_cameras(_turned(truth, 0.5), only_if_off_px=camera_refinement.AUTO_OFF_PX, max_image_size=160)
    assert not rep.agree and rep.epipolar_px > 1.1, rep.epipolar_px
