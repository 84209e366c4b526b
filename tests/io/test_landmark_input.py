"""Landmark-driven captures and models say so (issue 12, item 4).

A capture imported without a skeleton has landmark vertices of the captured mesh as its pose input: a model of
it re-animates the captured motion but no mocap can drive it.  ``import`` (its JSON and its notes on stderr),
``inspect``, the Blender import operators' reports and the character panel say that, with the way forward
(``--skeleton FILE``); ``eval --json``, ``inspect MODEL_DIR`` and the panel's model summary say which input a
model takes.
"""
import json

import numpy as np
import pytest

from _support import cli
from deep4d_addon.io import describe, importers, objio

T = 6


def _grid_folder(folder, frames=T, n=4):
    """A deforming quad grid, one OBJ a frame, no textures."""
    folder.mkdir(parents=True)
    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    verts = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], axis=1)
    faces = np.array([[r * n + c, r * n + c + 1, (r + 1) * n + c + 1] for r in range(n - 1) for c in range(n - 1)]
                     + [[r * n + c, (r + 1) * n + c + 1, (r + 1) * n + c] for r in range(n - 1) for c in range(n - 1)],
                     dtype=np.int32)
    for t in range(frames):
        v = verts.copy()
        v[:, 2] = 0.1 * np.sin(3 * v[:, 0] + 0.5 * t)
        objio.write_obj(folder / f"f{t:03d}.obj", v, faces, None)
    return folder


def _joints_file(path, frames=T, joints=3):
    rng = np.random.default_rng(0)
    np.save(path, rng.normal(size=(frames, joints, 3)))
    return path


def _run_json(*args):
    r = cli(*args)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout), r.stderr


# -- captures: import and inspect ------------------------------------------------------------------------

def test_a_mesh_folder_imported_without_a_skeleton_says_mocap_cannot_drive_it(tmp_path):
    src = _grid_folder(tmp_path / "wave")
    result, stderr = _run_json("import", src, tmp_path / "cap", "--landmarks", "5")
    pose = result["pose_input"]
    assert (pose["kind"], pose["joints"], pose["mocap"]) == ("landmarks", 5, False)
    assert "5 landmark vertices of the captured mesh" in pose["note"]
    assert "cannot be driven by BVH" in pose["note"] and "--skeleton FILE" in pose["note"]
    assert pose["note"] in result["notes"]
    assert f"note: {pose['note']}\n" in stderr, "the person at the terminal reads it too"
    summary, _ = _run_json("inspect", tmp_path / "cap")
    assert summary["pose_input"] == pose and summary["skeleton"] == "landmarks"


def test_a_mesh_folder_imported_with_a_skeleton_says_mocap_can_drive_it(tmp_path):
    src = _grid_folder(tmp_path / "wave")
    joints = _joints_file(tmp_path / "joints.npy")
    result, stderr = _run_json("import", src, tmp_path / "cap", "--skeleton", joints)
    pose = result["pose_input"]
    assert (pose["kind"], pose["joints"], pose["mocap"]) == ("skeleton", 3, True)
    assert "cannot" not in pose["note"]
    assert not any("cannot be driven" in n for n in result["notes"]) and "cannot be driven" not in stderr
    summary, _ = _run_json("inspect", tmp_path / "cap")
    assert summary["pose_input"] == pose


def test_json_progress_keeps_stdout_json_and_the_result_carries_the_pose_input(tmp_path):
    src = _grid_folder(tmp_path / "wave")
    r = cli("import", src, tmp_path / "cap", "--landmarks", "4", "--json-progress")
    assert r.returncode == 0, r.stderr
    last = json.loads(r.stdout.splitlines()[-1])
    assert last["event"] == "result" and last["pose_input"]["mocap"] is False
    assert "note:" not in r.stderr, "notes for people go with the console output only"


def test_a_copied_or_appended_landmark_capture_still_says_so(tmp_path):
    cap = tmp_path / "cap"
    importers.import_mesh_folder(_grid_folder(tmp_path / "walk"), cap, landmarks=4)
    copied = importers.import_source(cap, tmp_path / "copy")
    assert copied["pose_input"]["kind"] == "landmarks" and copied["pose_input"]["joints"] == 4
    assert copied["notes"] == [copied["pose_input"]["note"]]
    appended = importers.import_mesh_folder(_grid_folder(tmp_path / "run"), cap, append=True, landmarks=9)
    assert (appended["pose_input"]["kind"], appended["pose_input"]["joints"]) == ("landmarks", 4), \
        "an append keeps the capture's own landmarks"


# -- models: the input record ----------------------------------------------------------------------------

def _manifest(*, landmarks, root, lags, joints=5):
    capture = {"joints": joints, "sequences": []}
    if landmarks is not ...:
        capture["landmarks"] = landmarks
    return {"capture": capture, "input": {"root": {"mode": root}, "joints": joints, "velocity_lags": lags,
                                          "velocity_start": "one-sided", "fps": 25.0}}


def test_the_model_input_record_reads_the_manifest():
    lm = describe.model_input(_manifest(landmarks=[3, 1, 4, 0, 2], root="centroid", lags=[1, 4]))
    assert (lm["kind"], lm["joints"], lm["mocap"], lm["root"]) == ("landmarks", 5, False, "centroid")
    assert lm["velocity_lags"] == [1, 4] and lm["features"] == 5 * 3 * 3 and lm["fps"] == 25.0
    assert "cannot be driven" in lm["note"]
    sk = describe.model_input(_manifest(landmarks=None, root="hips", lags=[], joints=22))
    assert (sk["kind"], sk["joints"], sk["mocap"], sk["features"]) == ("skeleton", 22, True, 66)
    assert "positions only" in sk["note"] and "can drive it" in sk["note"]
    old = describe.model_input(_manifest(landmarks=..., root="centroid", lags=[]))
    assert old["kind"] == "landmarks", "a folder without capture.landmarks: the centroid root says landmarks"
    assert describe.model_input_text(lm) == "input 5 landmark vertices + velocities (mocap cannot drive it)"


@pytest.mark.slow
def test_eval_and_inspect_say_a_landmark_model_takes_landmarks(tmp_path):
    cap, model = tmp_path / "cap", tmp_path / "model"
    importers.import_mesh_folder(_grid_folder(tmp_path / "wave", frames=10), cap, landmarks=5)
    r = cli("train", cap, model, "--preset", "tiny", "--epochs", "2", "--parts", "shape", "--threads", "1")
    assert r.returncode == 0, r.stderr
    spec = json.loads((model / "model.json").read_text())["input"]
    result, _ = _run_json("eval", model, cap, "--json", "--no-hausdorff", "--no-baselines")
    inp = result["input"]
    assert (inp["kind"], inp["joints"], inp["mocap"], inp["root"]) == ("landmarks", 5, False, "centroid")
    assert inp["velocity_lags"] == spec["velocity_lags"] and inp["velocity_start"] == spec["velocity_start"]
    summary, _ = _run_json("inspect", model)
    assert summary["format"] == "deep4d-model" and summary["input"] == inp


def test_eval_says_a_skeleton_model_takes_its_joints(tiny_shape_cli, tiny_capture):
    model, _ = tiny_shape_cli
    spec = json.loads((model / "model.json").read_text())
    result, _ = _run_json("eval", model, tiny_capture, "--json", "--no-hausdorff", "--no-baselines")
    inp = result["input"]
    assert (inp["kind"], inp["mocap"]) == ("skeleton", True)
    assert inp["joints"] == spec["capture"]["joints"] and inp["root"] == spec["input"]["root"]["mode"] != "centroid"
    assert inp["velocity_lags"] == spec["input"]["velocity_lags"]


# -- Blender: the import operators' reports, the character panel, the model summary -------------------------

class _Layout:
    """Stands in for a panel's UILayout and records the label texts drawn into it."""

    def __init__(self, labels=None):
        self.labels = [] if labels is None else labels

    def label(self, text="", **kw):
        self.labels.append(text)

    def _child(self, *a, **kw):
        return _Layout(self.labels)

    box = column = row = _child

    def prop(self, *a, **kw):
        pass

    operator = prop


def _panel_labels(blender, context) -> list:
    stub = type("Panel", (), {})()
    stub.layout = _Layout()
    blender.panels.main.DEEP4D_PT_character.draw(stub, context)
    return stub.layout.labels


def test_importing_a_landmark_capture_in_blender_says_mocap_cannot_drive_it(blender, tmp_path, capfd):
    import bpy
    src = _grid_folder(tmp_path / "wave")
    capfd.readouterr()
    out = tmp_path / "cap"
    assert bpy.ops.deep4d.import_mesh_folder(directory=str(src), capture_dir=str(out)) == {'FINISHED'}
    printed = capfd.readouterr()
    report = printed.out + printed.err
    assert "Import meshes: done" in report and "no skeleton: the pose input is" in report
    assert "cannot be driven by BVH" in report and "Skeleton field of Import Mesh Folder" in report
    obj = bpy.context.active_object
    assert dict(obj["deep4d_pose_input"]) == {"kind": "landmarks", "joints": 16, "mocap": 0}, \
        "the default 32 landmarks, capped at the 16 vertices of the grid"
    labels = _panel_labels(blender, bpy.context)
    assert any("No skeleton: pose input is 16 landmark vertices" in t for t in labels), labels
    assert any("cannot be driven by mocap" in t for t in labels), labels

    assert bpy.ops.deep4d.import_capture(directory=str(out)) == {'FINISHED'}
    printed = capfd.readouterr()
    assert "cannot be driven by BVH" in printed.out + printed.err


def test_importing_a_skeleton_capture_in_blender_says_mocap_can_drive_it(blender, tmp_path, capfd):
    import bpy
    src = _grid_folder(tmp_path / "wave")
    out = tmp_path / "cap"
    joints = _joints_file(tmp_path / "joints.npy")
    capfd.readouterr()
    assert bpy.ops.deep4d.import_mesh_folder(directory=str(src), capture_dir=str(out),
                                             skeleton=str(joints)) == {'FINISHED'}
    printed = capfd.readouterr()
    assert "Import meshes: done" in printed.out + printed.err and "cannot" not in printed.out + printed.err
    obj = bpy.context.active_object
    assert dict(obj["deep4d_pose_input"]) == {"kind": "skeleton", "joints": 3, "mocap": 1}
    labels = _panel_labels(blender, bpy.context)
    assert "Pose input: 3 skeleton joints; mocap can drive it" in labels, labels
    assert not any("cannot" in t for t in labels)


def test_the_panels_model_summary_names_the_input(blender, tiny_capture, tiny_model):
    import bpy
    assert bpy.ops.deep4d.import_capture(directory=str(tiny_capture)) == {'FINISHED'}
    assert bpy.ops.deep4d.load_model(directory=str(tiny_model)) == {'FINISHED'}
    obj = bpy.context.active_object
    joints = json.loads((tiny_model / "model.json").read_text())["capture"]["joints"]
    assert f"input {joints} skeleton joints" in obj.deep4d.model_info
    assert "(mocap can drive it)" in obj.deep4d.model_info
    labels = _panel_labels(blender, bpy.context)
    assert any(t.startswith(f"input {joints} skeleton joints") for t in labels), labels
    assert any(t.startswith("Pose2Shape (") for t in labels), "one part of the summary a line"
