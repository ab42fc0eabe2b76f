"""Plane fill: a textureless region takes the plane its confident surroundings agree on, and nothing else changes."""
import numpy as np

from dels_blender.core.config import FusionOptions
from dels_blender.core.plane_fill import PlaneFillOptions, fill_planes, flat_regions
from .analytic import intrinsics, look_at, plane_depth

H, W = 120, 160
BETA = FusionOptions.beta  # the default β filter, whose dropouts are filled


def slanted_plane():
    K = intrinsics(W, H)
    T = look_at([0.3, -0.5, -4.0], [0.0, 0.0, 0.0])
    return plane_depth(K, T, H, W, np.array([0.2, 0.1, 1.0]) / np.linalg.norm([0.2, 0.1, 1.0]), 0.5)


def textured_frame(rng, border=14):
    """A flat grey photo with a noise-textured frame of `border` px; -> image, mask of the flat interior."""
    image = np.full((H, W, 3), 128, np.uint8)
    frame = np.ones((H, W), bool)
    frame[border:-border, border:-border] = False
    image[frame] = rng.integers(0, 255, (frame.sum(), 3))
    return image, ~frame


def scene(rng, truth):
    """The truth right and confident on the textured frame, wrong and below the β filter inside (what
    the matcher leaves on a textureless surface); four sources with the same evidence, noised by 0.1 %."""
    image, inside = textured_frame(rng)
    depth = np.where(inside, truth * rng.uniform(0.6, 1.6, truth.shape), truth).astype(np.float32)
    conf = np.where(inside, rng.uniform(0.0, BETA, truth.shape), rng.uniform(0.6, 1.0, truth.shape)).astype(np.float32)
    cand = np.stack([depth * rng.normal(1, 0.001, truth.shape) for _ in range(4)]).astype(np.float32)
    return image, inside, depth, conf, cand, np.stack([conf] * 4)


def test_a_textureless_plane_takes_the_plane_of_its_textured_frame():
    rng = np.random.default_rng(0)
    truth = slanted_plane()
    assert truth.min() > 0 and truth.max() / truth.min() > 1.2  # slanted, seen whole
    image, inside, depth, conf, cand, cconf = scene(rng, truth)
    regions = flat_regions(image, PlaneFillOptions.gradient, 500)
    assert len(regions) == 1 and regions[0].sum() > 0.8 * (inside.sum())
    out, out_conf, filled = fill_planes(image, depth, conf, cand, cconf)
    err = np.abs(out - truth) / truth
    flat = regions[0]  # the interior less the few px the blurred frame's gradient reaches
    assert filled > 0.95 * flat.sum()
    assert np.percentile(err[flat], 99) < 0.005 and err[flat].max() < 0.01  # was up to 60 %
    assert (out_conf[flat] >= PlaneFillOptions.support).all()  # passes the β filter
    assert np.array_equal(out[~flat], depth[~flat])  # nothing outside the region moves
    assert np.array_equal(out_conf[~flat], conf[~flat])
    again = fill_planes(image, depth, conf, cand, cconf)
    assert np.array_equal(again[0], out)  # deterministic


def test_kept_depths_inside_stay_and_no_plane_is_made_up():
    assert PlaneFillOptions.replace_below == FusionOptions.beta
    rng = np.random.default_rng(1)
    truth = slanted_plane()
    image, inside, depth, conf, cand, cconf = scene(rng, truth)
    # depths inside the region that the β filter keeps stay, though they disagree with the plane (a small object)
    conf[50:60, 70:80], depth[50:60, 70:80] = 0.9, 2.0
    conf[60:64, 70:80], depth[60:64, 70:80] = BETA, 2.0
    out, _, _ = fill_planes(image, depth, conf, cand, cconf)
    assert np.array_equal(out[50:64, 70:80], depth[50:64, 70:80])
    # surroundings that agree on no plane (a random depth per pixel): nothing is filled
    noise = (truth * rng.uniform(0.5, 2.0, truth.shape)).astype(np.float32)
    noisy = np.stack([noise * rng.uniform(0.5, 2.0, truth.shape) for _ in range(4)]).astype(np.float32)
    out, out_conf, filled = fill_planes(image, noise, conf, noisy, cconf)
    assert filled == 0 and np.array_equal(out, noise) and np.array_equal(out_conf, conf)
    # a textured photo has no flat region: nothing changes
    textured = rng.integers(0, 255, (H, W, 3)).astype(np.uint8)
    out, _, filled = fill_planes(textured, depth, conf, cand, cconf)
    assert filled == 0 and np.array_equal(out, depth)


def test_an_unlit_region_is_left_alone():
    """A black flat region is most often an empty background (an object on black cloth): no plane is made there."""
    rng = np.random.default_rng(2)
    truth = slanted_plane()
    image, inside, depth, conf, cand, cconf = scene(rng, truth)
    image[inside] = 8
    out, out_conf, filled = fill_planes(image, depth, conf, cand, cconf)
    assert filled == 0 and np.array_equal(out, depth) and np.array_equal(out_conf, conf)
    image[inside] = 128  # the same region lit: filled
    assert fill_planes(image, depth, conf, cand, cconf)[2] > 0
