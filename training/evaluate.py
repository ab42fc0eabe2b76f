"""Evaluate weights on the synthetic validation split and on scene folders with ground truth.

    python -m training.evaluate --val 10                       # synthetic validation scenes
    python -m training.evaluate --scene ../shared/data/sun3d_room   # PEERS.md protocol
    python -m training.evaluate --scene DIR --previews OUT_DIR     # also save depth previews

Metrics (PEERS.md's definitions, per reference view, averaged with equal weight):
  AbsRel over kept pixels K = V ∩ {estimate > 0}; ca<t = |{K: rel < t}| / |V| (missing counts as
  failure); compl = |K| / |V|; F@τ on back-projected points of all references (τ = 1 % and 2 % of
  the median ground-truth depth, point sets above 300,000 subsampled with a fixed seed).
Per source, before fusion: share of pixels with epipolar error < 1 px and < 3 px (distance in the
source image between the projections of the estimated and the true depth), and the C-Net's AUC
for ranking pixels by the γ = 0.6 px criterion.
The validation split is also scored on subsets of its ground truth: without the sky dome, "textured" (without the sky
and the image's near-uniform pixels) and "matchable" (without the sky and the generator's weak, one-colour surfaces,
which the photos hold little or no signal for: weak_texture_pixels).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

GAMMA = 0.6


def depth_metrics(est: np.ndarray, gt: np.ndarray) -> dict:
    if est.shape != gt.shape:
        import cv2
        est = cv2.resize(est, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_NEAREST)
    V = gt > 0
    Kp = V & (est > 0)
    nV = max(int(V.sum()), 1)
    rel = np.abs(est - gt) / np.where(gt > 0, gt, 1)
    out = {"AbsRel": float(rel[Kp].mean()) if Kp.any() else float("nan"), "compl": Kp.sum() / nV}
    for t in (0.01, 0.02, 0.05, 0.10):
        out[f"ca<{int(t * 100)}%"] = float((Kp & (rel < t)).sum() / nV)
    return out


def epipolar_error(depth_est, depth_gt, K_ref, T_ref, K_src, T_src) -> np.ndarray:
    """|p(d_est) - p(d_gt)| in source pixels, inf where either is missing or behind the source."""
    from training.pairs import pixel_rays

    H, W = depth_gt.shape
    rays = pixel_rays(K_ref, H, W)
    rel = T_src @ np.linalg.inv(T_ref)

    def proj(d):
        Q = rel[:3, :3] @ (rays * d.ravel()) + rel[:3, 3:]
        with np.errstate(divide="ignore", invalid="ignore"):
            return (K_src @ Q)[:2] / Q[2], Q[2]
    pe, ze = proj(depth_est)
    pg, zg = proj(depth_gt)
    err = np.linalg.norm(pe - pg, axis=0)
    bad = (depth_est.ravel() <= 0) | (depth_gt.ravel() <= 0) | (ze <= 0) | (zg <= 0) | ~np.isfinite(err)
    err[bad] = np.inf
    return err.reshape(H, W)


def auc(score: np.ndarray, label: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U with average ranks for ties)."""
    from scipy.stats import rankdata
    pos, neg = label.sum(), (~label).sum()
    if pos == 0 or neg == 0:
        return float("nan")
    r = rankdata(score)
    return float((r[label].sum() - pos * (pos + 1) / 2) / (pos * neg))


def backproject_world(depth, K, T, mask):
    from training.pairs import pixel_rays

    H, W = depth.shape
    P = pixel_rays(K, H, W)[:, mask.ravel()] * depth[mask]
    return ((P - T[:3, 3:]).T @ T[:3, :3]).astype(np.float64)  # R^T (p - t)


def fscore(est_pts, gt_pts, tau, seed=0, cap=300_000) -> tuple[float, float, float]:
    from scipy.spatial import cKDTree
    rng = np.random.default_rng(seed)
    if len(est_pts) > cap:
        est_pts = est_pts[rng.choice(len(est_pts), cap, replace=False)]
    if len(gt_pts) > cap:
        gt_pts = gt_pts[rng.choice(len(gt_pts), cap, replace=False)]
    if len(est_pts) == 0 or len(gt_pts) == 0:
        return 0.0, 0.0, 0.0
    P = float((cKDTree(gt_pts).query(est_pts, k=1)[0] < tau).mean())
    R = float((cKDTree(est_pts).query(gt_pts, k=1)[0] < tau).mean())
    return (2 * P * R / (P + R) if P + R > 0 else 0.0), P, R


def per_source_metrics(vr, gt) -> list[dict]:
    """Epipolar error shares and AUC for each source estimate of one reference."""
    out = []
    for c in vr.candidates:
        err = epipolar_error(c["depth"], gt, vr.K, vr.cam_from_world, c["K"], c["cam_from_world"])
        V = gt > 0
        lab = err[V] < GAMMA
        # how far a 2 % depth change moves the match: what the ca<2% share asks of the matching
        shift = epipolar_error(gt * 1.02, gt, vr.K, vr.cam_from_world, c["K"], c["cam_from_world"])[V]
        shift = shift[np.isfinite(shift)]
        out.append({"epi<1px": float((err[V] < 1).mean()), "epi<3px": float((err[V] < 3).mean()),
                    "px_per_2%": float(np.median(shift)) if shift.size else float("nan"),
                    "auc": auc(c["confidence"][V], lab), "gamma_share": float(lab.mean()),
                    # a calibrated C-Net's mean confidence equals gamma_share (the β filter assumes it)
                    "conf_mean": float(c["confidence"][V].mean())})
    return out


def summarize(rows: list[dict]) -> dict:
    """Mean of each figure over rows (NaN ignored); nested dicts (the β sweep) are averaged key by key;
    numbers in lists (the camera refinement's median / max pairs) element by element; names are left out.
    A figure some rows lack is averaged over the rows that have it (a scene whose camera check failed has no
    camera refinement report)."""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    out = {}
    for k in keys:
        have = [r[k] for r in rows if k in r]
        v = have[0]
        if isinstance(v, dict):
            out[k] = summarize(have)
        elif isinstance(v, (int, float, np.number)) and not isinstance(v, bool):
            out[k] = float(np.nanmean(have))
        elif isinstance(v, (list, tuple)) and v and all(isinstance(x, (int, float)) for x in v):
            out[k] = [float(x) for x in np.nanmean(have, axis=0)]
    return out


def emit_report(report: dict, json_path=None) -> None:
    """Print a report as JSON, and write it to json_path when given."""
    text = json.dumps(report, indent=2)
    print(text)
    if json_path:
        with open(json_path, "w") as f:
            f.write(text)


def flat_pixels(image: np.ndarray, window: int = 9, levels: float = 1.5) -> np.ndarray:
    """Pixels of an RGB uint8 image whose grey values vary by less than `levels` (standard
    deviation over a window x window neighbourhood): no signal for any matcher beyond the
    quantisation, so only a prior (smoothness, shape) can place them."""
    import cv2
    g = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    m, m2 = cv2.blur(g, (window, window)), cv2.blur(g * g, (window, window))
    return np.sqrt(np.maximum(m2 - m * m, 0)) < levels


def weak_texture_pixels(seed: int, width: int, height: int, views: int = 5, threshold: float = 8.0) -> np.ndarray:
    """The reference pixels of synthetic scene `seed` that see a surface of the generator's "weak" texture (one
    colour varied by 0-6 % at low frequency: little but the shading, shadows and edges can be matched there, and where
    they are all sensor noise and JPEG, only a prior places them; MODEL.md Session 43), sky excluded. Two marker renders of the same scene (every
    random stream is the same): weak albedo 1 and every other 0, then every albedo 0, which leaves the specular
    highlights to subtract; without noise, blur or JPEG."""
    from training.synth import make_scene

    def marker(weak_value):
        return lambda kind, tex: np.full_like(tex, weak_value if kind == "weak" else 0.0)
    a, b = (make_scene(seed, num_views=views, width=width, height=height, photometric=False,
                       texture_override=marker(v)).views[0] for v in (1.0, 0.0))
    diff = a.image.astype(np.float32).mean(-1) - b.image.astype(np.float32).mean(-1)
    sky = a.sky if a.sky is not None else np.zeros(diff.shape, bool)
    return (diff > threshold) & (a.depth > 0) & ~sky


def gt_at(gt: np.ndarray, shape) -> np.ndarray:
    """Ground-truth depth at the processed resolution (nearest: no mixed depths at edges)."""
    if gt.shape == tuple(shape):
        return gt
    import cv2
    return cv2.resize(gt, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)


def preview_strip(vr, gt: np.ndarray) -> np.ndarray:
    """photo | estimate | ground truth | confidence of one ViewResult, depth colours on the
    ground truth's 2-98 % range."""
    from dels_blender.core.depth_colors import colorize_confidence, colorize_depth
    near, far = np.percentile(gt[gt > 0], [2, 98]) if (gt > 0).any() else (None, None)
    return np.concatenate([vr.image, colorize_depth(vr.depth, near, far), colorize_depth(gt, near, far),
                           colorize_confidence(vr.confidence)], 1)


def filtered_scores(views, gts: dict, beta: float, gt_points: np.ndarray) -> dict:
    """PEERS.md's depth figures and F-scores of ViewResults whose depth is kept where the fused
    confidence is at least beta (exactly the pipeline's β filter, applied afterwards).
    gt_points: the ground truth's world points (`gt_world_points`), the same for every β."""
    per_view, est_pts = [], []
    for vr in views:
        gt_r = gt_at(gts[vr.name], vr.depth.shape)
        depth = np.where(vr.confidence >= beta, vr.depth, 0).astype(vr.depth.dtype)
        per_view.append(depth_metrics(depth, gt_r))
        est_pts.append(backproject_world(depth, vr.K, vr.cam_from_world, (depth > 0) & (gt_r > 0)))
    out = summarize(per_view)
    # each reference's own figures, to tell where a set is won and lost (summarize leaves lists out)
    out["per_view"] = [dict(name=vr.name, **{k: round(float(v), 4) for k, v in m.items()
                                             if k in ("ca<2%", "ca<5%", "compl", "AbsRel")})
                       for vr, m in zip(views, per_view)]
    med = float(np.median(np.concatenate([g[g > 0] for g in gts.values()])))
    E = np.concatenate(est_pts)
    for pct in (1, 2):
        f, p, r = fscore(E, gt_points, med * pct / 100)
        out[f"F@{pct}%"], out[f"P@{pct}%"], out[f"R@{pct}%"] = f, p, r
    return out


def gt_world_points(views, gts: dict) -> np.ndarray:
    """The ground truth of the ViewResults' references as world points (at their resolution)."""
    pts = []
    for vr in views:
        gt_r = gt_at(gts[vr.name], vr.depth.shape)
        pts.append(backproject_world(gt_r, vr.K, vr.cam_from_world, gt_r > 0))
    return np.concatenate(pts)


def evaluate_scene(scene, gts: dict, cfg, previews=None, model=None, betas=(), gt_subsets=None) -> dict:
    """Run the pipeline on the scene's references (cfg.refs) and score against gts {name: depth}.

    betas: further β filters to score from the same run (under "by_beta"; 0 = the raw fused depth,
    as PEERS.md's "raw"); the headline figures stay those of cfg.fusion.beta.
    gt_subsets: {label: {name: depth}}, other ground truths (e.g. without the sky) scored from the
    same run at the headline β, under their label."""
    import dataclasses
    from dels_blender.core.pipeline import reconstruct
    beta = cfg.fusion.beta
    run_cfg = dataclasses.replace(cfg, fusion=dataclasses.replace(cfg.fusion, beta=min((beta, *betas))))
    t = time.time()
    res = reconstruct(scene, run_cfg, keep_candidates=True, model=model)
    secs = time.time() - t
    # the references with a ground truth (the split's scenes reconstruct every view for the cross-view consensus
    # and score their first)
    views = [vr for vr in res.views if vr.name in gts]
    G = gt_world_points(views, gts)
    out = filtered_scores(views, gts, beta, G)
    per_src = []
    for vr in views:
        gt_r = gt_at(gts[vr.name], vr.depth.shape)
        per_src += per_source_metrics(vr, gt_r)
        if previews:
            from dels_blender.core.outputs import write_png
            shown = dataclasses.replace(vr, depth=np.where(vr.confidence >= beta, vr.depth, 0))
            write_png(os.path.join(previews, f"{vr.stem}_depth.png"), preview_strip(shown, gt_r))
    out.update({f"src_{k}": v for k, v in summarize(per_src).items()})
    if betas:
        out["by_beta"] = {f"{b:g}": filtered_scores(views, gts, b, G) for b in sorted(set(betas))}
    for label, sub in (gt_subsets or {}).items():
        out[label] = filtered_scores(views, sub, beta, gt_world_points(views, sub))
    out["s/map"] = secs / max(len(res.views), 1)
    out["peak_rss_gb"] = res.summary["peak_rss_gb"]
    out["views"] = len(views)
    out["maps"] = len(res.views)
    if res.summary.get("camera_refinement"):
        out["camera_refinement"] = res.summary["camera_refinement"]
    return out


def neighbour_references(scene, scored: list[str], num_sources: int) -> list[str]:
    """The scene's other views that have a source of their own, to reconstruct beside the scored references for the
    cross-view consensus (a view that no other overlaps would make the pipeline refuse the whole scene)."""
    import warnings
    from dels_blender.core.view_selection import select_sources
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return [n for n in scene.names() if n not in scored and select_sources(scene, n, num_sources)]


def default_references(scene) -> list[str]:
    """The references a scene folder is evaluated on: those of its pairs.txt, else every view."""
    return list(scene.pairs) if scene.pairs else scene.names()


def load_folder(root: str):
    """A scene folder: sparse/ + images/ + depth_gt/ (16-bit PNG in mm, or .npy in model units),
    pairs.txt / pair.txt if present."""
    import cv2
    from dels_blender.core.io import read_colmap, read_pairs
    scene = read_colmap(os.path.join(root, "sparse"), os.path.join(root, "images"))
    for name in ("pairs.txt", "pair.txt"):
        p = os.path.join(root, name)
        if os.path.isfile(p):
            scene.pairs = read_pairs(p, scene.names())
            break
    gts = {}
    npz = os.path.join(root, "depth_gt.npz")
    if os.path.isfile(npz):  # the bundled sample: depth [V, H, W] and names [V]
        z = np.load(npz)
        for name, d in zip([str(n) for n in z["names"]], z["depth"]):
            for v in scene.views:
                if v.name == name or os.path.splitext(v.name)[0] == os.path.splitext(name)[0]:
                    gts[v.name] = d.astype(np.float32)
        return scene, gts
    for v in scene.views:
        stem = os.path.splitext(v.name)[0]
        npy = os.path.join(root, "depth_gt", stem + ".npy")
        png = os.path.join(root, "depth_gt", v.name)
        if os.path.isfile(npy):
            gts[v.name] = np.load(npy).astype(np.float32)
        elif os.path.isfile(png):
            gts[v.name] = cv2.imread(png, cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
    return scene, gts


def synth_as_scene(sc, width: int, height: int):
    """A training.synth scene as the pipeline's Scene, its first view the reference of all the others."""
    from dels_blender.core.scene import Scene, View
    vs = [View(v.name, v.K, v.cam_from_world, width, height, image=v.image) for v in sc.views]
    return Scene(vs, pairs={vs[0].name: [v.name for v in vs[1:]]})


def validation_scenes(n: int, width: int, height: int, views: int = 5, with_sky: bool = False, first: int = 0,
                      with_weak: bool = False):
    """n scenes of the fixed validation split from its scene `first` on, as (Scene, {name: depth}), or
    with_sky as (Scene, {name: depth}, {name: sky mask}) (the far sky dome of outdoor scenes: a real
    surface in the renders, but one no real depth sensor or scan gives ground truth for); with_weak (and with_sky)
    adds {name: weak_texture_pixels} as a fourth item."""
    from training.synth import VALIDATION_SEEDS, make_scene
    for seed in list(VALIDATION_SEEDS)[first:first + n]:
        sc = make_scene(seed, num_views=views, width=width, height=height)
        scene = synth_as_scene(sc, width, height)
        names = scene.names()
        gts = {names[0]: sc.views[0].depth}
        if with_sky:
            r = sc.views[0]
            sky = {names[0]: r.sky if r.sky is not None else np.zeros(r.depth.shape, bool)}
            if with_weak:
                yield scene, gts, sky, {names[0]: weak_texture_pixels(seed, width, height, views)}
            else:
                yield scene, gts, sky
        else:
            yield scene, gts


SAMPLE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "dels_blender", "samples",
                      "synth_room")
SAMPLE_PROTOCOL = dict(num_sources=4, max_size=320)
SAMPLE_METRICS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "dels_blender", "core",
                              "weights", "sample_metrics.json")


def evaluate_sample(weights=None, model=None, betas=(), search=None, refine_cameras=None, **steps: bool) -> dict:
    """The bundled sample scene under a fixed protocol (all views as references, 4 sources, 320 px);
    `search` (default: the paper's SearchOptions) lets a run try other iteration counts on it, `steps` switch the
    fusion's steps by their FusionOptions field (core/switches.py's `switched_off` gives them: weak_fill=False
    without the weak-surface fill, coherent=False the paper's per-view fusion rule, ...), refine_cameras the camera
    refinement mode (None: the pipeline's default)."""
    from dels_blender.core.config import DelsConfig, FusionOptions, SearchOptions
    scene, gts = load_folder(SAMPLE)
    cfg = DelsConfig(num_sources=SAMPLE_PROTOCOL["num_sources"], max_size=SAMPLE_PROTOCOL["max_size"],
                     device="cpu", weights=weights, refs=list(gts), search=search or SearchOptions(),
                     fusion=FusionOptions(fuse_all=False, **steps),
                     refine_cameras=DelsConfig().refine_cameras if refine_cameras is None else refine_cameras)
    return evaluate_scene(scene, gts, cfg, model=model, betas=betas)


def main(argv=None):
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from dels_blender.core.config import (ITERATION_PRESETS, REFINE_MODES, DelsConfig, FusionOptions, SearchOptions,
                                          parse_iterations)
    from dels_blender.core.switches import add_switches, switched_off
    from dels_blender.core.weights_io import load_weights
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--val", type=int, default=0, help="number of synthetic validation scenes")
    ap.add_argument("--val-first", type=int, default=0,
                    help="skip the split's first scenes (--val 16 --val-first 8: scenes 8-23), so a larger "
                         "split can be scored beside an earlier run of the first ones")
    ap.add_argument("--val-size", default="640x480")
    ap.add_argument("--scene", help="folder with sparse/, images/, depth_gt/")
    ap.add_argument("--refs", help="comma-separated references (default: those of pairs.txt, else all)")
    ap.add_argument("--weights")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--num-sources", type=int, default=4)
    ap.add_argument("--max-size", type=int, default=640)
    ap.add_argument("--beta", type=float, default=FusionOptions.beta)
    ap.add_argument("--betas", default="",
                    help="comma list of further β filters scored from the same run (0 = raw), under by_beta")
    ap.add_argument("--iterations", default="paper", type=parse_iterations,
                    help="search iterations I0,I1,I2 (full, half, quarter) or a preset name: "
                         + ", ".join(ITERATION_PRESETS))
    ap.add_argument("--depth-hint", type=float)
    ap.add_argument("--previews", help="folder for image | depth | ground truth | confidence strips")
    add_switches(ap, notes={"--no-cross-view": "the split's scenes then reconstruct their first view alone, as "
                                               "before session 39, 5x faster"})
    ap.add_argument("--multiview-top-scale", action="store_true",
                    help="the multi-view correlation at the ER-Net's top U-Net scale alone (session 29's), not at all three")
    ap.add_argument("--refine-cameras", nargs="?", const="on", default=DelsConfig().refine_cameras,
                    choices=REFINE_MODES,
                    help="the pipeline's camera refinement, for every set: on (the flag alone), auto (the default, "
                         "as the pipeline's) or off (the given cameras, as PEERS.md's peers ran)")
    ap.add_argument("--json", help="write the metrics here")
    ap.add_argument("--sample", action="store_true",
                    help="evaluate the bundled sample scene and store the figures the shipped-model test checks")
    args = ap.parse_args(argv)
    betas = tuple(float(x) for x in args.betas.split(",") if x.strip())
    search = SearchOptions(iterations=args.iterations, multiview_all_scales=not args.multiview_top_scale,
                           **switched_off(args, "search"))
    model = load_weights(args.weights, "cpu")
    fusion_off = switched_off(args, "fusion")
    fusion = FusionOptions(beta=args.beta, fuse_all=False, **fusion_off)
    report = {}
    if args.val:
        w, h = (int(x) for x in args.val_size.split("x"))
        from dels_blender.core.errors import DelsError
        rows, shares, indices, refused = [], [], [], {}
        for index, (scene, gts, sky, weak) in enumerate(
                validation_scenes(args.val, w, h, with_sky=True, first=args.val_first, with_weak=True), args.val_first):
            # with the cross-view consensus every view is a reference, as a user reconstructs a scene; the first,
            # whose ground truth is the split's, is scored
            cfg = DelsConfig(num_sources=args.num_sources, max_size=0, device=args.device,
                             refs=list(gts) + neighbour_references(scene, list(gts), args.num_sources)
                             if fusion.cross_view else list(gts), search=search, fusion=fusion,
                             refine_cameras=args.refine_cameras)
            flat = {n: flat_pixels(scene.view(n).image) & ~sky[n] for n in gts}
            subsets = {"without_sky": {n: np.where(sky[n], 0, d).astype(d.dtype) for n, d in gts.items()},
                       "textured": {n: np.where(sky[n] | flat[n], 0, d).astype(d.dtype) for n, d in gts.items()},
                       # the surfaces a matcher can place: neither the sky dome nor a weak texture (session 43)
                       "matchable": {n: np.where(sky[n] | weak[n], 0, d).astype(d.dtype) for n, d in gts.items()}}
            try:
                rows.append(evaluate_scene(scene, gts, cfg, model=model, betas=betas, gt_subsets=subsets))
            except DelsError as e:
                # a scene the pipeline refuses (before session 38's start-depth fallback: parallel axes and no
                # sparse points, 5 of scenes 8-23) is listed, not scored
                print(f"validation scene {index} refused: {e}", file=sys.stderr)
                refused[index] = str(e)
                continue
            indices.append(index)
            shares.append({k: float(np.mean([(m[n] & (d > 0)).sum() / max((d > 0).sum(), 1) for n, d in gts.items()]))
                           for k, m in (("sky_share", sky), ("flat_share", flat), ("weak_share", weak))})
        report["validation"] = summarize(rows)
        report["validation"]["scenes"] = len(rows)
        report["validation"]["first_scene"] = args.val_first
        report["validation"]["refused"] = refused
        report["validation"].update(summarize(shares))
        # where the split is won and lost: each scene's headline figures, in the split's order
        report["validation"]["per_scene"] = [
            dict({"scene": i}, **{k: round(r[k], 4) for k in ("ca<2%", "ca<5%", "compl", "F@1%", "src_epi<1px", "src_px_per_2%")},
                 **{k: round(v, 4) for k, v in sh.items()},
                 **{f"ca<2% {label.replace('_', ' ')}": round(r[label]["ca<2%"], 4)
                    for label in ("without_sky", "textured", "matchable")})
            for i, r, sh in zip(indices, rows, shares)]
    if args.scene:
        scene, gts = load_folder(args.scene)
        refs = args.refs.split(",") if args.refs else default_references(scene)
        refs = [r for r in refs if r in gts] if gts else refs
        cfg = DelsConfig(num_sources=args.num_sources, max_size=args.max_size, device=args.device, refs=refs,
                         depth_hint=args.depth_hint, search=search, fusion=fusion,
                         refine_cameras=args.refine_cameras)
        if args.previews:
            os.makedirs(args.previews, exist_ok=True)
        if gts:
            report[os.path.basename(os.path.normpath(args.scene))] = evaluate_scene(
                scene, gts, cfg, previews=args.previews, model=model, betas=betas)
    if args.sample:
        report["sample"] = evaluate_sample(model=model, betas=betas, search=search,
                                           refine_cameras=args.refine_cameras, **fusion_off)
        # the shipped claim is written only for the shipped weights under the default search, fusion (no step
        # switched off) and cameras
        if (not args.weights and search == SearchOptions() and not fusion_off
                and args.refine_cameras == DelsConfig().refine_cameras):
            keep = {k: round(float(v), 4) for k, v in report["sample"].items() if k in
                    ("AbsRel", "ca<1%", "ca<2%", "ca<5%", "ca<10%", "compl", "src_epi<1px", "src_epi<3px", "src_auc")}
            with open(SAMPLE_METRICS, "w") as f:
                json.dump({"protocol": SAMPLE_PROTOCOL, "metrics": keep}, f, indent=2)
    emit_report(report, args.json)


if __name__ == "__main__":
    main()
