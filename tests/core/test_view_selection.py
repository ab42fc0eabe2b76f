"""Source-view selection: pair lists, MVSNet co-visibility score, geometric fallback."""
import dataclasses
import os
import warnings

import numpy as np
import pytest

from dels_blender.core.errors import DelsError
from dels_blender.core.io.colmap import read_colmap
from dels_blender.core.io.mvsnet import read_pairs_list
from dels_blender.core.scene import Scene, View
from dels_blender.core.view_selection import select_sources, triangulation_score
from .analytic import look_at

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def _look_at(centre, target, name, up=(0, -1, 0)):
    """View at `centre` looking at `target` (OpenCV axes)."""
    T = look_at(centre, target, up)
    return View(name=name, K=K.copy(), cam_from_world=T, width=640, height=480)


def _strip_points(scene):
    return Scene([dataclasses.replace(v, points3D=np.zeros((0, 3)),
                                      point_ids=np.zeros(0, np.int64)) for v in scene.views])


def _load(shared_data, name):
    root = shared_data(name)
    return root, read_colmap(os.path.join(root, "sparse"), os.path.join(root, "images"))


def test_triangulation_score_is_mvsnets():
    np.testing.assert_allclose(triangulation_score([5.0, 4.0, 15.0, 0.0, 25.0]),
                               np.exp([0, -0.5, -0.5, -12.5, -2.0]))


def test_pairs_are_used_when_given(shared_data):
    root, scene = _load(shared_data, "sun3d_room")
    scene.pairs = read_pairs_list(os.path.join(root, "pairs.txt"), scene.names())
    for ref, srcs in scene.pairs.items():
        assert select_sources(scene, ref, 6) == srcs
        assert select_sources(scene, ref, 2) == srcs[:2]


def test_covisibility_agrees_with_the_sets_pairs(shared_data):
    root, scene = _load(shared_data, "sun3d_room")
    pairs = read_pairs_list(os.path.join(root, "pairs.txt"), scene.names())
    overlap = []
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every reference has enough co-visible sources
        for ref, srcs in pairs.items():
            sel = select_sources(scene, ref, 4)
            assert len(sel) == 4 and ref not in sel and sel == select_sources(scene, ref, 4)
            overlap.append(len(set(sel) & set(srcs)))
    assert np.mean(overlap) >= 3.0


def test_covisibility_prefers_five_degrees():
    # points around the origin; sources at 1, 5 and 30 degrees from the reference (seen from
    # the origin); all share every point
    rng = np.random.default_rng(0)
    P = rng.uniform(-0.05, 0.05, size=(50, 3))
    ids = np.arange(50)

    def cam(deg, name):
        a = np.radians(deg)
        v = _look_at([2 * np.sin(a), 0, -2 * np.cos(a)], [0, 0, 0], name)
        return dataclasses.replace(v, points3D=P, point_ids=ids)

    scene = Scene([cam(0, "ref"), cam(30, "s30"), cam(1, "s1"), cam(5, "s5"), cam(-5, "m5")])
    assert select_sources(scene, "ref", 4) == ["s5", "m5", "s30", "s1"]  # tie: scene order
    assert select_sources(scene, "ref", 1) == ["s5"]


def test_geometric_fallback_on_the_temple_ring(shared_data):
    _, scene = _load(shared_data, "middlebury_temple_ring")
    centres = {v.name: v.projection_center() for v in scene.views}
    with pytest.warns(UserWarning, match="templeSR0011.png .same centre"):
        sel = select_sources(scene, "templeSR0001.png", 6)  # 0011 repeats 0001's pose
    assert "templeSR0011.png" not in sel
    for v in scene.views:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sel = select_sources(scene, v.name, 6)
        assert 2 <= len(sel) <= 6 and v.name not in sel
        d = v.viewing_direction()
        for s in sel:
            assert np.linalg.norm(centres[s] - centres[v.name]) > 1e-3
            ang = np.degrees(np.arccos(np.clip(d @ scene.view(s).viewing_direction(), -1, 1)))
            assert ang <= 60.0
        # the two ring neighbours (22.7 degrees away) are the best
        nearest = sorted(
            (np.degrees(np.arccos(np.clip(d @ w.viewing_direction(), -1, 1))), w.name)
            for w in scene.views
            if w is not v and np.linalg.norm(centres[w.name] - centres[v.name]) > 1e-3)[:2]
        assert {n for _, n in nearest} <= set(sel[:3])


def test_geometric_fallback_without_points_on_sun3d(shared_data):
    _, scene = _load(shared_data, "sun3d_room")
    bare = _strip_points(scene)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sel = select_sources(bare, "frame-000940.png", 4)
    assert len(sel) == 4
    ref = bare.view("frame-000940.png")
    for s in sel:  # overlapping: the reference's frustum centre at the initial depth is seen
        assert ref.viewing_direction() @ bare.view(s).viewing_direction() > 0.5


def test_unusable_sources_are_skipped_with_a_warning():
    ref = _look_at([0, 0, -2], [0, 0, 0], "ref")
    twin = _look_at([0, 0, -2], [0.1, 0, 0], "twin")          # same centre
    away = _look_at([0.3, 0, -2], [0.3, 0, -4], "away")       # looks the other way
    good = _look_at([0.3, 0, -2], [0, 0, 0], "good")
    scene = Scene([ref, twin, away, good])
    with pytest.warns(UserWarning, match="twin .same centre"):
        assert select_sources(scene, "ref", 3) == ["good"]
    scene.pairs = {"ref": ["twin", "missing", "away", "good"]}
    with pytest.warns(UserWarning) as rec:
        assert select_sources(scene, "ref", 3) == ["good"]
    msg = str(rec[0].message)
    assert "twin (same centre" in msg and "missing (not in" in msg and "away (no overlap)" in msg
    assert select_sources(scene, "ref", 0) == []
    with pytest.raises(DelsError, match="unknown reference"):
        select_sources(scene, "nope", 3)
