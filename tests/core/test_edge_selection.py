"""The depth-edge selection: fattened foreground goes back to the background its colour belongs to; nothing else
moves."""
import numpy as np
import torch

from dels_blender.core.edge_selection import EdgeSelectionOptions, select_at_edges


def _square_scene(fatten: int = 2):
    """A 64x64 grey background at depth 4 with a red 24x24 square at depth 2; the map's square is `fatten` px too
    large on every side (the matcher's fattening); candidate 0 has the true depths, candidate 1 the map's."""
    H = W = 64
    rng = np.random.default_rng(0)
    image = np.full((H, W, 3), 120, np.uint8)
    image[20:44, 20:44] = (200, 40, 40)
    image = np.clip(image + rng.normal(0, 2, image.shape), 0, 255).astype(np.uint8)   # sensor noise
    truth = np.full((H, W), 4.0, np.float32)
    truth[20:44, 20:44] = 2.0
    fat = np.full((H, W), 4.0, np.float32)
    fat[20 - fatten:44 + fatten, 20 - fatten:44 + fatten] = 2.0
    conf = np.full((H, W), 0.8, np.float32)
    cand_depth = np.stack([truth, fat])
    cand_conf = np.full((2, H, W), 0.6, np.float32)
    t = torch.from_numpy
    return t(image), t(fat), t(conf), t(cand_depth), t(cand_conf), truth


def test_fattened_pixels_take_the_depth_their_colour_agrees_on():
    image, depth, conf, cd, cc, truth = _square_scene()
    fattened = depth.numpy() != truth
    assert fattened.sum() == 28 * 28 - 24 * 24
    for opts in (EdgeSelectionOptions(), EdgeSelectionOptions(neighbour_step=0)):   # with the neighbours' depths, and
        out, changed = select_at_edges(image, depth, conf, cd, cc, opts)           # from the right candidate alone
        out = out.numpy()
        assert changed == int((out != depth.numpy()).sum())
        # every fattened pixel is back on the background, and no right pixel moved
        assert (out[fattened] == truth[fattened]).all() and (out[~fattened] == truth[~fattened]).all()
    # a wider band takes more passes: one pass peels its outside only
    image, depth, conf, cd, cc, truth = _square_scene(fatten=3)
    fattened = depth.numpy() != truth
    one, _ = select_at_edges(image, depth, conf, cd, cc, EdgeSelectionOptions(passes=1))
    four, _ = select_at_edges(image, depth, conf, cd, cc, EdgeSelectionOptions(passes=4))
    right = lambda o: (o.numpy()[fattened] == truth[fattened]).mean()  # noqa: E731
    assert 0 < right(one) < right(four)


def test_nothing_moves_without_another_hypothesis_or_away_from_edges():
    image, depth, conf, cd, cc, truth = _square_scene()
    # every candidate as the map and no neighbours' depths: no hypothesis but the pixel's own
    out, changed = select_at_edges(image, depth, conf, torch.stack([depth, depth]), cc,
                                   EdgeSelectionOptions(neighbour_step=0))
    assert changed == 0 and torch.equal(out, depth)
    # a map without an edge: a candidate that differs is not taken
    flat = torch.full_like(depth, 4.0)
    out, changed = select_at_edges(image, flat, conf, cd, cc)
    assert changed == 0 and torch.equal(out, flat)


def test_depths_below_the_confidence_floor_neither_vote_nor_change():
    image, depth, conf, cd, cc, truth = _square_scene()
    low = conf.clone()
    low[:, :32] = 0.05  # the left half below the floor
    out, _ = select_at_edges(image, depth, low, cd, cc)
    assert torch.equal(out[:, :32], depth[:, :32])
    fattened = (depth.numpy() != truth)[:, 32:]
    assert (out.numpy()[:, 32:][fattened] == truth[:, 32:][fattened]).all()
    # candidates below the floor are no hypotheses
    out, changed = select_at_edges(image, depth, conf, cd, torch.full_like(cc, 0.05), EdgeSelectionOptions(neighbour_step=0))
    assert changed == 0
