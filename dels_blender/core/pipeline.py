"""reconstruct(scene, config, progress, cancel) -> ReconstructionResult: the whole DELS-MVS job."""
from __future__ import annotations

import logging
import sys
import time
import warnings
from typing import Callable, Optional

import numpy as np
import torch

from .camera_refinement import AUTO_OFF_PX, refine_cameras
from .config import REFINE_MODES, DelsConfig
from .cross_view import CrossViewOptions, cross_view_consensus
from .errors import DelsError
from .estimate import LEVELS, ViewFeatures, estimate_depth, level_lines
from .fusion import fuse_views, fuse_with_options, view_points
from .initial_depth import start_depth
from .io.images import prepare_view
from .models import DelsNet
from .models.propagation import propagate
from .plane_fill import fill_planes
from .plane_smoothing import smooth_planes
from .weak_surface_fill import fill_weak_surfaces
from .edge_selection import select_at_edges
from .results import PointCloud, ReconstructionResult, ViewResult
from .scene import Scene, View
from .view_selection import select_sources
from .weights_io import load_weights

log = logging.getLogger("dels_blender")

REFINE_SHARE = 0.1  # of the progress bar, for the camera refinement when it runs


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise DelsError("device 'cuda' was asked for but torch sees no CUDA device; use --device cpu")
    if name not in ("cpu", "cuda"):
        raise DelsError(f"unknown device '{name}' (auto, cpu or cuda)")
    return torch.device(name)


def _peak_rss_gb() -> Optional[float]:
    """Peak resident memory of this process in GiB (3 decimals), None where the platform does
    not tell (no `resource` module, e.g. Windows)."""
    try:
        import resource
    except ImportError:
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss   # KiB on Linux, bytes on macOS
    return round(peak / (1024 ** 3 if sys.platform == "darwin" else 1024 ** 2), 3)


def image_tensor(view: View, device) -> torch.Tensor:
    """The view's uint8 image as [1, 3, H, W] float in [0, 1] on `device`."""
    return torch.from_numpy(view.image).to(device).permute(2, 0, 1)[None].float() / 255.0


def _views_used(scene: Scene, refs: list[str], num_sources: int) -> Scene:
    """The scene cut down to the references and the sources the given cameras choose for them
    (pairs kept where both ends are in it). Warnings of the selection are left to the plan, which
    selects again on the cameras the job then uses."""
    keep = set(refs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for r in refs:
            keep.update(select_sources(scene, r, num_sources))
    if len(keep) == len(scene.views):
        return scene
    pairs = None if scene.pairs is None else {
        r: [s for s in ss if s in keep] for r, ss in scene.pairs.items() if r in keep}
    return Scene([v for v in scene.views if v.name in keep], pairs)


def fuse_view(net: DelsNet, ref: View, fo, cd: torch.Tensor, cc: torch.Tensor, cdd: torch.Tensor,
              cv: torch.Tensor, last: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """One reference's candidates [N, H, W] -> its depth and confidence [H, W] before the β filter, on the
    candidates' device: the per-view fusion, then the propagation and `finish_view`'s steps where `fo`
    (FusionOptions) has them; last=False for a round that another follows."""
    fd, fc = fuse_with_options(cd, cc, cdd, cv, fo)
    if fo.propagate and net.propagation is not None:
        # the depth only: the net's own confidence is too sure of the depths it spreads into
        # textureless background (MODEL.md, Session 21), so the C-Net's fused one stays the β filter's
        fd = propagate(net.propagation_passes(), image_tensor(ref, cd.device), fd[None], fc[None],
                       cd[None], cv[None], cc[None])[0][0]
    return finish_view(ref.image, fd, fc, torch.where(cv, cd, torch.zeros_like(cd)), cc, fo, last)


def finish_view(image: np.ndarray, fd: torch.Tensor, fc: torch.Tensor, cand_depth: torch.Tensor,
                cand_conf: torch.Tensor, fo, last: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """A view's last steps after its propagation, where `fo` (FusionOptions) has them: the plane fill, the plane
    smoothing, the weak-surface fill, then, in the last round only (`last`), the depth-edge selection (in the first
    round of the second search too, it cost split scene 3 eight points: MODEL.md, Session 45). image [H, W, 3] uint8;
    fd, fc [H, W]; the candidates' depths (0 where none) and confidences [N, H, W] -> depth and confidence [H, W]
    before the β filter, on fd's device (training.score_propagation runs the same on cached fusions)."""
    # the candidates on the host once, for both fills
    cand = (cand_depth.float().cpu().numpy(), cand_conf.float().cpu().numpy()) if fo.plane_fill or fo.weak_fill else None
    if fo.plane_fill:
        pd, pc, _ = fill_planes(image, fd.float().cpu().numpy(), fc.float().cpu().numpy(), *cand)
        fd, fc = torch.as_tensor(pd, device=fd.device), torch.as_tensor(pc, device=fc.device)
    if fo.smooth:
        fd = smooth_planes(fd, fc)
    if fo.weak_fill:
        wd, wc, _ = fill_weak_surfaces(image, fd.float().cpu().numpy(), fc.float().cpu().numpy(), *cand)
        fd, fc = torch.as_tensor(wd, device=fd.device), torch.as_tensor(wc, device=fc.device)
    if fo.edge_select and last:
        fd, _ = select_at_edges(torch.from_numpy(image), fd, fc, cand_depth.to(fd.device), cand_conf.to(fd.device))
    return fd, fc


def finish_views(results: list[ViewResult], scene: Scene, config: DelsConfig,
                 report: Callable[[float, str], None] = lambda f, m: None) -> None:
    """The references' maps as the search and per-view fusion left them (before the β filter) -> in place: the
    cross-view consensus among the references where `config.fusion.cross_view` has it and there are several, then
    the β filter and each view's points."""
    fo = config.fusion
    if fo.cross_view and len(results) > 1:
        report(1.0, "cross-view consensus")
        t = time.time()
        # each reference's neighbours: the other references the view selection ranks best for it
        refs = Scene([scene.view(v.name) for v in results])
        index = {v.name: i for i, v in enumerate(results)}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            neighbours = [[index[n] for n in select_sources(refs, v.name, fo.cross_view_neighbours)]
                          for v in results]
        agreed = cross_view_consensus([dict(depth=v.depth, confidence=v.confidence, K=v.K,
                                            cam_from_world=v.cam_from_world) for v in results], neighbours,
                                      CrossViewOptions())
        for v, (d, c) in zip(results, agreed):
            v.depth, v.confidence = d, c
        log.info("cross-view consensus of %d views: %.1f s", len(results), time.time() - t)
    for v in results:
        v.depth = np.where(v.confidence >= fo.beta, v.depth, 0).astype(np.float32)
        v.points = view_points(v.depth, v.confidence, v.image, v.K, v.cam_from_world)


def reconstruct(scene: Scene, config: DelsConfig,
                progress: Optional[Callable[[float, str], None]] = None,
                cancel: Optional[Callable[[], bool]] = None,
                model: Optional[DelsNet] = None, keep_candidates: bool = False) -> ReconstructionResult:
    """Depth and confidence per reference view, fused per view and into one cloud.

    Raises DelsError on bad input and errors.Cancelled when cancel() turns True (checked every
    search iteration). progress(fraction, message) is called from the calling thread.
    """
    t_start = time.time()
    if not scene.views:
        raise DelsError("the scene has no views")
    names = scene.names()
    refs = list(config.refs) if config.refs else names
    unknown = [r for r in refs if r not in names]
    if unknown:
        raise DelsError(f"reference image(s) not in the model: {', '.join(unknown[:5])}")
    if config.num_sources < 1:
        raise DelsError("num_sources must be at least 1")
    device = resolve_device(config.device)
    if config.threads and device.type == "cpu":
        torch.set_num_threads(int(config.threads))
    net = model if model is not None else load_weights(config.weights, device)
    net = net.to(device).eval()
    opts = config.search
    report = progress or (lambda f, m: None)
    refinement, refined = None, False
    mode = config.refine_cameras
    if mode not in REFINE_MODES:
        raise DelsError(f"unknown camera refinement '{mode}' ({', '.join(REFINE_MODES)})")
    if mode != "off":
        if config.refs:
            # only the views this job uses are checked and refined: a few references out of
            # hundreds of photos should not wait for all of them. At least two sources each:
            # COLMAP's triangulation skips tracks of two views, so a lone pair gives no points
            scene = _views_used(scene, refs, max(config.num_sources, 2))
        # the first tenth of the progress bar; the depth search takes the rest
        outer = report
        try:
            scene, refinement = refine_cameras(scene, progress=lambda f, m: outer(REFINE_SHARE * f, m),
                                               cancel=cancel, threads=config.threads,
                                               only_if_off_px=AUTO_OFF_PX if mode == "auto" else None)
            refined = not refinement.agree
        except DelsError as e:
            if mode == "on":
                raise
            # "auto" is a check, not the job: without pycolmap or matching photos the cameras stay
            log.warning("%s; the given cameras are used", e)
        report = lambda f, m: outer(REFINE_SHARE + (1 - REFINE_SHARE) * f, m)  # noqa: E731

    # which views each reference needs; select first so that all inputs are checked before work
    plan: list[tuple[str, list[str], float]] = []
    start_sources: dict[str, str] = {}  # where each reference's start depth came from (initial_depth.START_SOURCES)
    for r in refs:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            srcs = select_sources(scene, r, config.num_sources)
        for w in caught:
            log.warning(str(w.message))
        if not srcs:
            raise DelsError(f"reference '{r}' has no usable source view (need overlapping cameras)")
        d0, start_sources[r] = start_depth(scene.view(r), scene, config.depth_hint)
        plan.append((r, srcs, d0))
    needed = sorted({r for r, _, _ in plan} | {s for _, ss, _ in plan for s in ss}, key=names.index)
    prepared: dict[str, View] = {}
    for n in needed:
        prepared[n] = prepare_view(scene.view(n), config.max_size)

    searches = 1 + int(opts.second_search)
    total = sum(len(ss) * (searches + int(opts.multiview and len(ss) > 1)) for _, ss, _ in plan) \
        * sum(opts.iterations[j] for j in LEVELS)
    done = [0]

    def on_iteration(level, i):
        done[0] += 1
        report(done[0] / max(total, 1), msg[0])

    msg = [""]
    feats: dict[str, ViewFeatures] = {}
    results: list[ViewResult] = []
    with torch.no_grad():
        for vi, (r, srcs, d0) in enumerate(plan):
            t0 = time.time()
            ref = prepared[r]
            H, W = ref.height, ref.width
            # features of views no longer needed are dropped to bound memory
            still = {r} | set(srcs) | {n for _, ss, _ in plan[vi + 1:] for n in ss} | {p[0] for p in plan[vi + 1:]}
            for n in list(feats):
                if n not in still:
                    del feats[n]
            for n in [r] + srcs:
                if n not in feats:
                    feats[n] = ViewFeatures.compute(net, image_tensor(prepared[n], device), refiner=opts.refiner)
            Kr = torch.as_tensor(ref.K, dtype=torch.float64, device=device)[None]
            Tr = torch.as_tensor(ref.cam_from_world, dtype=torch.float64, device=device)[None]

            def source_lines(start: torch.Tensor) -> list:
                """Each source's epipolar lines per level from start ([1] constant or [1, H, W] per pixel)."""
                lines = []
                for s in srcs:
                    src = prepared[s]
                    Ks = torch.as_tensor(src.K, dtype=torch.float64, device=device)[None]
                    Ts = torch.as_tensor(src.cam_from_world, dtype=torch.float64, device=device)[None]
                    lines.append(level_lines(Kr, Ks, Tr, Ts, (H, W), start))
                return lines

            def search_sources(lines: list, again: bool = False, multiview: bool = False):
                """Each source's search on its lines (`source_lines`; again=True: the second search, with its own
                nets where the file has them; multiview=True: with the correlation averaged over all the sources)
                -> the candidates' depths, confidences, ΔD and valid masks, [N, H, W] each."""
                out = []
                for si, s in enumerate(srcs):
                    msg[0] = f"view {vi + 1}/{len(plan)} {r}: source {si + 1}/{len(srcs)}"
                    others = [(feats[o], lines[oi]) for oi, o in enumerate(srcs) if oi != si] if multiview else None
                    res, conf = estimate_depth(net, feats[r], feats[s], lines[si], opts, cancel=cancel,
                                               on_iteration=on_iteration, again=again, others=others)
                    out.append((res.depth[0], conf[0], res.delta_depth[0], res.valid[0]))
                return tuple(torch.stack(x) for x in zip(*out))

            start = torch.tensor([d0], dtype=torch.float64, device=device)
            lines = source_lines(start)
            cands = search_sources(lines)
            if opts.multiview and len(srcs) > 1:
                # each source also searched with the multi-view correlation: its candidate beside the pair's
                # (not instead: alone, the sources' errors become alike and the fusion loses more than they
                # gain; MODEL.md, Session 29)
                cands = tuple(torch.cat(x) for x in zip(cands, search_sources(lines, multiview=True)))
            fd, fc = fuse_view(net, ref, config.fusion, *cands, last=not opts.second_search)
            if opts.second_search:
                # the first round's depth map (before the β filter, so no run's β changes it) as each
                # pixel's start; each source's pixel keeps the more confident of its two estimates
                start = torch.where(fd > 0, fd.double(), start.view(1, 1))[None]
                again = search_sources(source_lines(start), again=True)
                # each of a source's first-round candidates (the pair's, the multi-view one) against its second:
                # [candidates per source, sources, H, W] against [1, sources, H, W], broadcast
                per = lambda x: x.view(-1, len(srcs), *x.shape[1:])  # noqa: E731
                pick = per(again[1]) > per(cands[1])
                cands = tuple(torch.where(pick, per(b), per(a)).flatten(0, 1) for a, b in zip(cands, again))
                fd, fc = fuse_view(net, ref, config.fusion, *cands)
            cand_d, cand_c, cand_dd, _ = cands
            # before the β filter: the cross-view consensus reads every reference's whole map (finish_views)
            vr = ViewResult(r, fd.float().cpu().numpy(), fc.float().cpu().numpy(), ref.K.copy(),
                            ref.cam_from_world.copy(), ref.image, list(srcs), time.time() - t0)
            if keep_candidates:
                # with the multi-view correlation each source has two: the pair's, then the multi-view one
                vr.candidates = [dict(source=s, depth=d.float().cpu().numpy(), confidence=c.float().cpu().numpy(),
                                      delta_depth=dd.float().cpu().numpy(), K=prepared[s].K.copy(),
                                      cam_from_world=prepared[s].cam_from_world.copy())
                                 for s, d, c, dd in zip(srcs * (len(cand_d) // len(srcs)), cand_d, cand_c, cand_dd)]
            results.append(vr)
            log.info("%s: %.1f s", r, time.time() - t0)
    feats.clear()
    finish_views(results, scene, config, report)
    fused = None
    if config.fusion.fuse_all and len(results) > 1:
        report(1.0, "fusing views")
        fused, _ = fuse_views([dict(depth=v.depth, confidence=v.confidence, image=v.image, K=v.K,
                                    cam_from_world=v.cam_from_world) for v in results], config.fusion)
    elif results:
        fused = results[0].points
    summary = dict(
        config=config.to_dict(), device=str(device), refs=[v.name for v in results],
        sources={v.name: v.sources for v in results},
        initial_depth={r: d0 for r, _, d0 in plan},
        initial_depth_source=start_sources,
        seconds_per_view={v.name: round(v.seconds, 3) for v in results},
        seconds_total=round(time.time() - t_start, 3),
        peak_rss_gb=_peak_rss_gb(),
        peak_cuda_gb=round(torch.cuda.max_memory_allocated() / 1024 ** 3, 3) if device.type == "cuda" else None,
        points_per_view={v.name: len(v.points) for v in results},
        fused_points=len(fused) if fused is not None else 0,
        resolution={v.name: [int(v.depth.shape[1]), int(v.depth.shape[0])] for v in results},
        camera_refinement=refinement.to_dict() if refinement is not None else None,
    )
    return ReconstructionResult(results, fused if fused is not None else PointCloud.empty(), summary,
                                refined_scene=scene if refined else None)
