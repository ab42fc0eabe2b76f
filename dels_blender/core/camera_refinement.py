"""Refine the given cameras against the photos before depth estimation (an optional step).

DELS-MVS searches along epipolar lines, so a pose that disagrees with the pixels moves the line
off the true match: on the synthetic split a 4 px camera error halves the share of depths within
2 % (MODEL.md, Session 4). Poses from a tracker, a phone or another program are often that far off
(sun3d_room's: 7 px median between its pairs' SIFT matches and where its depth sensor maps them).
This step re-estimates them from the photos with pycolmap, keeping the given intrinsics:

1. SIFT features of every view, matching with geometric verification: every pair up to
   MAX_EXHAUSTIVE views, above that each view with the MATCH_NEIGHBOURS views whose frusta overlap
   its own most under the given poses (`matching_pairs`), so the cost grows with n, not n²;
2. triangulation of the matches with the given poses (tolerant: the poses are off), bundle
   adjustment of poses and points (Cauchy loss, intrinsics fixed, a weak Gaussian prior holding
   each camera centre near its given place, which also keeps the solve from diverging),
   observations that stay far off dropped; then triangulation again with the adjusted poses, so
   that views the first pass could not use join, and adjustment again;
3. per group of views linked by shared features, one similarity back to the given cameras: the
   rotation that restores their mean given orientation, then the scale and shift that best fit
   their given centres. The centre prior cannot hold the rotation about a line of centres (a
   sweep), and groups that few features link (two separate sweeps of a room) drift apart, so each
   group is brought back on its own.

Views with fewer than `min_observations` triangulated features, or in no group of two, keep their
given pose.

`only_if_off_px` (the pipeline's "auto" mode) first measures how far the verified feature matches lie
from the epipolar lines of the given cameras (`_epipolar_error`, before any triangulation can absorb
part of it) and keeps every pose when that median is within the bound: SIFT's own noise is 0.2-0.5 px
on exact cameras (the bundled sample, the validation renders, Middlebury's calibrated rings), a
quarter of a degree of turn gives 1.1 px at 320×240, sun3d_room's poses 2.1 px.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from .colmap_tasks import CancelWatch, QuietColmap, one_line, require_pycolmap
from .errors import Cancelled, DelsError
from .scene import Scene
from .view_selection import frustum_overlap

log = logging.getLogger(__name__)

MIN_POINTS = 20           # fewer triangulated points than this: nothing to refine against
FILTER_PX = (4.0, 2.0, 2.0)  # reprojection error above which observations are dropped, per round
MIN_TRI_ANGLE = 1.5       # degrees
PRIOR_SIGMA = 0.05        # of the median point depth: a weak hold on the given camera centres
MIN_LINK = 10             # shared triangulated features that put two views in one group
BA_ITERATIONS = 300       # COLMAP's default 100 ends before convergence on 50 views
SEED = 0                  # RANSAC draws random samples (threads still reorder some work)
AUTO_OFF_PX = 1.0         # "auto": refine only when the matches are farther than this from the given lines
MAX_EXHAUSTIVE = 40       # views up to which every pair is matched
MATCH_NEIGHBOURS = 20     # above: views each view is matched with, by frustum overlap


@dataclass
class RefinementReport:
    """What the refinement did; distances in the scene's units, angles in degrees."""

    views: int
    refined: list[str] = field(default_factory=list)   # views whose pose was re-estimated
    kept: list[str] = field(default_factory=list)      # views that kept the given pose
    points: int = 0                                     # triangulated points after the last round
    groups: int = 0                                     # groups of views linked by shared features
    reprojection_before_px: float = 0.0                 # mean, with the given poses
    reprojection_after_px: float = 0.0
    rotation_change_deg: tuple[float, float] = (0.0, 0.0)   # median, max over refined views
    centre_change: tuple[float, float] = (0.0, 0.0)         # median, max over refined views
    epipolar_px: float = float("nan")   # median distance of the matches from the given cameras' epipolar lines
    agree: bool = False                 # only_if_off_px: the given cameras agreed, nothing was refined
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def line(self) -> str:
        if self.agree and not np.isfinite(self.epipolar_px):
            return "cameras kept: too few features match across the photos to check them"
        if self.agree:
            return (f"cameras kept: the photos' matches lie {self.epipolar_px:.2f} px (median) from the given "
                    f"cameras' epipolar lines")
        return (f"cameras refined: {len(self.refined)} of {self.views} views, reprojection "
                f"{self.reprojection_before_px:.2f} -> {self.reprojection_after_px:.2f} px, median "
                f"change {self.rotation_change_deg[0]:.2f} deg / {self.centre_change[0]:.3g} units")


def _stage_images(scene: Scene, folder: str) -> list[str]:
    """One file per view under folder (a link to its photo, else the loaded pixels as PNG)."""
    import cv2
    names = []
    for i, v in enumerate(scene.views):
        src = v.image_path if v.image_path and os.path.isfile(v.image_path) else None
        ext = os.path.splitext(src)[1].lower() if src else ".png"
        name = f"{i:05d}{ext}"
        dst = os.path.join(folder, name)
        if src:
            try:
                os.symlink(os.path.abspath(src), dst)
            except OSError:  # no symlinks (Windows without the privilege)
                shutil.copyfile(src, dst)
        elif v.image is not None:
            if not cv2.imwrite(dst, cv2.cvtColor(np.ascontiguousarray(v.image), cv2.COLOR_RGB2BGR)):
                raise DelsError(f"cannot write a copy of image '{v.name}' for camera refinement")
        else:
            raise DelsError(f"image '{v.name}' has neither a file nor loaded pixels")
        names.append(name)
    return names


def _closest_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _frame_back(given: list[np.ndarray], new: list[np.ndarray]):
    """Similarity x -> s G x + tau that brings the refined cameras back to the given frame.

    given, new: cam_from_world [4, 4] of the same refined views. G makes the mean orientation the
    given one (R_new G^T ≈ R_given); s and tau then fit the centres by least squares."""
    G = _closest_rotation(sum(g[:3, :3].T @ n[:3, :3] for g, n in zip(given, new)))
    cg = np.array([-g[:3, :3].T @ g[:3, 3] for g in given])
    cn = np.array([-n[:3, :3].T @ n[:3, 3] for n in new]) @ G.T
    a, b = cn - cn.mean(0), cg - cg.mean(0)
    den = float((a * a).sum())
    s = float((a * b).sum()) / den if den > 1e-12 * max(float((b * b).sum()), 1e-30) else 1.0
    if not np.isfinite(s) or s <= 0:
        s = 1.0
    return s, G, cg.mean(0) - s * cn.mean(0)


def refine_cameras(scene: Scene, progress: Optional[Callable[[float, str], None]] = None,
                   cancel: Optional[Callable[[], bool]] = None, *, max_image_size: int = 1600,
                   min_observations: int = 30, threads: int = 0, only_if_off_px: Optional[float] = None
                   ) -> tuple[Scene, RefinementReport]:
    """A copy of the scene with poses refined against its photos (intrinsics unchanged), the
    triangulated features as its sparse points, and what changed. With only_if_off_px, the scene
    itself (report.agree) when the given cameras' median epipolar error is within that many pixels.

    Raises DelsError when pycolmap is missing, a view has no pixels, or too few features match
    across the photos; errors.Cancelled when cancel() turns True (the scene is never modified)."""
    pycolmap = require_pycolmap()
    report = progress or (lambda f, m: None)
    n = len(scene.views)
    if n < 2:
        raise DelsError("camera refinement needs at least two views")
    t0 = time.time()
    token = pycolmap.CancellationToken()
    pycolmap.set_random_seed(SEED)

    def check():
        if cancel is not None and cancel():
            raise Cancelled()

    stage = "Refining cameras" if only_if_off_px is None else "Checking cameras"
    work = tempfile.mkdtemp(prefix="dels_refine_")
    try:
        with CancelWatch(cancel, token), QuietColmap(pycolmap):
            img_dir = os.path.join(work, "images")
            os.makedirs(img_dir)
            files = _stage_images(scene, img_dir)
            db_path = os.path.join(work, "database.db")
            try:
                report(0.0, f"{stage}: features of {n} photos")
                reader = pycolmap.ImageReaderOptions()
                reader.camera_model = "PINHOLE"
                extraction = pycolmap.FeatureExtractionOptions()
                extraction.max_image_size = int(max_image_size)
                extraction.num_threads = int(threads) if threads else -1
                pycolmap.extract_features(db_path, img_dir, image_names=files,
                                          camera_mode=pycolmap.CameraMode.PER_IMAGE,
                                          reader_options=reader, extraction_options=extraction,
                                          cancellation_token=token)
                check()
                given, view_of = _given_reconstruction(pycolmap, db_path, scene, files)
                pairs = matching_pairs(scene)
                if pairs is None:
                    report(0.35, f"{stage}: matching {n * (n - 1) // 2} pairs")
                    pycolmap.match_exhaustive(db_path, cancellation_token=token)
                else:
                    report(0.35, f"{stage}: matching {len(pairs)} overlapping pairs")
                    listing = os.path.join(work, "pairs.txt")
                    with open(listing, "w") as f:
                        f.writelines(f"{files[i]} {files[j]}\n" for i, j in pairs)
                    pycolmap.match_image_pairs(db_path, pairing_options=pycolmap.ImportedPairingOptions(
                        match_list_path=listing), cancellation_token=token)
            except Cancelled:
                raise
            except DelsError:
                raise
            except Exception as e:
                check()
                raise DelsError(f"camera refinement failed: {one_line(e)}") from None
            check()
            epipolar = _epipolar_error(pycolmap, db_path, given, max_image_size)
            if only_if_off_px is not None and not epipolar > only_if_off_px:   # NaN: nothing matched
                out = scene, RefinementReport(views=n, kept=scene.names(), epipolar_px=round(epipolar, 4),
                                              agree=True)
            else:
                out = _adjust(pycolmap, given, scene, view_of, db_path, img_dir, work, token, report,
                              check, min_observations)
                out[1].epipolar_px = round(epipolar, 4)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    refined_scene, rep = out
    rep.seconds = round(time.time() - t0, 3)
    log.info("%s (%.1f s)", rep.line(), rep.seconds)
    report(1.0, "Checking cameras: kept" if rep.agree else "Refining cameras: done")
    return refined_scene, rep


def matching_pairs(scene: Scene, max_exhaustive: Optional[int] = None,
                   neighbours: Optional[int] = None) -> Optional[list[tuple[int, int]]]:
    """None (match every pair) for up to max_exhaustive views (default MAX_EXHAUSTIVE); above, the
    pairs (i, j), i < j, of view indices that link each view with the `neighbours` (default
    MATCH_NEIGHBOURS) views sharing most of its frustum under the given poses
    (`view_selection.frustum_overlap`, in either direction; ties go to the nearer centre)."""
    max_exhaustive = MAX_EXHAUSTIVE if max_exhaustive is None else max_exhaustive
    neighbours = MATCH_NEIGHBOURS if neighbours is None else neighbours
    n = len(scene.views)
    if n <= max_exhaustive:
        return None
    overlap = np.stack([frustum_overlap(scene, v) for v in scene.views])
    overlap = np.maximum(overlap, overlap.T)
    centres = np.stack([v.projection_center() for v in scene.views])
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    pairs = set()
    for i in range(n):
        order = [j for j in np.lexsort((dist[i], -overlap[i])) if j != i][:neighbours]
        pairs.update((min(i, j), max(i, j)) for j in order)
    return sorted((int(i), int(j)) for i, j in pairs)


def _pose(rec, iid: int) -> np.ndarray:
    """cam_from_world [4, 4] of image iid of a pycolmap reconstruction."""
    T = np.eye(4)
    T[:3, :] = np.asarray(rec.images[iid].cam_from_world().matrix(), dtype=np.float64)
    return T


def _given_reconstruction(pycolmap, db_path: str, scene: Scene, files: list[str]):
    """Put the given K (scaled to the file's size) into the database's cameras, and build the
    reconstruction of the given poses under the database's ids, without points.
    Returns (reconstruction, {image id: view index})."""
    db = pycolmap.Database.open(db_path)
    try:
        by_name = {im.name: im for im in db.read_all_images()}
        rec = pycolmap.Reconstruction()
        for v, f in zip(scene.views, files):
            if f not in by_name:
                raise DelsError(f"camera refinement could not read image '{v.name}'")
            cam = db.read_camera(by_name[f].camera_id)
            sx, sy = cam.width / float(v.width), cam.height / float(v.height)
            K = np.asarray(v.K, dtype=np.float64)
            cam.params = [K[0, 0] * sx, K[1, 1] * sy, K[0, 2] * sx, K[1, 2] * sy]
            db.update_camera(cam)
            rec.add_camera(cam)
        for rig in db.read_all_rigs():  # pycolmap wants a rig's cameras before the rig
            rec.add_rig(rig)
        frames = {f.frame_id: f for f in db.read_all_frames()}
        view_of = {}
        for i, (v, f) in enumerate(zip(scene.views, files)):
            im = by_name[f]
            frame = frames[im.frame_id]
            # one camera per rig and frame (PER_IMAGE extraction): rig_from_world is cam_from_world
            frame.rig_from_world = pycolmap.Rigid3d(np.asarray(v.cam_from_world, dtype=np.float64)[:3, :])
            rec.add_frame(frame)
            rec.add_image(im)
            rec.register_frame(frame.frame_id)
            view_of[im.image_id] = i
        return rec, view_of
    finally:
        db.close()


def _epipolar_error(pycolmap, db_path: str, rec, max_image_size: int) -> float:
    """Median distance (symmetric) of the verified feature matches from the epipolar lines that
    the given cameras (rec, without points) draw: how far the poses are from the pixels, before
    any triangulation could absorb part of it. In pixels of the images as SIFT saw them (at most
    max_image_size), where its own noise lives, whatever the photos' size. NaN when nothing matched."""
    db = pycolmap.Database.open(db_path)
    try:
        pair_ids, geometries = db.read_two_view_geometries()
        keypoints: dict[int, np.ndarray] = {}

        def points(iid):
            if iid not in keypoints:
                keypoints[iid] = np.asarray(db.read_keypoints(iid), dtype=np.float64)[:, :2]
            return keypoints[iid]
        dists = []
        for pid, g in zip(pair_ids, geometries):
            m = np.asarray(g.inlier_matches).reshape(-1, 2)
            i1, i2 = pycolmap.pair_id_to_image_pair(pid)
            if len(m) == 0 or i1 not in rec.images or i2 not in rec.images:
                continue
            T1, T2 = _pose(rec, i1), _pose(rec, i2)
            K1, K2 = (np.asarray(rec.cameras[rec.images[i].camera_id].calibration_matrix()) for i in (i1, i2))
            rel = T2 @ np.linalg.inv(T1)
            t = rel[:3, 3]
            tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
            F = np.linalg.inv(K2).T @ tx @ rel[:3, :3] @ np.linalg.inv(K1)
            x1 = np.c_[points(i1)[m[:, 0]], np.ones(len(m))]
            x2 = np.c_[points(i2)[m[:, 1]], np.ones(len(m))]
            l2, l1 = x1 @ F.T, x2 @ F
            r = np.abs(np.sum(x2 * l2, axis=1))
            with np.errstate(divide="ignore", invalid="ignore"):
                d = 0.5 * (r / np.hypot(l2[:, 0], l2[:, 1]) + r / np.hypot(l1[:, 0], l1[:, 1]))
            cam = rec.cameras[rec.images[i1].camera_id]
            dists.append(d[np.isfinite(d)] * min(1.0, max_image_size / max(cam.width, cam.height)))
        return float(np.median(np.concatenate(dists))) if dists and sum(map(len, dists)) else float("nan")
    finally:
        db.close()


def _triangulation_options(pycolmap, tolerant: bool):
    """COLMAP's triangulation options; tolerant ones for the first pass, where the given poses
    can be several pixels off and the defaults (2 degrees, 4 px) would drop their observations."""
    o = pycolmap.IncrementalPipelineOptions()
    if tolerant:
        t = o.triangulation
        t.create_max_angle_error = t.continue_max_angle_error = 6.0
        t.merge_max_reproj_error = t.complete_max_reproj_error = 12.0
        t.re_max_angle_error = 10.0
        o.mapper.filter_max_reproj_error = 12.0
    return o


def _triangulate(pycolmap, rec, db_path, img_dir, work, token, check, tolerant: bool):
    out = os.path.join(work, "triangulated")
    os.makedirs(out, exist_ok=True)
    try:
        return pycolmap.triangulate_points(rec, db_path, img_dir, out, clear_points=True,
                                           options=_triangulation_options(pycolmap, tolerant),
                                           cancellation_token=token)
    except Exception as e:
        check()  # a cancelled token surfaces as an exception
        raise DelsError(f"camera refinement failed: {one_line(e)}") from None


def _bundle(pycolmap, rec, priors, kept_ids, filters, report, check, at: float, span: float):
    """Bundle adjustment rounds with the centre priors (kept views left out, so unchanged);
    observations above filters[r] px dropped after round r. Returns the reconstruction: `rec`
    adjusted, or the last state before a round that lost most points (a diverged solve)."""
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.solver_options.max_num_iterations = BA_ITERATIONS
    for r, px in enumerate(filters):
        check()
        report(at + span * r / len(filters), "Refining cameras: bundle adjustment")
        config = pycolmap.BundleAdjustmentConfig()
        for iid in rec.images:
            if iid not in kept_ids:
                config.add_image(iid)
        for cid in rec.cameras:
            config.set_constant_cam_intrinsics(cid)
        last = pycolmap.Reconstruction(rec)
        used = [priors[iid] for iid in rec.images if iid not in kept_ids]
        pycolmap.create_pose_prior_bundle_adjuster(options, pycolmap.PosePriorBundleAdjustmentOptions(),
                                                   config, used, rec).solve()
        rec.update_point_3d_errors()
        pycolmap.ObservationManager(rec).filter_all_points3D(px, MIN_TRI_ANGLE)
        if rec.num_points3D() < max(MIN_POINTS, last.num_points3D() // 2):
            log.warning("camera refinement: bundle adjustment round %d lost most points; "
                        "keeping the state before it", r + 1)
            return last
    return rec


def _groups(rec, ids) -> list[list[int]]:
    """Views (image ids) linked, directly or through others, by MIN_LINK shared points."""
    ids = set(ids)
    shared: dict[tuple[int, int], int] = {}
    for p in rec.points3D.values():
        seen = sorted({el.image_id for el in p.track.elements if el.image_id in ids})
        for a in range(len(seen)):
            for b in range(a + 1, len(seen)):
                shared[(seen[a], seen[b])] = shared.get((seen[a], seen[b]), 0) + 1
    parent = {i: i for i in ids}

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i
    for (a, b), k in shared.items():
        if k >= MIN_LINK:
            parent[root(a)] = root(b)
    groups: dict[int, list[int]] = {}
    for i in sorted(ids):
        groups.setdefault(root(i), []).append(i)
    return list(groups.values())


def _weak_views(rec, min_observations: int) -> set:
    """Views with too few triangulated features to refine; refuses when fewer than two are left."""
    weak = {iid for iid, im in rec.images.items() if im.num_points3D < min_observations}
    if len(rec.images) - len(weak) < 2:
        raise DelsError(f"camera refinement failed: fewer than two views have {min_observations} "
                        "matched features; reconstruct without refining the cameras")
    return weak


def _adjust(pycolmap, given, scene: Scene, view_of: dict, db_path, img_dir, work, token, report,
            check, min_observations: int) -> tuple[Scene, RefinementReport]:
    """Triangulate with the given poses, adjust; triangulate again with the adjusted poses (the
    views the first pass could not use join), adjust again; bring the frame back."""
    report(0.6, "Refining cameras: triangulating")
    rec = _triangulate(pycolmap, given, db_path, img_dir, work, token, check, tolerant=True)
    check()
    if rec.num_points3D() < MIN_POINTS:
        raise DelsError(f"camera refinement failed: only {rec.num_points3D()} features match "
                        "across the photos (too little texture or overlap); reconstruct "
                        "without refining the cameras")
    before = float(rec.compute_mean_reprojection_error())
    # weak priors on the given centres (PRIOR_SIGMA x the median point depth) hold each camera's
    # place and the scale; the images decide the shape
    zs = []
    for iid, im in rec.images.items():
        T = np.asarray(scene.views[view_of[iid]].cam_from_world)
        pts = [rec.points3D[p.point3D_id].xyz for p in im.points2D if p.has_point3D()]
        if pts:
            zs.append((np.asarray(pts) @ T[:3, :3].T + T[:3, 3])[:, 2])
    sigma = PRIOR_SIGMA * max(float(np.median(np.concatenate(zs))), 1e-9)
    priors = {iid: pycolmap.PosePrior(corr_data_id=im.data_id,
                                      position=scene.views[view_of[iid]].projection_center(),
                                      position_covariance=np.eye(3) * sigma ** 2,
                                      coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN)
              for iid, im in rec.images.items()}
    kept_ids = _weak_views(rec, min_observations)
    rec = _bundle(pycolmap, rec, priors, kept_ids, FILTER_PX, report, check, 0.65, 0.15)
    report(0.8, "Refining cameras: triangulating again")
    rec = _triangulate(pycolmap, rec, db_path, img_dir, work, token, check, tolerant=False)
    check()
    kept_ids = _weak_views(rec, min_observations)
    rec = _bundle(pycolmap, rec, priors, kept_ids, FILTER_PX[1:], report, check, 0.85, 0.15)

    after = float(rec.compute_mean_reprojection_error())
    # one similarity per group back to the given cameras; a view in no group of two keeps its pose
    groups = [g for g in _groups(rec, [i for i in rec.images if i not in kept_ids]) if len(g) >= 2]
    if not groups:
        raise DelsError(f"camera refinement failed: no two views share {MIN_LINK} matched features; "
                        "reconstruct without refining the cameras")
    group_of = {i: gi for gi, g in enumerate(groups) for i in g}
    sims = []
    new_T: dict[int, np.ndarray] = {}
    for g in groups:
        given_T = [np.asarray(scene.views[view_of[i]].cam_from_world, dtype=np.float64) for i in g]
        adjusted = [_pose(rec, i) for i in g]
        sc, G, tau = _frame_back(given_T, adjusted)
        sims.append((sc, G, tau))
        for i, T in zip(g, adjusted):
            R = T[:3, :3] @ G.T
            new_T[i] = np.eye(4)
            new_T[i][:3, :3], new_T[i][:3, 3] = R, sc * T[:3, 3] - R @ tau
    # a point belongs to the group of the first view in its track (None: a kept view's)
    point_group = {pid: group_of.get(p.track.elements[0].image_id) if p.track.elements else None
                   for pid, p in rec.points3D.items()}
    for pid, gi in point_group.items():
        if gi is not None:
            sc, G, tau = sims[gi]
            rec.points3D[pid].xyz = sc * G @ rec.points3D[pid].xyz + tau
    refined = sorted(new_T, key=view_of.get)
    kept_ids = set(rec.images) - set(new_T)

    views = list(scene.views)
    rot, ctr = [], []
    for iid in refined:
        v = scene.views[view_of[iid]]
        # only points placed in this view's own group's frame
        ids = np.array(sorted({p.point3D_id for p in rec.images[iid].points2D if p.has_point3D()
                               and point_group[p.point3D_id] == group_of[iid]}), dtype=np.int64)
        xyz = np.array([rec.points3D[p].xyz for p in ids], dtype=np.float64).reshape(-1, 3)
        T = new_T[iid]
        rot.append(_angle_deg(T[:3, :3] @ v.R.T))
        ctr.append(float(np.linalg.norm(-T[:3, :3].T @ T[:3, 3] - v.projection_center())))
        views[view_of[iid]] = dataclasses.replace(v, cam_from_world=T, points3D=xyz, point_ids=ids)
    rep = RefinementReport(
        views=len(views), refined=[scene.views[view_of[i]].name for i in refined],
        kept=[scene.views[view_of[i]].name for i in sorted(kept_ids, key=view_of.get)], points=int(rec.num_points3D()),
        reprojection_before_px=round(before, 4), reprojection_after_px=round(after, 4),
        groups=len(groups),
        rotation_change_deg=(round(float(np.median(rot)), 4), round(float(np.max(rot)), 4)),
        centre_change=(float(np.median(ctr)), float(np.max(ctr))))
    return dataclasses.replace(scene, views=views), rep
