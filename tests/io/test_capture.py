"""The capture folder: writing is atomic and complete, reading checks structure, bad data is named."""
import json

import numpy as np
import pytest

from _support import cli
from deep4d_addon.io import capture_format
from deep4d_addon.io.capture import Capture
from deep4d_addon.io.capture_writer import CaptureWriter
from deep4d_addon.io.frame_array import FrameArray
from deep4d_addon.core.errors import Deep4DError

V, J, T, S = 5, 3, 4, 8


def topology():
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4]], dtype=np.int32)
    uv = np.random.default_rng(0).random((3, 3, 2)).astype(np.float32)
    return faces, uv


def frame(t, seed=0):
    rng = np.random.default_rng(seed * 100 + t)
    return (rng.normal(size=(V, 3)).astype(np.float32), rng.normal(size=(J, 3)).astype(np.float32),
            rng.integers(0, 256, size=(S, S, 3), dtype=np.uint8))


def write_capture(path, names=("walk",), frames=T, seed=0, **kw):
    faces, uv = topology()
    with CaptureWriter(path, fps=30, joints=["a", "b", "c"], parents=[-1, 0, 1], faces=faces, uv=uv,
                       texture_size=(S, S), **kw) as w:
        for n in names:
            seq = w.add_sequence(n, frames)
            for t in range(frames):
                v, j, tex = frame(t, seed)
                seq.write_frame(t, vertices=v, joints=j, texture=tex)
    return path


def test_round_trip(tmp_path):
    path = write_capture(tmp_path / "cap", names=("walk", "run"))
    cap = Capture.open(path)
    meta = json.loads((path / "capture.json").read_text())
    assert meta["format"] == "deep4d-capture" and meta["version"] == 1 and meta["units"] == "m"
    assert meta["sequences"] == [{"name": "walk", "frames": T}, {"name": "run", "frames": T}]
    assert cap.joint_names == ["a", "b", "c"] and cap.parents == [-1, 0, 1] and cap.texture_size == (S, S)
    v, j, tex = frame(2)
    np.testing.assert_array_equal(cap.vertices("run")[2], v)
    np.testing.assert_array_equal(cap.joints("walk")[2], j)
    np.testing.assert_array_equal(cap.texture("walk", 2), tex)
    assert isinstance(cap.vertices("walk"), FrameArray)      # read a frame at a time, no memory map
    assert (path / "walk" / "textures" / "000003.png").is_file()
    cap.validate(decode_textures=True)
    assert not list(tmp_path.glob(".*")), "temporary folders left behind"


def test_failure_midway_leaves_nothing(tmp_path):
    faces, uv = topology()
    with pytest.raises(RuntimeError):
        with CaptureWriter(tmp_path / "cap", fps=30, joints=["a", "b", "c"], parents=[-1, 0, 1], faces=faces,
                           uv=uv, texture_size=(S, S)) as w:
            seq = w.add_sequence("walk", T)
            v, j, tex = frame(0)
            seq.write_frame(0, vertices=v, joints=j, texture=tex)
            raise RuntimeError("crash while importing")
    assert list(tmp_path.iterdir()) == []


def test_incomplete_sequence_is_refused(tmp_path):
    faces, uv = topology()
    with pytest.raises(Deep4DError, match="frame 1 was never written"):
        with CaptureWriter(tmp_path / "cap", fps=30, joints=["a", "b", "c"], parents=[-1, 0, 1], faces=faces,
                           uv=uv, texture_size=(S, S)) as w:
            seq = w.add_sequence("walk", T)
            v, j, tex = frame(0)
            seq.write_frame(0, vertices=v, joints=j, texture=tex)
    assert not (tmp_path / "cap").exists()


def test_append_keeps_existing_and_failed_append_changes_nothing(tmp_path):
    path = write_capture(tmp_path / "cap")
    before = (path / "capture.json").read_bytes()
    with pytest.raises(Deep4DError, match="already exists"):
        write_capture(path, names=("walk",), append=True)
    assert (path / "capture.json").read_bytes() == before
    write_capture(path, names=("jump",), append=True, seed=3)
    cap = Capture.open(path)
    assert cap.sequence_names == ["walk", "jump"]
    np.testing.assert_array_equal(cap.vertices("jump")[1], frame(1, 3)[0])
    np.testing.assert_array_equal(cap.vertices("walk")[1], frame(1, 0)[0])
    assert not [p for p in path.iterdir() if p.name.startswith(".")]


def test_existing_folder_is_not_overwritten_by_default(tmp_path):
    path = write_capture(tmp_path / "cap")
    with pytest.raises(Deep4DError, match="already exists"):
        write_capture(path)
    write_capture(path, overwrite=True, seed=5)
    np.testing.assert_array_equal(Capture.open(path).vertices("walk")[0], frame(0, 5)[0])


def test_vertex_count_mismatch_names_frame(tmp_path):
    faces, uv = topology()
    with pytest.raises(Deep4DError, match="walk.obj.*4 vertices, expected 5"):
        with CaptureWriter(tmp_path / "cap", fps=30, joints=["a", "b", "c"], parents=[-1, 0, 1], faces=faces,
                           uv=uv, texture_size=(S, S)) as w:
            seq = w.add_sequence("walk", T)
            v, j, tex = frame(0)
            seq.write_frame(0, vertices=v, joints=j, texture=tex)
            seq.write_frame(1, vertices=v[:4], joints=j, texture=tex, source="walk.obj (frame 1)")


def test_nan_is_refused_with_vertex_index(tmp_path):
    faces, uv = topology()
    with pytest.raises(Deep4DError, match="frame 0.*vertex 2 is NaN"):
        with CaptureWriter(tmp_path / "cap", fps=30, joints=["a", "b", "c"], parents=[-1, 0, 1], faces=faces,
                           uv=uv, texture_size=(S, S)) as w:
            v, j, tex = frame(0)
            v[2, 1] = np.nan
            w.add_sequence("walk", 1).write_frame(0, vertices=v, joints=j, texture=tex)


@pytest.mark.parametrize("damage, message", [
    (lambda p: (p / "walk" / "textures" / "000002.png").unlink(), r"000002.png: texture missing"),
    (lambda p: np.save(p / "walk" / "vertices.npy", np.zeros((T + 1, V, 3), np.float32)), r"5 frames, capture.json says 4"),
    (lambda p: np.save(p / "walk" / "vertices.npy", np.full((T, V, 3), np.inf, np.float32)), r"vertices.npy: NaN or infinite value in frame 0"),
    (lambda p: np.save(p / "walk" / "joints.npy", np.zeros((T, 2, 3), np.float32)), r"joints.npy: shape \(4, 2, 3\)"),
    (lambda p: _edit_meta(p, version=2), r"schema version 2 is newer"),
    (lambda p: _edit_meta(p, format="something"), r"not a Deep4D capture"),
    (lambda p: _edit_meta(p, texture_size=[16, 16]), r"texture is 8x8, capture.json says 16x16"),
    (lambda p: (p / "capture.json").write_text("{broken"), r"capture.json: unreadable JSON"),
    (lambda p: (p / "topology.npz").unlink(), r"topology.npz: missing"),
])
def test_damaged_capture_gives_a_clear_error(tmp_path, damage, message):
    path = write_capture(tmp_path / "cap")
    damage(path)
    with pytest.raises(Deep4DError, match=message):
        Capture.open(path).validate()


def _edit_meta(path, **changes):
    meta = json.loads((path / "capture.json").read_text())
    meta.update(changes)
    (path / "capture.json").write_text(json.dumps(meta))


def test_inspect_cli_prints_summary(tmp_path):
    path = write_capture(tmp_path / "cap", names=("walk", "run"))
    r = cli("inspect", path)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["vertices"] == V and info["joints"] == J and info["frames"] == 2 * T
    assert info["texture_size"] == [S, S] and [s["name"] for s in info["sequences"]] == ["walk", "run"]
    assert info["bytes_on_disk"] > 0


def test_inspect_cli_bad_input_is_one_line(tmp_path):
    r = cli("inspect", tmp_path / "nope")
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "capture folder not found" in r.stderr
    assert "Traceback" not in r.stderr


def test_sequence_names_are_checked():
    for bad in ("", "a/b", "../x", "textures", " x"):
        with pytest.raises(Deep4DError):
            capture_format.check_sequence_name(bad)
    assert capture_format.check_sequence_name("walk_01") == "walk_01"
