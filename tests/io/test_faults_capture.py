"""Fault corpus, captures: what is written, what is read back, and the numbers, indices and names in between
(issue 9, items 4, 9, 10, 13 and 15).

Every case generates its inputs under tmp_path.  A command-line case runs ``python -m deep4d_addon ARGS`` and
checks the exit status (2), that stderr is exactly one line, ``error: <message>``, and that the whole tree
(every input, the capture saved before the command, no temporary folder left behind) is byte-identical
afterwards.  In-process cases check the exact Deep4DError message and the same tree.

The rules under test:

* item 4: captures are written with ordinary writes and read a frame at a time with ordinary reads (no
  memory map): a full disk is an error naming the file with the build folder removed, and a file that
  changed on disk after the capture was opened is an error naming it, never a SIGBUS.  The disk-full cases
  use an in-process monkeypatch of ``os.pwrite`` (the writer's one write call) and, where unprivileged
  user namespaces allow it, a real 256 KiB tmpfs mounted in one (``unshare -rm``).
* item 9: every number from a flag or a file is checked for type, range and finiteness where it enters, and
  the writer runs the reader's own checks on what it is about to write.
* item 10: index checks are two-sided (one check, ``checks.check_index_range``).
* item 13: a manifest names files inside its folder only, and no file of a capture or model folder may
  resolve (links followed) outside it.
* item 15: each message names the real file, field and reason; a file name that is not valid UTF-8 shows
  U+FFFD for each undecodable byte.
"""
import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from _support import ROOT, cli, run_blender_script, tree_digest
from deep4d_addon.core import checks
from deep4d_addon.io import importers, objio
from deep4d_addon.io.capture import Capture
from deep4d_addon.io.capture_writer import CaptureWriter
from deep4d_addon.core.errors import Deep4DError

T = 4
HELP = "(see python -m deep4d_addon import --help)"


def grid(n: int = 3):
    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    verts = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], axis=1)
    faces = np.array([[r * n + c, r * n + c + 1, r * n + c + n + 1] for r in range(n - 1) for c in range(n - 1)] +
                     [[r * n + c, r * n + c + n + 1, r * n + c + n] for r in range(n - 1) for c in range(n - 1)],
                     np.int32)
    return verts, faces


def mesh_folder(folder: Path, frames: int = T, n: int = 3) -> Path:
    """frame_0000.obj ... of an n x n grid, no textures (a shape-only capture)."""
    folder.mkdir(parents=True)
    verts, faces = grid(n)
    for t in range(frames):
        v = verts.copy()
        v[:, 2] = 0.1 * np.sin(3 * v[:, 0] + t)
        objio.write_obj(folder / f"frame_{t:04d}.obj", v, faces)
    return folder


def saved_capture(tmp: Path, name: str = "saved", frames: int = T, n: int = 3, **kw) -> Path:
    """A capture saved before the command under test (sequence 'walk')."""
    src = mesh_folder(tmp / f"{name}_src", frames, n)
    importers.import_mesh_folder(src, tmp / name, name="walk", **kw)
    return tmp / name


def vertices_file(cap: Path) -> Path:
    return cap / "walk" / "vertices.npy"


def run_cli_case(tmp: Path, args, expected: str):
    """``python -m deep4d_addon ARGS`` (progress as JSON on stdout, so stderr holds errors alone): status 2,
    stderr exactly ``error: EXPECTED``, the tree under ``tmp`` byte-identical."""
    args = [*args, "--json-progress"] if args[0] in ("import", "validate", "eval") else list(args)
    before = tree_digest(tmp)
    r = cli(*args)
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr == f"error: {expected}\n", r.stderr
    assert tree_digest(tmp) == before, "files changed, vanished or were left behind"


# -- item 4: full disks and files changed under a reader ---------------------------------------------------

_REAL_PWRITE = getattr(os, "pwrite", None)


def _fill_disk_after(monkeypatch, budget: int):
    """``os.pwrite`` (what the capture writer writes through) raises ENOSPC once ``budget`` more bytes are
    written."""
    if _REAL_PWRITE is None:
        pytest.skip("no os.pwrite here (the writer seeks and writes instead)")
    real = _REAL_PWRITE
    left = [budget]

    def pwrite(fd, data, offset):
        n = memoryview(data).nbytes
        if n > left[0]:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        left[0] -= n
        return real(fd, data, offset)
    monkeypatch.setattr(os, "pwrite", pwrite)


def test_a_full_disk_is_an_error_naming_the_file_and_leaves_the_folder_clean(tmp_path, monkeypatch, capsys):
    saved = saved_capture(tmp_path)
    src = mesh_folder(tmp_path / "src", frames=8, n=10)
    before = tree_digest(tmp_path)
    _fill_disk_after(monkeypatch, 2000)
    with pytest.raises(Deep4DError) as e:
        importers.import_mesh_folder(src, saved, name="walk", overwrite=True)
    assert str(e.value) == f"{saved}/walk/vertices.npy: cannot write (No space left on device)"
    assert tree_digest(tmp_path) == before
    # Appending: the sequence is built inside the capture (hidden); nothing of it may remain.
    more = mesh_folder(tmp_path / "more", frames=40)
    before = tree_digest(tmp_path)
    _fill_disk_after(monkeypatch, 2000)
    with pytest.raises(Deep4DError) as e:
        importers.import_mesh_folder(more, saved, name="run", append=True)
    assert str(e.value) == f"{saved}/run/vertices.npy: cannot write (No space left on device)"
    assert tree_digest(tmp_path) == before
    # The command line, in the same process: status 2, one line, nothing changed.
    from deep4d_addon import cli as cli_module
    _fill_disk_after(monkeypatch, 2000)
    assert cli_module.main(["import", str(src), str(tmp_path / "new"), "--name", "walk", "--json-progress"]) == 2
    assert capsys.readouterr().err == f"error: {tmp_path}/new/walk/vertices.npy: cannot write (No space left " \
                                      "on device)\n"
    assert tree_digest(tmp_path) == before


def _unshare_available() -> bool:
    if not shutil.which("unshare") or sys.platform != "linux":
        return False
    try:
        return subprocess.run(["unshare", "-rm", "true"], capture_output=True, timeout=30).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@pytest.mark.skipif(not _unshare_available(), reason="no unprivileged user and mount namespaces here")
def test_a_real_full_tmpfs_is_exit_2_and_one_line(tmp_path):
    """A 256 KiB tmpfs in a user namespace, a 290 KB capture written into it by the command line."""
    src = mesh_folder(tmp_path / "src", frames=60, n=20)
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    before = tree_digest(tmp_path)
    script = ('mount -t tmpfs -o size=256k tmpfs "$1" || exit 99; "$2" -m deep4d_addon import "$3" "$1/cap" '
              '--name walk --landmarks 3 --json-progress >/dev/null; echo "status $?"; ls -A "$1"')
    r = subprocess.run(["unshare", "-rm", "sh", "-c", script, "sh", str(mnt), sys.executable, str(src)],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.stderr == f"error: {mnt}/cap/walk/vertices.npy: cannot write (No space left on device)\n", r.stderr
    assert r.stdout == "status 2\n", "the tmpfs was left holding " + r.stdout
    assert tree_digest(tmp_path) == before


def test_the_scene_importer_on_a_full_disk_reports_and_leaves_nothing(blender, tmp_path, monkeypatch):
    import bpy
    bpy.ops.mesh.primitive_plane_add()
    new = tmp_path / "new"
    before = tree_digest(tmp_path)
    _fill_disk_after(monkeypatch, 300)
    with pytest.raises(RuntimeError, match=rf"^Error: {new}/Plane/vertices.npy: cannot write \(No space left "
                                           r"on device\)\n?$"):
        bpy.ops.deep4d.import_scene_sequence(capture_dir=str(new), frame_start=1, frame_end=T, load=False)
    assert tree_digest(tmp_path) == before


def test_a_file_truncated_after_opening_is_an_error_not_a_crash(tmp_path):
    cap_dir = saved_capture(tmp_path, frames=8, n=20)
    cap = Capture.open(cap_dir)
    frame3 = cap.vertices("walk")[3].copy()
    path = vertices_file(cap_dir)
    size = path.stat().st_size
    os.truncate(path, 4096)
    message = (f"{path}: changed on disk since the capture was opened ({size:,} bytes then, 4,096 now); "
               "open the capture again")
    for read in (lambda v: v[3], lambda v: v[1:3], lambda v: v[[0, 5]], lambda v: np.asarray(v), lambda v: v[-1]):
        with pytest.raises(Deep4DError) as e:
            read(cap.vertices("walk"))
        assert str(e.value) == message
    with pytest.raises(Deep4DError, match="changed on disk"):
        cap.validate()
    os.truncate(path, size)                 # the same length again (zeros): readable, no error
    assert cap.vertices("walk")[3].shape == frame3.shape


@pytest.mark.slow
def test_blender_survives_a_truncated_capture_and_names_the_file(tmp_path):
    cap_dir = saved_capture(tmp_path, frames=8, n=20)
    path = vertices_file(cap_dir)
    size = path.stat().st_size
    out = run_blender_script(f"""
        import os, bpy, addon_utils
        bpy.ops.wm.read_factory_settings(use_empty=True)
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.deep4d.import_capture(directory={str(cap_dir)!r})
        obj = bpy.context.active_object
        os.truncate({str(path)!r}, 4096)
        bpy.context.scene.frame_set(obj.deep4d.frame_start + 5)
        print("STATUS", repr(obj.deep4d.status))
        """, tmp=tmp_path)
    expected = (f"{path}: changed on disk since the capture was opened ({size:,} bytes then, 4,096 now); "
                "open the capture again")
    assert f"STATUS {expected!r}" in out, out


def test_a_capture_truncated_before_opening_is_refused(tmp_path):
    cap = saved_capture(tmp_path)
    path = vertices_file(cap)
    size = path.stat().st_size
    os.truncate(path, size - 12)
    run_cli_case(tmp_path, ["validate", cap],
                 f"{path}: {size - 12:,} bytes, its header describes {size:,} (shape (4, 9, 3) float32); the file is "
                 "truncated or damaged")


# -- item 9: numbers from flags and files --------------------------------------------------------------------

def _flag(flag, value, reason):
    def make(tmp):
        saved = saved_capture(tmp)
        src = mesh_folder(tmp / "src")
        return ["import", src, saved, "--overwrite", flag, value], f"argument {flag}: {reason} {HELP}"
    make.__name__ = f"flag {flag} {value}"
    return make


def _skeleton_npy(arr, reason):
    def make(tmp):
        saved = saved_capture(tmp)
        src = mesh_folder(tmp / "src")
        skel = tmp / "skel.npy"
        np.save(skel, arr)
        return ["import", src, saved, "--overwrite", "--skeleton", skel], f"{skel}: {reason}"
    return make


NUMBERS = {
    "--fps 0": _flag("--fps", "0", "must be a positive finite number, got '0'"),
    "--fps -3": _flag("--fps", "-3", "must be a positive finite number, got '-3'"),
    "--fps nan": _flag("--fps", "nan", "must be a positive finite number, got 'nan'"),
    "--fps inf": _flag("--fps", "inf", "must be a positive finite number, got 'inf'"),
    "--fps thirty": _flag("--fps", "thirty", "must be a positive finite number, got 'thirty'"),
    "--scale 0": _flag("--scale", "0", "must be a positive finite number, got '0'"),
    "--scale nan": _flag("--scale", "nan", "must be a positive finite number, got 'nan'"),
    "--landmarks 0": _flag("--landmarks", "0", "must be a whole number of at least 3 (landmarks are placed "
                               "around their centroid), got '0'"),
    "skeleton (T, 0, 3)": _skeleton_npy(np.zeros((T, 0, 3), np.float32),
                                            "joints array has shape (4, 0, 3), expected (frames, joints, 3) with at "
                                            "least one frame and one joint"),
    "complex skeleton": _skeleton_npy(np.ones((T, 2, 3), np.complex128),
                                           "joints hold complex128 values; expected real numbers"),
    "bool skeleton": _skeleton_npy(np.ones((T, 2, 3), bool),
                                        "joints hold bool values; expected real numbers"),
}


@pytest.mark.parametrize("case", list(NUMBERS.values()), ids=list(NUMBERS))
def test_a_bad_number_from_a_flag_or_a_file_is_one_line_naming_it(case, tmp_path):
    args, expected = case(tmp_path)
    run_cli_case(tmp_path, args, expected)


def _writer(tmp, **kw):
    verts, faces = grid()
    args = dict(fps=30.0, joints=["a", "b"], parents=[-1, 0], faces=faces,
                uv=np.zeros((len(faces), 3, 2), np.float32), texture_size=(0, 0))
    args.update(kw)
    return CaptureWriter(tmp / "out", **args)


def _write_one(tmp, frame_vertices=None, frame_joints=None, **kw):
    verts, _ = grid()
    with _writer(tmp, **kw) as w:
        seq = w.add_sequence("walk", 1)
        seq.write_frame(0, vertices=verts if frame_vertices is None else frame_vertices,
                        joints=np.zeros((2, 3)) if frame_joints is None else frame_joints)


WRITER = {
    "fps nan": (lambda tmp: _write_one(tmp, fps=float("nan")),
                     "{out}/capture.json: field 'fps' must be a positive finite number, got nan"),
    "fps 0": (lambda tmp: _write_one(tmp, fps=0),
                   "{out}/capture.json: field 'fps' must be a positive finite number, got 0"),
    "fps '30'": (lambda tmp: _write_one(tmp, fps="30"),
                      "{out}/capture.json: field 'fps' must be a positive finite number, got '30'"),
    "fps True": (lambda tmp: _write_one(tmp, fps=True),
                      "{out}/capture.json: field 'fps' must be a positive finite number, got True"),
    "9.16b inf in an extra field": (lambda tmp: _write_one(tmp, extra={"note": float("inf")}),
                             "{out}/capture.json: field 'note' is not a finite number"),
    "no joints": (lambda tmp: _write_one(tmp, joints=[], parents=[]),
                       "{out}/capture.json: field 'joints' must be a non-empty list of names"),
    "parent 0.5": (lambda tmp: _write_one(tmp, parents=[-1, 0.5]),
                        "{out}/capture.json: parents[1] = 0.5; must be -1 or the index of an earlier joint"),
    "float faces": (lambda tmp: _write_one(tmp, faces=grid()[1] + 0.5),
                         "{out}/topology.npz: faces hold float64 values; expected integers"),
    "complex vertices": (lambda tmp: _write_one(tmp, frame_vertices=grid()[0] * 1j),
                              "sequence 'walk' frame 0: vertices hold complex128 values; expected real numbers"),
    "bool joints": (lambda tmp: _write_one(tmp, frame_joints=np.ones((2, 3), bool)),
                         "sequence 'walk' frame 0: joints hold bool values; expected real numbers"),
    "vertices beyond float32": (lambda tmp: _write_one(tmp, frame_vertices=grid()[0] * 1e300),
                                     "sequence 'walk' frame 0: vertex 1 is too large for float32"),
    "scale 0": (lambda tmp: importers.import_mesh_folder(mesh_folder(tmp / "src"), tmp / "out", scale=0),
                     "scale must be a positive finite number, got 0"),
    "landmarks True": (lambda tmp: importers.import_mesh_folder(mesh_folder(tmp / "src"), tmp / "out",
                                                                     landmarks=True),
                            "landmarks must be a whole number of at least 1, got True"),
}


@pytest.mark.parametrize("case", list(WRITER.values()), ids=list(WRITER))
def test_the_writer_refuses_what_the_reader_would(case, tmp_path):
    run, expected = case
    before = tree_digest(tmp_path)
    with pytest.raises(Deep4DError) as e:
        run(tmp_path)
    assert str(e.value) == expected.format(out=tmp_path / "out")
    after = tree_digest(tmp_path)
    assert {k for k in after if not k.startswith("src")} == {k for k in before if not k.startswith("src")}


# -- item 10: indices ----------------------------------------------------------------------------------------

def _negative_face(tmp):
    cap = saved_capture(tmp)
    verts, faces = grid()
    faces[1, 2] = -1
    with np.load(cap / "topology.npz") as z:
        uv = z["uv"]
    np.savez(cap / "topology.npz", faces=faces, uv=uv)
    return cap, f"{cap}/topology.npz: face 1 refers to vertex -1, outside 0..8"


def _negative_landmark(tmp):
    cap = saved_capture(tmp, landmarks=3)
    meta = json.loads((cap / "capture.json").read_text())
    meta["landmarks"][0] = -1
    (cap / "capture.json").write_text(json.dumps(meta))
    return cap, f"{cap}/capture.json: landmark 0 refers to vertex -1, outside 0..8"


def _validate(make):
    def case(tmp):
        cap, msg = make(tmp)
        return ["validate", "--decode", cap], msg
    return case


def _import_copy(make):
    def case(tmp):
        cap, msg = make(tmp)
        return ["import", cap, tmp / "copy"], msg
    return case


def _train(make):
    def case(tmp):
        cap, msg = make(tmp)
        return ["train", cap, tmp / "model", "--preset", "tiny", "--epochs", "1"], msg
    return case


def _append(make):
    def case(tmp):
        cap, msg = make(tmp)
        return ["import", mesh_folder(tmp / "more"), cap, "--append"], msg
    return case


def _ply_negative_index(tmp):
    src = tmp / "src"
    src.mkdir()
    (src / "frame_0000.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                        "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                                        "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 -1 2\n")
    return ["import", src, tmp / "out"], f"{src}/frame_0000.ply: face 0 refers to vertex -1, file has 3 (numbered from 0)"


def _obj_index_zero(tmp):
    src = tmp / "src"
    src.mkdir()
    (src / "frame_0000.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 0 1 2\n")
    return ["import", src, tmp / "out"], f"{src}/frame_0000.obj line 5: face refers to vertex 0 (OBJ indices start at 1)"


def _negative_split_index(tmp):
    cap = saved_capture(tmp)
    model = fake_model(tmp / "model", cap)
    manifest = json.loads((model / "model.json").read_text())
    manifest["split"]["walk"]["val"] = [-1]
    (model / "model.json").write_text(json.dumps(manifest))
    return (["eval", model, cap], f"{model}/model.json: field 'split.walk.val' entry 0 refers to frame -1, "
                                  "outside 0..3")


INDICES = {
    "validate --decode, negative face": _validate(_negative_face),
    "import a capture, negative face": _import_copy(_negative_face),
    "train, negative face": _train(_negative_face),
    "append, negative landmark": _append(_negative_landmark),
    "validate, negative landmark": _validate(_negative_landmark),
    "PLY negative index": _ply_negative_index,
    "OBJ index 0": _obj_index_zero,
    "model split, negative frame": _negative_split_index,
}


@pytest.mark.parametrize("case", list(INDICES.values()), ids=list(INDICES))
def test_an_index_below_zero_or_past_the_end_is_refused_naming_it(case, tmp_path):
    args, expected = case(tmp_path)
    run_cli_case(tmp_path, args, expected)


def test_the_index_check_names_the_first_index_outside_the_range():
    a = np.array([[0, 1, 2], [2, 3, -1]])
    assert checks.first_outside(a, 4) == 5 and checks.first_outside(a.clip(0), 4) is None
    assert checks.first_outside(a.clip(0), 3) == 4
    with pytest.raises(Deep4DError, match=r"^here: face 1 refers to vertex -1, outside 0..3$"):
        checks.check_index_range(a, 4, "here")
    with pytest.raises(Deep4DError, match=r"^here: face 1 refers to vertex 3, outside 0..2$"):
        checks.check_index_range(a.clip(0), 3, "here")


# -- item 13: manifests name files inside their folder -------------------------------------------------------

def fake_model(folder: Path, cap_dir: Path, files=None) -> Path:
    """A model folder of the capture ``cap_dir`` good enough for ModelFolder.open and check_capture (its ONNX
    files are not real)."""
    from deep4d_addon.model.checksums import topology_digest
    cap = Capture.open(cap_dir)
    folder.mkdir()
    manifest = {"format": "deep4d-model", "version": 1, "latent_dim": 4,
                "capture": {"vertices": cap.num_vertices, "faces": len(cap.faces), "joints": cap.num_joints,
                            "joint_names": cap.joint_names, "topology": topology_digest(cap.faces),
                            "landmarks": cap.meta.get("landmarks"), "sequences": [{"name": "walk", "frames": T}]},
                "input": {"root": {"mode": "centroid"}, "joints": cap.num_joints},
                "split": {"walk": {"train": [0, 1, 2], "val": [3]}}, "files": files or {}}
    (folder / "model.json").write_text(json.dumps(manifest))
    (folder / "shape_encoder.onnx").write_bytes(b"not onnx")
    (folder / "shape_decoder.onnx").write_bytes(b"not onnx")
    np.savez(folder / "latents.npz", **{"walk.mu": np.zeros((T, 4), np.float32),
                                        "walk.root_position": np.zeros((T, 3), np.float32),
                                        "walk.root_rotation": np.tile(np.float32([1, 0, 0, 0]), (T, 1))})
    return folder


def _model_entry(value_of):
    def case(tmp):
        cap = saved_capture(tmp)
        outside = tmp / "outside.onnx"
        outside.write_bytes(b"someone else's file")
        value = value_of(tmp)
        model = fake_model(tmp / "model", cap, {"encoder": value})
        return (["eval", model, cap], f"{model}/model.json: field 'files.encoder' is {value!r}; a manifest names "
                                      "files inside its folder (no absolute path, no '..')")
    return case


def _model_link_outside(tmp):
    cap = saved_capture(tmp)
    outside = tmp / "outside.onnx"
    outside.write_bytes(b"someone else's file")
    model = fake_model(tmp / "model", cap)
    (model / "shape_decoder.onnx").unlink()
    (model / "shape_decoder.onnx").symlink_to(outside)
    return (["eval", model, cap], f"{model}/shape_decoder.onnx: a link to {outside}, outside the model folder; a "
                                  "model folder holds its own files")


def _capture_link(rel, command=("validate",)):
    def case(tmp):
        cap = saved_capture(tmp)
        elsewhere = saved_capture(tmp, "elsewhere")
        target = cap / rel
        target.unlink()
        target.symlink_to(elsewhere / rel)
        return ([*command, cap], f"{target}: a link to {elsewhere / rel}, outside the capture folder; a capture "
                                 "folder holds its own files")
    return case


def _capture_texture_link(tmp):
    from deep4d_addon.io import pngio
    cap = tmp / "cap"
    src = tmp / "src"
    src.mkdir()
    verts, faces = grid()
    for t in range(T):
        objio.write_obj(src / f"frame_{t:04d}.obj", verts, faces, verts[faces][:, :, :2])
        pngio.write_png(src / f"frame_{t:04d}.png", np.full((4, 4, 3), 40 * t, np.uint8))
    importers.import_mesh_folder(src, cap, name="walk")
    stray = tmp / "stray.png"
    pngio.write_png(stray, np.zeros((4, 4, 3), np.uint8))
    target = cap / "walk" / "textures" / "000002.png"
    target.unlink()
    target.symlink_to(stray)
    return (["validate", cap], f"{target}: a link to {stray}, outside the capture folder; a capture folder holds "
                               "its own files")


def _sequence_folder_link(tmp):
    cap = saved_capture(tmp)
    elsewhere = saved_capture(tmp, "elsewhere")
    shutil.rmtree(cap / "walk")
    (cap / "walk").symlink_to(elsewhere / "walk", target_is_directory=True)
    return (["inspect", cap], f"{cap}/walk/vertices.npy: a link to {elsewhere}/walk/vertices.npy, outside the capture "
                              "folder; a capture folder holds its own files")


MANIFESTS = {
    "model.json entry '../'": _model_entry(lambda tmp: "../outside.onnx"),
    "model.json entry absolute": _model_entry(lambda tmp: str(tmp / "outside.onnx")),
    "model file linked outside": _model_link_outside,
    "capture vertices.npy linked outside": _capture_link("walk/vertices.npy"),
    "capture topology.npz linked outside": _capture_link("topology.npz", ("inspect",)),
    "capture texture linked outside": _capture_texture_link,
    "sequence folder linked outside": _sequence_folder_link,
}


@pytest.mark.parametrize("case", list(MANIFESTS.values()), ids=list(MANIFESTS))
def test_a_manifest_naming_a_file_outside_its_folder_is_refused(case, tmp_path):
    args, expected = case(tmp_path)
    run_cli_case(tmp_path, args, expected)


def test_links_inside_the_folder_and_a_linked_folder_are_fine(tmp_path):
    cap = saved_capture(tmp_path)
    (tmp_path / "alias").symlink_to(cap, target_is_directory=True)
    (cap / "walk" / "joints.npy").rename(cap / "joints_walk.npy")
    (cap / "walk" / "joints.npy").symlink_to("../joints_walk.npy")
    r = cli("validate", tmp_path / "alias")
    assert r.returncode == 0, r.stderr


# -- item 15: messages name the real file, field and reason --------------------------------------------------

def _skeleton_text(name, text, reason_of):
    def make(tmp):
        saved = saved_capture(tmp)
        src = mesh_folder(tmp / "src")
        skel = tmp / name
        skel.write_bytes(text if isinstance(text, bytes) else text.encode())
        return ["import", src, saved, "--overwrite", "--skeleton", skel], reason_of(skel)
    return make


def _nan_npy(tmp):
    saved = saved_capture(tmp)
    src = mesh_folder(tmp / "src")
    skel = tmp / "skel.npy"
    arr = np.zeros((T, 2, 3))
    arr[2, 1, 0] = np.nan
    np.save(skel, arr)
    return ["import", src, saved, "--overwrite", "--skeleton", skel], f"{skel}: frame 2, joint 1 is NaN or infinite"


def _non_utf8_mesh_name(tmp):
    saved = saved_capture(tmp)
    src = mesh_folder(tmp / "src")
    bad = os.fsdecode(os.fsencode(src) + b"/frame_0003\xff.obj")
    (src / "frame_0003.obj").rename(bad)
    with open(bad, "a") as f:
        f.write("v nan 0 0\n")
    return (["import", src, saved, "--overwrite"],
            f"{src}/frame_0003\ufffd.obj: vertex 10 has a NaN or infinite coordinate (line 19)")


def _non_utf8_skeleton_name(tmp):
    saved = saved_capture(tmp)
    src = mesh_folder(tmp / "src")
    skel = os.fsdecode(os.fsencode(tmp) + b"/skel\xe9.npy")
    np.save(skel, np.zeros((T + 1, 2, 3)))
    return (["import", src, saved, "--overwrite", "--skeleton", skel],
            f"{tmp}/skel\ufffd.npy: 5 skeleton frames, src has 4 mesh frames")


CSV_ROWS = "".join(f"{t},0,1,0,{t},1\n" for t in range(T))

MESSAGES = {
    "NaN in a skeleton .npy": _nan_npy,
    "NaN in a skeleton .csv": _skeleton_text("skel.csv", "Hips.x,Hips.y,Hips.z,Spine.x,Spine.y,Spine.z\n"
                                                  + CSV_ROWS.replace("2,0,1,0,2,1", "2,0,1,nan,2,1"),
                                                  lambda p: f"{p} line 4: column 4 is 'nan', not a finite number"),
    "CSV header with 5 columns": _skeleton_text("skel.csv", "Hips.x,Hips.y,Hips.z,Spine.x,Spine.y\n" + CSV_ROWS,
                                                     lambda p: f"{p} line 1: the header has 5 columns, the frames "
                                                               "have 6"),
    "non-UTF-8 CSV": _skeleton_text("skel.csv", b"H\xe9ps.x,y,z\n0,0,0\n",
                                         lambda p: f"{p}: not UTF-8 text (byte 1)"),
    "non-UTF-8 mesh file name": _non_utf8_mesh_name,
    "non-UTF-8 skeleton file name": _non_utf8_skeleton_name,
}


@pytest.mark.parametrize("case", list(MESSAGES.values()), ids=list(MESSAGES))
def test_messages_name_the_real_file_field_and_reason(case, tmp_path):
    args, expected = case(tmp_path)
    run_cli_case(tmp_path, args, expected)


@pytest.mark.parametrize("bom_header", [True, False], ids=["BOM before a header", "BOM before a frame"])
def test_a_utf8_bom_is_not_part_of_the_first_name_or_number(tmp_path, bom_header):
    src = mesh_folder(tmp_path / "src")
    skel = tmp_path / "skel.csv"
    header = "Hips.x,Hips.y,Hips.z,Spine.x,Spine.y,Spine.z\n" if bom_header else ""
    skel.write_bytes(b"\xef\xbb\xbf" + (header + CSV_ROWS).encode())
    r = cli("import", src, tmp_path / "out", "--skeleton", skel)
    assert r.returncode == 0, r.stderr
    cap = Capture.open(tmp_path / "out")
    assert cap.joint_names == (["Hips", "Spine"] if bom_header else ["joint_00", "joint_01"])
    assert cap.sequences[0].frames == T


def test_shown_replaces_what_is_not_utf8():
    from deep4d_addon.core.errors import shown
    assert shown(os.fsdecode(b"/data/caf\xe9/x.obj")) == "/data/caf\ufffd/x.obj"
    assert shown(Path("/d/\u00e9t\u00e9.obj")) == "/d/\u00e9t\u00e9.obj"
    assert shown(b"a\xffb") == "a\ufffdb"
    assert str(Deep4DError(os.fsdecode(b"x\xff: bad"))) == "x\ufffd: bad"
