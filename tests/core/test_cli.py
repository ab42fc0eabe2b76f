"""The core CLI end to end on a generated scene, and each bad input."""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from dels_blender.core.models import DelsNet
from dels_blender.core.outputs import read_ply
from dels_blender.core.weights_io import save_weights

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    from training.synth import make_scene, write_scene_colmap
    d = str(tmp_path_factory.mktemp("scene"))
    write_scene_colmap(make_scene(3, num_views=3, width=96, height=64), d, num_points=150)
    return d


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    torch.manual_seed(0)
    p = str(tmp_path_factory.mktemp("w") / "random.safetensors")
    save_weights(DelsNet(), p)
    return p


def cli(*args):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "dels_blender.core", "reconstruct", *args, "--quiet"],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)


def test_reconstruct_end_to_end(scene_dir, weights, tmp_path):
    out = str(tmp_path / "out")
    r = cli("--colmap", os.path.join(scene_dir, "sparse"), "--images", os.path.join(scene_dir, "images"),
            "--out", out, "--num-sources", "2", "--weights", weights, "--beta", "0")
    assert r.returncode == 0, r.stderr
    names = sorted(os.listdir(os.path.join(scene_dir, "images")))
    for n in names:
        stem = os.path.splitext(n)[0]
        d = np.load(os.path.join(out, "depth", stem + ".npy"))
        c = np.load(os.path.join(out, "confidence", stem + ".npy"))
        assert d.dtype == np.float32 and d.shape == (64, 96) and c.shape == d.shape
        assert (d >= 0).all() and (d > 0).any()
        for kind in ("depth", "confidence"):
            assert os.path.getsize(os.path.join(out, "preview", f"{stem}_{kind}.png")) > 100
    s = json.load(open(os.path.join(out, "summary.json")))
    assert set(s["seconds_per_view"]) == set(names) and s["peak_rss_gb"] > 0
    pc = read_ply(os.path.join(out, "fused.ply"))
    assert len(pc) == s["fused_points"]


def test_refs_option_limits_the_references(scene_dir, weights, tmp_path):
    out = str(tmp_path / "out")
    names = sorted(os.listdir(os.path.join(scene_dir, "images")))
    r = cli("--colmap", os.path.join(scene_dir, "sparse"), "--images", os.path.join(scene_dir, "images"),
            "--out", out, "--refs", names[1], "--num-sources", "1", "--weights", weights)
    assert r.returncode == 0, r.stderr
    assert os.listdir(os.path.join(out, "depth")) == [os.path.splitext(names[1])[0] + ".npy"]


def test_no_subpartition_no_refiner_and_paper_fusion_reach_the_job(scene_dir, weights, tmp_path):
    """--no-subpartition, --no-refiner, --no-second-search and --no-multiview reach the search, --paper-fusion, --no-propagation,
    --no-plane-fill, --no-smoothing, --no-weak-fill, --no-edge-select and --no-cross-view the fusion (the summary records the configuration the job ran)."""
    names = sorted(os.listdir(os.path.join(scene_dir, "images")))
    search, fusion = {}, {}
    for flag in ((), ("--no-subpartition",), ("--no-refiner",), ("--paper-fusion",), ("--no-propagation",),
                 ("--no-plane-fill",), ("--no-smoothing",), ("--no-second-search",),
                 ("--no-multiview",), ("--no-weak-fill",), ("--no-edge-select",), ("--no-cross-view",)):
        out = str(tmp_path / f"out{'_'.join(flag)}")
        r = cli("--colmap", os.path.join(scene_dir, "sparse"), "--images", os.path.join(scene_dir, "images"),
                "--out", out, "--refs", names[0], "--num-sources", "1", "--weights", weights, "--no-fuse", *flag)
        assert r.returncode == 0, r.stderr
        cfg = json.load(open(os.path.join(out, "summary.json")))["config"]
        search[flag], fusion[flag] = cfg["search"], cfg["fusion"]
    assert search[()]["subpartition"] is True and search[("--no-subpartition",)]["subpartition"] is False
    assert fusion[()]["coherent"] is True and fusion[("--paper-fusion",)]["coherent"] is False
    assert search[("--paper-fusion",)]["subpartition"] is True
    assert search[()]["refiner"] is True and search[("--no-refiner",)]["refiner"] is False
    assert search[("--no-refiner",)]["subpartition"] is True
    assert fusion[()]["propagate"] is True and fusion[("--no-propagation",)]["propagate"] is False
    assert fusion[("--no-propagation",)]["coherent"] is True
    assert fusion[()]["plane_fill"] is True and fusion[("--no-plane-fill",)]["plane_fill"] is False
    assert fusion[("--no-plane-fill",)]["propagate"] is True
    assert fusion[()]["smooth"] is True and fusion[("--no-smoothing",)]["smooth"] is False
    assert fusion[("--no-smoothing",)]["plane_fill"] is True
    assert search[()]["second_search"] is True and search[("--no-second-search",)]["second_search"] is False
    assert search[("--no-second-search",)]["refiner"] is True
    assert search[()]["multiview"] is True and search[("--no-multiview",)]["multiview"] is False
    assert search[("--no-multiview",)]["second_search"] is True
    assert fusion[()]["cross_view"] is True and fusion[("--no-cross-view",)]["cross_view"] is False
    assert fusion[("--no-cross-view",)]["smooth"] is True
    assert fusion[()]["weak_fill"] is True and fusion[("--no-weak-fill",)]["weak_fill"] is False
    assert fusion[("--no-weak-fill",)]["smooth"] is True
    assert fusion[()]["edge_select"] is True and fusion[("--no-edge-select",)]["edge_select"] is False
    assert fusion[("--no-edge-select",)]["weak_fill"] is True


def test_refine_cameras_writes_the_refined_model(weights, tmp_path):
    """--refine-cameras reaches the job: the summary reports it and OUT/refined_cameras/ reads back."""
    from dels_blender.core.io import read_colmap
    sample = os.path.join(ROOT, "dels_blender", "samples", "synth_room")
    out = str(tmp_path / "out")
    r = cli("--colmap", os.path.join(sample, "sparse"), "--images", os.path.join(sample, "images"),
            "--out", out, "--refs", "view_001.png", "--num-sources", "1", "--weights", weights, "--no-fuse",
            "--refine-cameras")
    assert r.returncode == 0, r.stderr
    s = json.load(open(os.path.join(out, "summary.json")))
    # with --refs only the views the job uses are refined: the reference and its two best sources
    # (two at least, even for one source: COLMAP triangulates no track of two views alone)
    assert s["config"]["refine_cameras"] == "on" and len(s["camera_refinement"]["refined"]) == 3
    back = read_colmap(os.path.join(out, "refined_cameras"), os.path.join(sample, "images"))
    assert "view_001.png" in back.names() and len(back.names()) == 3
    assert set(s["sources"]["view_001.png"]) < set(back.names())


def _bad(r, text):
    assert r.returncode != 0
    lines = [l for l in r.stderr.strip().splitlines() if l.startswith("error:")]
    assert len(lines) == 1 and text in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_bad_inputs_fail_with_one_line_and_keep_earlier_outputs(scene_dir, weights, tmp_path):
    out = tmp_path / "out"
    (out / "depth").mkdir(parents=True)
    keep = out / "depth" / "earlier.npy"
    np.save(keep, np.ones(3))
    before = keep.read_bytes()
    sparse, images = os.path.join(scene_dir, "sparse"), os.path.join(scene_dir, "images")

    # missing image
    img2 = tmp_path / "images"
    shutil.copytree(images, img2)
    os.remove(img2 / sorted(os.listdir(img2))[0])
    _bad(cli("--colmap", sparse, "--images", str(img2), "--out", str(out), "--weights", weights), "not found")
    # empty model
    empty = tmp_path / "empty"
    empty.mkdir()
    for f in ("cameras.txt", "images.txt", "points3D.txt"):
        (empty / f).write_text("# empty\n")
    _bad(cli("--colmap", str(empty), "--images", images, "--out", str(out), "--weights", weights), "")
    # unknown camera model
    odd = tmp_path / "odd"
    shutil.copytree(sparse, odd)
    cams = (odd / "cameras.txt").read_text().replace("PINHOLE", "FISHEYE_WHATEVER")
    (odd / "cameras.txt").write_text(cams)
    _bad(cli("--colmap", str(odd), "--images", images, "--out", str(out), "--weights", weights), "")
    # corrupt weights
    bad_w = tmp_path / "bad.safetensors"
    bad_w.write_bytes(b"not a weights file")
    _bad(cli("--colmap", sparse, "--images", images, "--out", str(out), "--weights", str(bad_w)), "weights")
    # photos too small and plain for camera refinement to match
    _bad(cli("--colmap", sparse, "--images", images, "--out", str(out), "--weights", weights, "--refine-cameras"),
         "camera refinement failed")
    # unknown reference
    _bad(cli("--colmap", sparse, "--images", images, "--out", str(out), "--weights", weights, "--refs", "nope.png"),
         "nope.png")
    assert keep.read_bytes() == before
    assert os.listdir(out / "depth") == ["earlier.npy"]
