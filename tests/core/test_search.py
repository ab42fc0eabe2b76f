"""The DELS search driven by an oracle: exact convergence without a depth range."""
import numpy as np
import pytest
import torch

from dels_blender.core.config import SearchOptions
from dels_blender.core.geometry import epipolar_lines, relative_pose, scale_intrinsics
from dels_blender.core.search import dels_search, oracle_classifier, partition_labels, partition_shift
from .analytic import look_at, intrinsics, plane_depth

W, H = 128, 96


def plane_setup(D, slant_deg, baseline_ratio, side=1.0):
    f = 0.9 * W
    K = intrinsics(W, H, f)
    Tr = look_at([0, 0, 0], [0, 0, D])
    Ts = look_at([side * baseline_ratio * D, 0.1 * baseline_ratio * D, 0], [0, 0, D])
    a = np.deg2rad(slant_deg)
    n = np.array([np.sin(a), 0, np.cos(a)])
    d_plane = n @ np.array([0, 0, D])
    Ks, gts = [], []
    for j in range(3):
        Kj = K.copy()
        Kj[:2] /= 2 ** j
        Ks.append(torch.tensor(Kj)[None].float())
        gts.append(torch.tensor(plane_depth(Kj, Tr, H >> j, W >> j, n, d_plane))[None].float())
    rel = relative_pose(torch.tensor(Tr)[None], torch.tensor(Ts)[None]).float()
    return Ks, gts, rel


def run(Ks, gts, rel, d0, opts=SearchOptions()):
    lines = [epipolar_lines(Ks[j], Ks[j], rel, H >> j, W >> j, torch.tensor([d0])) for j in range(3)]
    res = dels_search(oracle_classifier(gts, opts.k), lines, opts, record=True)
    return lines, res


@pytest.mark.parametrize("D", [0.4, 5.0, 300.0])
@pytest.mark.parametrize("slant", [0.0, 35.0])
@pytest.mark.parametrize("baseline", [0.05, 0.2])
@pytest.mark.parametrize("factor", [10.0, 0.1])
def test_oracle_recovers_depth_without_range(D, slant, baseline, factor):
    Ks, gts, rel = plane_setup(D, slant, baseline)
    lines, res = run(Ks, gts, rel, D * factor)
    L0, gt = lines[0], gts[0]
    E_gt = L0.depth_to_residual(gt)
    m = (gt > 0) & L0.valid
    # a match exists: the true point projects inside the source image
    p = L0.residual_to_point(E_gt)
    m &= (p[:, 0] > 0) & (p[:, 0] < W) & (p[:, 1] > 0) & (p[:, 1] < H)
    assert m.float().mean() > 0.5
    err = (res.E - E_gt).abs()[m]
    assert err.max() <= SearchOptions().eps[0] + 1e-3, err.max()
    rel_depth = ((res.depth - gt).abs() / gt)[m]
    # half a pixel of disparity (f * baseline / D pixels in all) bounds the relative depth error
    assert rel_depth.median() < 0.5 / (0.9 * W * baseline) * 1.3


def test_outer_partitions_walk_back():
    """From a far start the oracle answers 'outside': E moves 5.5 δ per step toward the truth, δ kept."""
    Ks, gts, rel = plane_setup(5.0, 0.0, 0.2)
    lines, res = run(Ks, gts, rel, 0.5)  # 10x too near
    recs = [r for r in res.records if r.level == 2]
    L2 = lines[2]
    E_gt = L2.depth_to_residual(gts[2])
    pix = (0, 6, 8)
    labels = [int(partition_labels(E_gt - r.E_prev, r.delta, 12)[pix]) for r in recs]
    assert labels[0] in (0, 11), labels
    outer_steps = 0
    for a, b in zip(recs[:-1], recs[1:]):
        la = int(partition_labels(E_gt - a.E_prev, a.delta, 12)[pix])
        if la in (0, 11):
            outer_steps += 1
            step = float(b.E_prev[pix] - a.E_prev[pix])
            assert abs(abs(step) - 5.5 * float(a.delta[pix])) < 1e-3
            assert float(b.delta[pix]) == float(a.delta[pix])
            # toward the truth
            assert abs(float(E_gt[pix] - b.E_prev[pix])) < abs(float(E_gt[pix] - a.E_prev[pix]))
    assert outer_steps >= 1


def test_partition_label_and_shift_are_consistent():
    delta = torch.full((1, 4, 4), 2.0)
    for l in range(12):
        e = partition_shift(torch.full((1, 4, 4), l), delta, 12)
        assert (partition_labels(e, delta, 12) == l).all()


def test_iterations_parse_presets_and_triples():
    from dels_blender.core.config import ITERATION_PRESETS, parse_iterations
    assert parse_iterations("paper") == ITERATION_PRESETS["paper"]
    assert parse_iterations("3, 2,4") == (3, 2, 4)
    for bad in ("3,2", "0,2,4", "a,b,c", "3,2,4,1"):
        with pytest.raises(ValueError, match="iterations"):
            parse_iterations(bad)


def test_subpartition_offset_reads_the_split_between_neighbours():
    from dels_blender.core.search import subpartition_offset
    k = 12
    p = torch.full((1, k, 1, 3), 1e-6)
    p[0, 5, 0, 0] = 1.0                      # sure of partition 5: its centre
    p[0, 5, 0, 1], p[0, 6, 0, 1] = 0.5, 0.5  # split with the right neighbour: their border
    p[0, 4, 0, 2], p[0, 5, 0, 2] = 0.25, 0.75  # leaning left
    off = subpartition_offset(p.log(), torch.tensor([[[5, 5, 5]]]))
    assert off[0, 0].tolist() == pytest.approx([0.0, 0.5, -0.25], abs=1e-4)


def soft_oracle(gts, k, sigma=0.5):
    """An oracle whose probabilities fall off with the distance of each inner partition's centre
    from the truth (in partition widths), as a well-calibrated network's would."""
    from dels_blender.core.search import partition_shift

    def classify(level, L, E, delta):
        E_gt = L.depth_to_residual(gts[level].clamp_min(1e-12))
        lab = torch.arange(k, dtype=E.dtype).view(1, k, 1, 1)
        centre = partition_shift(lab, delta.unsqueeze(1), k)
        d = (E_gt - E).unsqueeze(1)
        logits = -0.5 * ((centre - d) / (sigma * delta.unsqueeze(1))) ** 2
        hard = oracle_classifier(gts, k)(level, L, E, delta)
        outer = (hard.argmax(1) == 0) | (hard.argmax(1) == k - 1)
        return torch.where(outer.unsqueeze(1), hard, logits)
    return classify


def test_subpartition_refinement_lands_inside_the_last_partition():
    """With probabilities that say where inside the partition the match lies, the refined estimate
    is closer to the truth than the partition centre the paper reports."""
    Ks, gts, rel = plane_setup(5.0, 35.0, 0.2)
    lines = [epipolar_lines(Ks[j], Ks[j], rel, H >> j, W >> j, torch.tensor([2.0])) for j in range(3)]
    errs = {}
    for sp in (False, True):
        res = dels_search(soft_oracle(gts, 12), lines, SearchOptions(subpartition=sp))
        E_gt = lines[0].depth_to_residual(gts[0])
        m = (gts[0] > 0) & res.valid
        errs[sp] = float((res.E - E_gt).abs()[m].mean())
    # the centre is off by a quarter of the final 1-px partition on average
    assert errs[False] == pytest.approx(0.25, abs=0.05)
    assert errs[True] < 0.5 * errs[False], errs


def test_a_centred_search_keeps_a_right_start_where_the_paper_s_partitions_move_it():
    """centred=True (the second search): the estimate is an inner partition's centre, so the oracle's
    answer from the true depth keeps it exactly; the paper's partitions have the estimate on a border
    and move it by a quarter of the last partition. From a constant start both converge."""
    Ks, gts, rel = plane_setup(5.0, 35.0, 0.2)
    lines = [epipolar_lines(Ks[j], Ks[j], rel, H >> j, W >> j, gts[j].double().clamp_min(0.1)) for j in range(3)]
    L0, gt = lines[0], gts[0]
    E_gt = L0.depth_to_residual(gt)
    m = (gt > 0) & L0.valid & (L0.residual_to_point(E_gt)[:, 0] > 0) & (L0.residual_to_point(E_gt)[:, 0] < W)
    opts = SearchOptions(subpartition=False)
    kept = dels_search(oracle_classifier(gts, opts.k), lines, opts, centred=True)
    moved = dels_search(oracle_classifier(gts, opts.k), lines, opts)
    # the coarser levels' nearest starts are the truth of their own pixels, so level 0 starts exact
    assert (kept.E - E_gt).abs()[m].max() < 1e-3
    assert (moved.E - E_gt).abs()[m].min() > 0.1
    const = [epipolar_lines(Ks[j], Ks[j], rel, H >> j, W >> j, torch.tensor([50.0])) for j in range(3)]
    far = dels_search(oracle_classifier(gts, opts.k), const, opts, centred=True)
    E_c = const[0].depth_to_residual(gt)
    assert (far.E - E_c).abs()[m].max() <= opts.eps[0] + 1e-3
