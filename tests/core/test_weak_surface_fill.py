"""The weak-surface fill: a one-colour floor gets the plane its shadow edges' candidates agree on, unless that plane
would hide the confident depths around it; textured regions are not touched."""
import numpy as np

from dels_blender.core.weak_surface_fill import WeakSurfaceOptions, fill_weak_surfaces, weak_regions

H, W = 120, 160


def floor_scene(object_depth_factor: float, texture: bool = False):
    """A receding floor of one colour with a shadow on it and a textured box standing in front; the fused map puts
    the floor on a coherent wrong surface (25 % too near) and the sources' candidates are right only at the shadow's
    edges, as on the split's weak grounds."""
    rng = np.random.default_rng(3)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    truth = 1.0 / (0.1 + 0.0008 * v + 0.0002 * u)                         # a plane: affine in inverse depth
    image = np.ones((H, W, 3)) * (180.0, 150.0, 100.0)
    shadow = (v > 50) & (v < 90) & (u > 60) & (u < 130)
    image[shadow] *= 0.5                                                     # a shadow scales the colour alone
    if texture:
        image = image * rng.uniform(0.6, 1.0, (H, W, 3))
    box = (v > 10) & (v < 45) & (u > 10) & (u < 50)
    image[box] = rng.uniform(0, 255, (int(box.sum()), 3))
    image = np.clip(image + rng.normal(0, 1.0, image.shape), 0, 255).astype(np.uint8)
    depth = (0.75 * truth).astype(np.float32)
    conf = np.full((H, W), 0.3, np.float32)
    depth[box] = (object_depth_factor * truth[box]).astype(np.float32)
    conf[box] = 0.9
    edges = np.zeros((H, W), bool)
    edges[48:93, 58:133] = True
    edges[53:88, 63:128] = False                                             # the shadow's border, 5 px wide
    cand = np.stack([np.where(edges, truth * (1 + 0.002 * k), 0.6 * truth) for k in range(4)]).astype(np.float32)
    cand_conf = np.stack([np.where(edges, 0.8, 0.2)] * 4).astype(np.float32)
    cand[:, box] = depth[box]
    cand_conf[:, box] = 0.9
    return image, depth, conf, cand, cand_conf, truth.astype(np.float32), box


def test_a_one_colour_floor_takes_the_plane_of_its_shadow_edges():
    image, depth, conf, cand, cand_conf, truth, box = floor_scene(0.6)
    regions, _ = weak_regions(image, WeakSurfaceOptions())
    assert len(regions) == 1 and not (regions[0] & box).any()
    assert regions[0].sum() > 0.6 * H * W          # the floor across its shadow is one region
    d, c, changed = fill_weak_surfaces(image, depth, conf, cand, cand_conf)
    floor = regions[0]
    assert changed == floor.sum()
    assert (np.abs(d[floor] - truth[floor]) < 0.01 * truth[floor]).mean() > 0.99
    assert (c[floor] > 0.9).all()                   # the plane explains its evidence: as sure as that
    assert np.array_equal(d[~floor], depth[~floor]) and np.array_equal(c[~floor], conf[~floor])


def test_a_plane_that_would_hide_the_depths_around_it_is_not_taken():
    # the box lies behind the floor's plane: the region is then no background, and its plane would hide the box
    image, depth, conf, cand, cand_conf, truth, box = floor_scene(1.5)
    d, c, changed = fill_weak_surfaces(image, depth, conf, cand, cand_conf)
    assert changed == 0 and np.array_equal(d, depth) and np.array_equal(c, conf)
    # the same check with a lenient gate takes it
    _, _, changed = fill_weak_surfaces(image, depth, conf, cand, cand_conf, WeakSurfaceOptions(max_hidden=1.0))
    assert changed > 0


def test_a_textured_surface_is_no_weak_region():
    image, depth, conf, cand, cand_conf, truth, box = floor_scene(0.6, texture=True)
    assert weak_regions(image, WeakSurfaceOptions())[0] == []
    d, c, changed = fill_weak_surfaces(image, depth, conf, cand, cand_conf)
    assert changed == 0 and np.array_equal(d, depth)
