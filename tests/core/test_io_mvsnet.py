"""MVSNet folders, pair.txt and pairs.txt on real files."""
import os

import numpy as np
import pytest

from dels_blender.core.errors import DelsError
from dels_blender.core.io.colmap import read_colmap
from dels_blender.core.io.mvsnet import (read_cam_txt, read_mvsnet, read_pair_txt, read_pairs,
                                         read_pairs_list, write_mvsnet)
from dels_blender.core.scene import Scene


def _sun3d(shared_data):
    root = shared_data("sun3d_room")
    return root, read_colmap(os.path.join(root, "sparse"), os.path.join(root, "images"))


def test_sun3d_pair_txt_matches_pairs_list(shared_data):
    root, scene = _sun3d(shared_data)
    a = read_pair_txt(os.path.join(root, "pair.txt"), scene.names())
    b = read_pairs_list(os.path.join(root, "pairs.txt"), scene.names())
    assert len(a) == 20 and a == b
    assert a["frame-000940.png"] == ["frame-000984.png", "frame-000979.png",
                                     "frame-000982.png", "frame-000976.png"]
    assert read_pairs(os.path.join(root, "pair.txt"), scene.names()) == a
    assert read_pairs(os.path.join(root, "pairs.txt"), scene.names()) == a


def test_write_read_round_trip(shared_data, tmp_path):
    _, scene = _sun3d(shared_data)
    sub = Scene(views=scene.views[:6])
    sub.pairs = {sub.views[0].name: [sub.views[2].name, sub.views[1].name],
                 sub.views[3].name: [sub.views[5].name]}
    names = write_mvsnet(sub, str(tmp_path))
    assert names == [f"{i:08d}.png" for i in range(6)]
    assert os.path.isfile(tmp_path / "cams" / "00000003_cam.txt")
    back = read_mvsnet(str(tmp_path))
    assert back.names() == names
    for v, w in zip(sub.views, back.views):
        np.testing.assert_allclose(w.K, v.K, rtol=1e-15)
        np.testing.assert_allclose(w.cam_from_world, v.cam_from_world, rtol=1e-15)
        assert (w.width, w.height) == (v.width, v.height) == (640, 480)
        assert len(w.points3D) == 0
        d = v.point_depths()
        np.testing.assert_allclose(w.depth_range, (d.min(), d.max()), rtol=1e-12)
    assert back.pairs == {"00000000.png": ["00000002.png", "00000001.png"],
                          "00000003.png": ["00000005.png"]}


def test_write_without_pairs_uses_view_selection(shared_data, tmp_path):
    _, scene = _sun3d(shared_data)
    sub = Scene(views=scene.views[:5])
    write_mvsnet(sub, str(tmp_path), num_sources=3)
    back = read_mvsnet(str(tmp_path))
    assert set(back.pairs) == set(back.names())
    for ref, srcs in back.pairs.items():
        assert 1 <= len(srcs) <= 3 and ref not in srcs


def _cam_text(E, K, depth_line=None):
    s = "extrinsic\n" + "\n".join(" ".join(f"{x:.10g}" for x in r) for r in E)
    s += "\n\nintrinsic\n" + "\n".join(" ".join(f"{x:.10g}" for x in r) for r in K)
    if depth_line:
        s += "\n\n" + depth_line
    return s + "\n"


def test_cam_file_depth_lines(tmp_path):
    E = np.eye(4)
    E[:3, 3] = [0.1, -0.2, 0.3]
    K = np.array([[361.54, 0, 82.9], [0, 360.39, 66.38], [0, 0, 1]])
    p = tmp_path / "c.txt"
    for line, expect in [(None, None), ("425 2.5", (425.0, 425 + 2.5 * 191)),
                         ("425 2.5 100", (425.0, 425 + 2.5 * 99)),
                         ("425 2.65 192 933.8", (425.0, 933.8))]:
        p.write_text(_cam_text(E, K, line))
        E2, K2, rng = read_cam_txt(str(p))
        np.testing.assert_allclose(E2, E)
        np.testing.assert_allclose(K2, K)
        assert rng == (pytest.approx(expect) if expect else None)
    p.write_text("extrinsic\n1 0 0\n")
    with pytest.raises(DelsError, match="4x4"):
        read_cam_txt(str(p))
    p.write_text(_cam_text(E, K).replace("intrinsic", "intrinsics_missing"))
    with pytest.raises(DelsError, match="intrinsic"):
        read_cam_txt(str(p))
    E_bad = E.copy()
    E_bad[0, 0] = 2.0
    p.write_text(_cam_text(E_bad, K))
    with pytest.raises(DelsError, match="rotation"):
        read_cam_txt(str(p))


def test_folder_errors(shared_data, tmp_path):
    with pytest.raises(DelsError, match="not found"):
        read_mvsnet(str(tmp_path / "nope"))
    os.makedirs(tmp_path / "a" / "images")
    with pytest.raises(DelsError, match="cams"):
        read_mvsnet(str(tmp_path / "a"))
    _, scene = _sun3d(shared_data)
    write_mvsnet(Scene(views=scene.views[:3]), str(tmp_path / "b"))
    os.remove(tmp_path / "b" / "cams" / "00000001_cam.txt")
    with pytest.raises(DelsError, match="00000001_cam.txt"):
        read_mvsnet(str(tmp_path / "b"))


def test_pair_file_errors(tmp_path):
    names = ["a.png", "b.png", "c.png"]
    p = tmp_path / "pair.txt"
    p.write_text("1\n0\n2 1 10.0 7 5.0\n")
    with pytest.raises(DelsError, match=r"pair.txt:3: view index 7"):
        read_pair_txt(str(p), names)
    p.write_text("2\n0\n2 1 10.0 2 5.0\n")
    with pytest.raises(DelsError, match="says 2 references"):
        read_pair_txt(str(p), names)
    p.write_text("1\n0\n3 1 10.0 2 5.0\n")
    with pytest.raises(DelsError, match="says 3 sources"):
        read_pair_txt(str(p), names)
    p.write_text("1\n0\n2 1 10.0 2 5.0\n")
    assert read_pair_txt(str(p), names) == {"a.png": ["b.png", "c.png"]}
    q = tmp_path / "pairs.txt"
    q.write_text("# comment\na.png b.png c.png\n\nb.png x.png\n")
    with pytest.raises(DelsError, match=r"pairs.txt:4: unknown image 'x.png'"):
        read_pairs_list(str(q), names)
    assert read_pairs_list(str(q)) == {"a.png": ["b.png", "c.png"], "b.png": ["x.png"]}
