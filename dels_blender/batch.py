"""Batch entry: reconstruct headless and save a .blend and a .ply.

    blender -b [scene.blend] --python dels_blender/batch.py -- \\
        (--colmap MODEL_DIR [--images IMAGE_DIR] | --photos PHOTO_DIR) \\
        [--refs a.png,b.png | --refs all] [--blend out.blend] [--ply out.ply] \\
        [--output points|mesh|both] [--max-size 640] [--sources 6] [--iterations paper] \\
        [--preset full|fast] [--no-subpartition] [--no-refiner] [--no-second-search] [--no-multiview] [--no-propagation] [--no-plane-fill] [--no-smoothing] [--no-weak-fill] [--no-edge-select] [--no-cross-view] [--paper-fusion] [--refine-cameras] [--beta 0.1] [--device auto|cpu|cuda] [--weights FILE] \\
        [--threads N]

The bundled sample scene, all views as references (the README's main job):

    python dels_blender/batch.py -- --colmap dels_blender/samples/synth_room/sparse \\
        --images dels_blender/samples/synth_room/images --output both \\
        --blend out/sample.blend --ply out/sample.ply

Without --colmap/--photos the cameras of the opened .blend are used. With the PyPI `bpy`
module the same runs as `python dels_blender/batch.py -- ...`. Exits 0 on success and 1 with a
one-line message on failure. It only drives the public operators (dels.import_colmap,
dels.solve_photos, dels.reconstruct), as any batch script can.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import time


def _package_parent() -> str:
    """The folder that holds this add-on's package (the checkout, or the installed extension's repository)."""
    return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _core_switches():
    """The core's table of pipeline switches (dels_blender.core.switches; no bpy): imported from this package, or,
    where this file runs as a script, from the package folder beside it."""
    if __package__:
        return importlib.import_module(__package__ + ".core.switches")
    if _package_parent() not in sys.path:
        sys.path.insert(0, _package_parent())
    return importlib.import_module("dels_blender.core.switches")


def _parser():
    p = argparse.ArgumentParser(prog="dels_blender/batch.py", description=__doc__.split("\n")[0])
    src = p.add_mutually_exclusive_group()
    src.add_argument("--colmap", help="COLMAP model folder (cameras, images, points3D)")
    src.add_argument("--photos", help="folder of photos to solve cameras from (pycolmap)")
    p.add_argument("--images", help="image folder of the COLMAP model (default: guessed)")
    p.add_argument("--refs", default="all",
                   help="comma separated reference image or camera names, or 'all' (default)")
    p.add_argument("--blend", help="save the result as this .blend")
    p.add_argument("--ply", help="write the fused points (or all points) as this .ply")
    p.add_argument("--output", choices=["points", "mesh", "both"], default="points")
    p.add_argument("--max-size", type=int, default=None)
    p.add_argument("--sources", type=int, default=None)
    p.add_argument("--iterations", default=None, help="iteration preset (paper, fast, thorough)")
    _core_switches().add_switches(p, preset_default=None)
    p.add_argument("--refine-cameras", nargs="?", const="on", default=None, choices=("off", "auto", "on"),
                   help="re-estimate the poses against the photos before reconstructing (pycolmap), for "
                        "cameras from a tracker, a phone or another program: 'on' (the flag alone), 'auto' "
                        "(only where the photos disagree with the cameras; the panel's default) or 'off'")
    p.add_argument("--beta", type=float, default=None)
    p.add_argument("--no-fuse", action="store_true", help="skip the fused multi-view cloud")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default=None)
    p.add_argument("--weights", default=None)
    p.add_argument("--threads", type=int, default=None)
    return p


def _addon_module():
    """The DELS add-on's package, enabled: an installed extension when there is one, else this
    checkout (the folder above this file goes on sys.path)."""
    import addon_utils
    import bpy
    for name in bpy.context.preferences.addons.keys():
        if name == "dels_blender" or name.endswith(".dels_blender"):
            return name
    if _package_parent() not in sys.path:
        sys.path.insert(0, _package_parent())
    bpy.context.preferences.use_preferences_save = False
    if addon_utils.enable("dels_blender", default_set=True) is None:
        raise RuntimeError("could not enable the dels_blender add-on")
    return "dels_blender"


class BatchError(Exception):
    pass


def _op(fn, **kw):
    try:
        res = fn(**kw)
    except RuntimeError as e:      # operators report errors as RuntimeError("Error: ...")
        msg = str(e).strip().splitlines()
        raise BatchError((msg[0] if msg else "failed").removeprefix("Error: ")) from None
    if "FINISHED" not in res:
        raise BatchError(f"{fn.idname_py()} was cancelled")
    return res


def _export_ply(path, objects):
    import bpy
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    for o in objects:
        o.select_set(True)
    bpy.context.view_layer.objects.active = objects[0]
    props = bpy.ops.wm.ply_export.get_rna_type().properties.keys()
    kw = dict(filepath=path, export_selected_objects=True, apply_modifiers=False,
              export_colors="SRGB", export_normals=False, export_uv=False,
              export_attributes=True, ascii_format=False)
    _op(bpy.ops.wm.ply_export, **{k: v for k, v in kw.items() if k in props})


def run(argv) -> None:
    import bpy
    args = _parser().parse_args(argv)
    addon = _addon_module()
    t0 = time.time()
    if args.colmap:
        _op(bpy.ops.dels.import_colmap, directory=os.path.abspath(args.colmap),
            image_directory=os.path.abspath(args.images) if args.images else "")
    elif args.photos:
        _op(bpy.ops.dels.solve_photos, directory=os.path.abspath(args.photos))
    scene = bpy.context.scene
    cams = [o for o in scene.objects if o.type == "CAMERA"]
    if not cams:
        raise BatchError("no cameras: give --colmap or --photos, or open a .blend with cameras")
    s = scene.dels_settings
    s.output = args.output.upper()
    s.fuse_all = not args.no_fuse
    if args.max_size is not None:
        s.max_size = args.max_size
    if args.sources is not None:
        s.num_sources = args.sources
    if args.iterations is not None:
        s.iterations = args.iterations
    if args.beta is not None:
        s.beta = args.beta
    if args.preset is not None:
        # a preset sets every switched step (on unless it turns it off); the --no-... flags then turn off more.
        # Without one the opened file's settings stay, as for every other option not given
        s.apply_preset(args.preset)
    setting_of = importlib.import_module(addon + ".properties").SWITCH_SETTINGS
    for field in _core_switches().fields_off(args):
        setattr(s, setting_of[field], False)
    if args.refine_cameras is not None:
        s.refine_cameras = args.refine_cameras.upper()
    prefs = bpy.context.preferences.addons[addon].preferences
    if args.device is not None:
        s.device = args.device
    if args.weights is not None:
        prefs.weights_path = os.path.abspath(args.weights)
    if args.threads is not None:
        prefs.threads = args.threads
    use_all = args.refs.strip().lower() == "all"
    if not use_all:
        wanted = [r.strip() for r in args.refs.split(",") if r.strip()]
        by_name = {}
        for o in cams:
            by_name[o.name] = o
            if o.get("dels_image_name"):
                by_name[o["dels_image_name"]] = o
        missing = [r for r in wanted if r not in by_name]
        if missing:
            raise BatchError(f"reference(s) not found among the cameras: {', '.join(missing)}")
        for o in scene.objects:
            o.select_set(False)
        for r in wanted:
            by_name[r].select_set(True)
        bpy.context.view_layer.objects.active = by_name[wanted[0]]
    before = {c.name for c in bpy.data.collections}
    _op(bpy.ops.dels.reconstruct, use_all_cameras=use_all)
    new = [c for c in bpy.data.collections if c.name not in before
           and c.name.startswith("DELS Reconstruction")]
    if not new:
        raise BatchError("reconstruct made no result collection")
    coll = new[0]
    if args.ply:
        fused = [o for o in coll.objects if o.name.startswith("DELS fused points")]
        pts = fused or [o for o in coll.objects if o.name.startswith("DELS points")]
        if not pts:
            raise BatchError("no points to write to the .ply")
        os.makedirs(os.path.dirname(os.path.abspath(args.ply)) or ".", exist_ok=True)
        _export_ply(os.path.abspath(args.ply), pts)
        print(f"[DELS batch] wrote {args.ply}", flush=True)
    if args.blend:
        os.makedirs(os.path.dirname(os.path.abspath(args.blend)) or ".", exist_ok=True)
        _op(bpy.ops.wm.save_as_mainfile, filepath=os.path.abspath(args.blend))
        print(f"[DELS batch] wrote {args.blend}", flush=True)
    print(f"[DELS batch] done in {time.time() - t0:.1f} s: '{coll.name}' with "
          f"{len(coll.objects)} objects", flush=True)


def main(argv=None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    try:
        run(argv)
    except BatchError as e:
        print(f"[DELS batch] error: {e}", file=sys.stderr, flush=True)
        return 1
    except SystemExit as e:        # argparse
        return int(e.code or 0) if isinstance(e.code, int) else 1
    except Exception as e:
        import traceback
        traceback.print_exc()
        print(f"[DELS batch] error: {type(e).__name__}: {e}".splitlines()[0], file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == "__main__":
    code = main()
    if code:
        sys.exit(code)
