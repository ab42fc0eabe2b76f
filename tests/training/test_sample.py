"""The bundled sample scene (dels_blender/samples/synth_room) is what training/make_sample.py
writes: a valid COLMAP model with its photos and exact depth, small, reproducible."""
import os

import cv2
import numpy as np

from training import make_sample

SAMPLE = make_sample.DEFAULT_OUT


def _lines(path):
    """Each data line of a COLMAP text file as (its words, its numbers)."""
    out = []
    for line in open(path):
        if not line.strip() or line.startswith("#"):
            continue
        words, nums = [], []
        for tok in line.split():
            try:
                nums.append(float(tok))
            except ValueError:
                words.append(tok)
        out.append((words, nums))
    return out


def test_the_sample_is_small_and_readable():
    from dels_blender.core.io.colmap import read_colmap
    files = [os.path.join(r, f) for r, _, fs in os.walk(SAMPLE) for f in fs]
    assert sum(os.path.getsize(f) for f in files) < 3e6
    scene = read_colmap(os.path.join(SAMPLE, "sparse"), os.path.join(SAMPLE, "images"))
    names = [v.name for v in scene.views]
    assert names == [f"view_{i:03d}.png" for i in range(make_sample.VIEWS)]
    gt = np.load(os.path.join(SAMPLE, "depth_gt.npz"))
    assert list(gt["names"]) == names and gt["depth"].dtype == np.float16
    assert gt["depth"].shape == (make_sample.VIEWS, make_sample.HEIGHT, make_sample.WIDTH)
    assert (gt["depth"] > 0).all()
    for v, depth in zip(scene.views, gt["depth"].astype(np.float32)):
        assert (v.width, v.height) == (make_sample.WIDTH, make_sample.HEIGHT)
        assert len(v.points3D) > 50
        # the sparse points lie on the ground-truth surface of the views that see them
        x = v.points3D @ v.cam_from_world[:3, :3].T + v.cam_from_world[:3, 3]
        uv = x[:, :2] / x[:, 2:] * [v.K[0, 0], v.K[1, 1]] + v.K[:2, 2]
        z = depth[np.clip(uv[:, 1].astype(int), 0, v.height - 1), np.clip(uv[:, 0].astype(int), 0, v.width - 1)]
        assert np.median(np.abs(z - x[:, 2]) / x[:, 2]) < 0.01


def test_make_sample_regenerates_it(tmp_path):
    out = make_sample.make_sample(str(tmp_path / "s"))
    assert sorted(os.listdir(out)) == ["depth_gt.npz", "images", "sparse"]
    for f in ("cameras.txt", "images.txt", "points3D.txt"):
        a, b = _lines(os.path.join(SAMPLE, "sparse", f)), _lines(os.path.join(out, "sparse", f))
        assert len(a) == len(b), f
        for (wa, na), (wb, nb) in zip(a, b):
            assert wa == wb and len(na) == len(nb), f
            assert np.allclose(na, nb, rtol=1e-6, atol=1e-6), f
    for name in sorted(os.listdir(os.path.join(SAMPLE, "images"))):
        a = cv2.imread(os.path.join(SAMPLE, "images", name)).astype(int)
        b = cv2.imread(os.path.join(out, "images", name)).astype(int)
        assert np.abs(a - b).mean() < 0.5, name
    a, b = np.load(os.path.join(SAMPLE, "depth_gt.npz")), np.load(os.path.join(out, "depth_gt.npz"))
    assert list(a["names"]) == list(b["names"])
    assert np.allclose(a["depth"].astype(np.float32), b["depth"].astype(np.float32), rtol=1e-3)
