"""Fault corpus: output folders that would destroy the user's files (issue 9 item 1).

The rule (fileio.check_output_folder, which every capture writer goes through): an output folder that
overlaps an input (after resolving links, in either direction) is refused before anything is touched, and
``--overwrite`` only ever replaces a folder that is recognisably a Deep4D capture or model folder.

Each case below builds a small tree under tmp_path, runs ``python -m deep4d_addon ARGS`` and checks the exact
one-line error with exit status 2, and that the whole tree (every input file, any capture saved before, and
no temporary folder left behind) is byte-identical afterwards.  The last cases are the ones that are allowed.
"""
from pathlib import Path

import numpy as np
import pytest

from _support import cli, tree_digest
from deep4d_addon.io import pngio, objio
from deep4d_addon.io.capture import Capture
from deep4d_addon.io.importers import import_mesh_folder

T = 3


def mesh_folder(folder: Path, frames: int = T) -> Path:
    """frame_0000.obj … with same-named PNGs and the OBJ writer's MTL files."""
    folder.mkdir(parents=True)
    xs, ys = np.meshgrid(np.linspace(0, 1, 3), np.linspace(0, 1, 3))
    verts = np.stack([xs.ravel(), ys.ravel(), np.zeros(9)], axis=1)
    faces = np.array([[r * 3 + c, r * 3 + c + 1, r * 3 + c + 4] for r in range(2) for c in range(2)] +
                     [[r * 3 + c, r * 3 + c + 4, r * 3 + c + 3] for r in range(2) for c in range(2)], np.int32)
    uv = verts[faces][:, :, :2].astype(np.float32)
    for t in range(frames):
        objio.write_obj(folder / f"frame_{t:04d}.obj", verts + 0.01 * t, faces, uv)
        pngio.write_png(folder / f"frame_{t:04d}.png", np.full((4, 4, 3), 40 * t, np.uint8))
    return folder


def capture(tmp: Path, name: str = "cap") -> Path:
    src = mesh_folder(tmp / f"{name}_src")
    import_mesh_folder(src, tmp / name, name="walk")
    return tmp / name


# -- refused: (set-up returning the CLI arguments and the expected error line) ---------------------------------

def _self_overwrite(tmp):
    src = mesh_folder(tmp / "src")
    return (["import", src, src, "--overwrite"],
            f"{src}: is the input {src} (the same folder); choose another output folder")


def _into_parent(tmp):
    p = tmp / "P"
    walk = mesh_folder(p / "walk")
    (p / "notes.txt").write_text("the user's notes\n")
    return ["import", walk, p, "--overwrite"], f"{p}: holds the input {walk}; choose an output folder that does not"


def _into_parent_plain(tmp):
    p = tmp / "P"
    walk = mesh_folder(p / "walk")
    (p / "notes.txt").write_text("the user's notes\n")
    return ["import", walk, p], f"{p}: holds the input {walk}; choose an output folder that does not"


def _inside_source(tmp):
    src = mesh_folder(tmp / "src")
    return (["import", src, src / "cap"],
            f"{src / 'cap'}: is inside the input folder {src}; choose an output folder outside it")


def _capture_into_symlink_to_itself(tmp):
    cap = capture(tmp)
    (tmp / "link").symlink_to(cap, target_is_directory=True)
    return (["import", cap, tmp / "link", "--overwrite"],
            f"{tmp / 'link'}: is the input {cap} (the same folder); choose another output folder")


def _capture_appended_to_symlink_to_itself(tmp):
    cap = capture(tmp)
    (tmp / "link").symlink_to(cap, target_is_directory=True)
    return (["import", cap, tmp / "link", "--append", "--name", "walk"],
            f"{tmp / 'link'}: is the input {cap} (the same folder); choose another output folder")


def _capture_into_dotdot_itself(tmp):
    cap = capture(tmp)
    alias = f"{cap}/../cap"
    return (["import", cap, alias, "--overwrite"],
            f"{alias}: is the input {cap} (the same folder); choose another output folder")


def _overwrite_foreign_folder(tmp):
    src = mesh_folder(tmp / "src")
    docs = tmp / "docs"
    (docs / "sub").mkdir(parents=True)
    (docs / "thesis.tex").write_text("chapter 1\n")
    (docs / "sub" / "fig.png").write_bytes(b"\x89PNG not really")
    return (["import", src, docs, "--overwrite"],
            f"{docs}: not a Deep4D capture or model folder; --overwrite only replaces those "
            "(move its files away or choose another folder)")


def _overwrite_folder_with_a_foreign_capture_json(tmp):
    src = mesh_folder(tmp / "src")
    other = tmp / "other"
    other.mkdir()
    (other / "capture.json").write_text('{"format": "someone-elses-capture"}\n')
    (other / "take1.mov").write_bytes(b"movie")
    return (["import", src, other, "--overwrite"],
            f"{other}: not a Deep4D capture or model folder; --overwrite only replaces those "
            "(move its files away or choose another folder)")


def _textures_inside_the_capture_overwritten(tmp):
    cap = capture(tmp)
    src = mesh_folder(tmp / "src")
    tex = cap / "walk" / "textures"
    return (["import", src, cap, "--overwrite", "--texture-dir", tex],
            f"{cap}: holds the input {tex}; choose an output folder that does not")


def _skeleton_inside_the_capture_overwritten(tmp):
    cap = capture(tmp)
    src = mesh_folder(tmp / "src")
    joints = cap / "joints.npy"
    np.save(joints, np.zeros((T, 2, 3)))
    return (["import", src, cap, "--overwrite", "--skeleton", joints],
            f"{cap}: holds the input {joints}; choose an output folder that does not")


def _synth_over_a_mesh_folder(tmp):
    src = mesh_folder(tmp / "src")
    return (["synth", src, "--preset", "tiny", "--overwrite"],
            f"{src}: not a Deep4D capture or model folder; --overwrite only replaces those "
            "(move its files away or choose another folder)")


def _synth_over_the_capture_holding_its_bvh(tmp):
    cap = capture(tmp)
    bvh = cap / "bvh" / "walk.bvh"
    bvh.parent.mkdir()
    bvh.write_text("HIERARCHY\n")        # never read: the rule comes first
    return (["synth", cap, "--preset", "tiny", "--bvh", bvh, "--overwrite"],
            f"{cap}: holds the input {bvh}; choose an output folder that does not")


REFUSED = [_self_overwrite, _into_parent, _into_parent_plain, _inside_source, _capture_into_symlink_to_itself,
           _capture_appended_to_symlink_to_itself, _capture_into_dotdot_itself, _overwrite_foreign_folder,
           _overwrite_folder_with_a_foreign_capture_json, _textures_inside_the_capture_overwritten,
           _skeleton_inside_the_capture_overwritten, _synth_over_a_mesh_folder,
           _synth_over_the_capture_holding_its_bvh]


@pytest.mark.parametrize("case", REFUSED, ids=[c.__name__.strip("_") for c in REFUSED])
def test_refused_before_anything_is_touched(case, tmp_path):
    args, expected = case(tmp_path)
    before = tree_digest(tmp_path)
    r = cli(*args)
    errors = [line for line in r.stderr.splitlines() if line.strip()]
    assert r.returncode == 2, r.stdout + r.stderr
    assert errors == [f"error: {expected}"], r.stderr
    assert tree_digest(tmp_path) == before, "files changed, vanished or were left behind"


# -- allowed ------------------------------------------------------------------------------------------------

def test_overwrite_replaces_an_existing_capture_atomically(tmp_path):
    cap = capture(tmp_path)
    old_walk = np.array(Capture.open(cap).vertices("walk"))
    src = mesh_folder(tmp_path / "run", frames=T + 1)
    inputs = tree_digest(src)
    r = cli("import", src, cap, "--overwrite")
    assert r.returncode == 0, r.stderr
    new = Capture.open(cap)
    assert new.sequence_names == ["run"] and new.sequences[0].frames == T + 1
    new.validate(decode_textures=True)
    assert not (cap / "walk").exists() and old_walk.shape[0] == T
    assert tree_digest(src) == inputs
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap", "cap_src", "run"], "a temporary folder was left"


def test_overwrite_replaces_a_model_folder_and_a_link_keeps_pointing_at_the_result(tmp_path):
    model = tmp_path / "old_model"
    model.mkdir()
    (model / "model.json").write_text('{"format": "deep4d-model", "version": 1}\n')
    (model / "shape_decoder.onnx").write_bytes(b"onnx")
    (tmp_path / "link").symlink_to(model, target_is_directory=True)
    src = mesh_folder(tmp_path / "src")
    inputs = tree_digest(src)
    r = cli("import", src, tmp_path / "link", "--overwrite")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "link").is_symlink() and Capture.open(model).sequence_names == ["src"]
    assert not (model / "shape_decoder.onnx").exists()
    assert tree_digest(src) == inputs
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link", "old_model", "src"]


def test_an_empty_folder_is_written_without_overwrite(tmp_path):
    src = mesh_folder(tmp_path / "src")
    (tmp_path / "cap").mkdir()
    r = cli("import", src, tmp_path / "cap")
    assert r.returncode == 0, r.stderr
    assert Capture.open(tmp_path / "cap").sequence_names == ["src"]


def test_the_scene_importer_goes_through_the_same_rule(blender, tmp_path):
    """Blender's scene-object importer: a capture folder inside its texture folder is refused, untouched."""
    import bpy
    bpy.ops.mesh.primitive_plane_add()
    tex = tmp_path / "tex"
    tex.mkdir()
    for t in range(T):
        pngio.write_png(tex / f"{t:04d}.png", np.full((4, 4, 3), 40 * t, np.uint8))
    before = tree_digest(tmp_path)
    with pytest.raises(RuntimeError, match=rf"^Error: {tex / 'cap'}: is inside the input folder {tex}; "
                                           "choose an output folder outside it\n?$"):
        bpy.ops.deep4d.import_scene_sequence(capture_dir=str(tex / "cap"), texture_dir=str(tex), frame_start=1,
                                             frame_end=T, load=False)
    assert tree_digest(tmp_path) == before
