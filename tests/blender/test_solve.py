"""Solve cameras from photos (pycolmap) and import them; cancel leaves the scene as it was."""
import numpy as np
import bpy

from . import harness as h


def _photos(tmp_path):
    from dels_blender import deps
    if not deps.have("pycolmap") or not deps.have("cv2"):
        h.skip("pycolmap / opencv missing")
    return h.synth_scene(tmp_path / "s", **h.SOLVABLE)


def test_solve_photos_gives_the_cameras_up_to_similarity(tmp_path):
    from dels_blender.bridge import camera as bc
    d = _photos(tmp_path)
    scene = h.fresh()
    assert bpy.ops.dels.solve_photos(directory=d["images"]) == {"FINISHED"}
    cams = sorted((o for o in scene.objects if o.type == "CAMERA"), key=lambda o: o.name)
    assert [o.name for o in cams] == [n[:-4] for n in d["names"]]
    got = np.stack([np.linalg.inv(bc.cam_from_world_from_blender(o.matrix_world))[:3, 3] for o in cams])
    true = np.stack([np.linalg.inv(T)[:3, 3] for _, T in d["cams"]])
    dg = np.linalg.norm(got[:, None] - got[None], axis=2)
    dt = np.linalg.norm(true[:, None] - true[None], axis=2)
    iu = np.triu_indices(len(cams), 1)
    ratio = dg[iu] / dt[iu]
    assert ratio.std() / ratio.mean() < 0.03, ratio
    for o, (K_true, _) in zip(cams, d["cams"]):
        K, w, hh = bc.camera_intrinsics(scene, o)
        assert (w, hh) == (320, 240) or abs(w - 320) < 8
        # one camera per photo (the views differ in focal length); self-calibrated focal lengths
        assert abs(K[0, 0] / K_true[0, 0] - 1) < 0.08, (K, K_true)
        assert bc.background_image(o) is not None
    assert [o for o in scene.objects if o.get("dels_sparse")]


def test_solve_photos_cancel_and_bad_input(tmp_path):
    from dels_blender.operators.cameras import DELS_OT_solve_photos
    d = _photos(tmp_path)
    h.fresh()
    with h.expect_error("not found"):
        bpy.ops.dels.solve_photos(directory=str(tmp_path / "nope"))
    empty = tmp_path / "empty"
    empty.mkdir()
    with h.expect_error("at least two photos"):
        bpy.ops.dels.solve_photos(directory=str(empty))
    before = h.snapshot()
    DELS_OT_solve_photos.cancel_hook = lambda: True
    try:
        assert bpy.ops.dels.solve_photos(directory=d["images"]) == {"CANCELLED"}
    finally:
        DELS_OT_solve_photos.cancel_hook = None
    assert h.snapshot() == before
