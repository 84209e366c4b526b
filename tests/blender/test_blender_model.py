"""Pose2Shape inside Blender: train through the operator, bake, play from latents, and every bad input."""
import json
import os
import shutil
import stat
import sys

import numpy as np
import pytest

from _support import ROOT, render_blend_in_fresh_process, run_blender_script
from deep4d_addon.io import pngio
from deep4d_addon.io.capture import Capture



def world_vertices(bpy, obj):
    dg = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    co = np.empty(len(ev.data.vertices) * 3, np.float32)
    ev.data.vertices.foreach_get("co", co)
    m = np.array(ev.matrix_world)
    return co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]


def rmse(a, b):
    return float(np.sqrt(((np.asarray(a) - np.asarray(b)) ** 2).sum(axis=1).mean()))


def fake_python(path, body: str):
    """An executable that stands in for the training interpreter."""
    path.write_text("#!/bin/sh\n" + body + "\n")
    path.chmod(path.stat().st_mode | stat.S_IEXEC)
    return str(path)


@pytest.mark.slow
def test_train_operator_end_to_end(blender, tiny_capture, tmp_path):
    import bpy
    cap_dir = tmp_path / "tiny"
    shutil.copytree(tiny_capture, cap_dir)
    bpy.ops.deep4d.import_capture(directory=str(cap_dir))
    obj = bpy.context.active_object
    r = bpy.ops.deep4d.train(model_dir=str(tmp_path / "model"), preset='tiny')
    assert r == {'FINISHED'}
    s = obj.deep4d
    assert s.playback == 'MODEL' and "validation RMSE" in s.model_info
    assert "textures 64x64" in s.model_info, "the default parts train appearance too on a textured capture"
    cap = Capture.open(cap_dir)
    for q in cap.sequences:
        assert len(obj["deep4d_latents"][q.name]) == q.frames * (128 + 7 * 22)   # latent + pose code
        assert len(obj["deep4d_root_position"][q.name]) == q.frames * 3
    assert obj["deep4d_latent_dim"] == 128 + 7 * 22
    # The handler moves the mesh between frames, and it matches the capture.
    bpy.ops.deep4d.play_sequence(sequence="walk", frame_start=1)
    scene = bpy.context.scene
    scene.frame_set(1)
    a = world_vertices(bpy, obj)
    scene.frame_set(20)
    b = world_vertices(bpy, obj)
    assert rmse(a, b) > 0.01, "the character did not move between frames"
    assert rmse(b, cap.vertices("walk")[19]) < 0.02
    assert s.status == ""


def test_load_model_play_sequence_follows_the_captured_root(blender, tiny_capture, tiny_model):
    import bpy
    bpy.ops.deep4d.import_capture(directory=str(tiny_capture))
    obj = bpy.context.active_object
    assert bpy.ops.deep4d.load_model(directory=str(tiny_model)) == {'FINISHED'}
    assert bpy.ops.deep4d.play_sequence(sequence="wave", frame_start=7) == {'FINISHED'}
    cap = Capture.open(tiny_capture)
    split = json.loads((tiny_model / "model.json").read_text())["split"]["wave"]
    errs = {}
    for k in (0, split["val"][0], 39):
        bpy.context.scene.frame_set(7 + k)
        errs[k] = rmse(world_vertices(bpy, obj), cap.vertices("wave")[k])
        # The object's transform is the captured root's (the mesh is decoded in the root's frame).
        root = np.asarray(obj["deep4d_root_position"]["wave"]).reshape(-1, 3)[k]
        np.testing.assert_allclose(np.array(obj.matrix_world.translation), root, atol=1e-5)
    assert max(errs.values()) < 0.02, errs
    with pytest.raises(RuntimeError, match="has no sequence 'nope'"):
        bpy.ops.deep4d.play_sequence(sequence="nope", frame_start=1)


def _bake_state(obj):
    return (obj.deep4d.bake_version, obj.deep4d.model_dir,
            np.array(obj["deep4d_latents"]["walk"]).copy())


@pytest.mark.parametrize("damage, message", [
    (lambda m: (m / "shape_decoder.onnx").write_bytes(b"\x08\x07garbage"), r"shape_decoder.onnx"),
    (lambda m: (m / "shape_decoder.onnx").unlink(), r"shape_decoder.onnx"),
    (lambda m: _edit(m, version=2), r"model schema version 2 is newer"),
    (lambda m: (m / "model.json").unlink(), r"model"),
])
def test_bad_model_folder_is_refused_and_the_bake_kept(blender, tiny_capture, tiny_model, tmp_path, damage,
                                                       message):
    import bpy
    bpy.ops.deep4d.import_capture(directory=str(tiny_capture))
    obj = bpy.context.active_object
    bpy.ops.deep4d.load_model(directory=str(tiny_model))
    before = _bake_state(obj)
    bad = tmp_path / "bad_model"
    shutil.copytree(tiny_model, bad)
    damage(bad)
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.deep4d.load_model(directory=str(bad))
    after = _bake_state(obj)
    assert before[:2] == after[:2] and np.array_equal(before[2], after[2])
    assert (tiny_model / "shape_decoder.onnx").is_file()


def _edit(model, **changes):
    m = json.loads((model / "model.json").read_text())
    m.update(changes)
    (model / "model.json").write_text(json.dumps(m))


def test_model_of_another_capture_is_refused(blender, tiny_model, tmp_path):
    import bpy
    # A capture of a different mesh: the model cannot decode onto it.
    grid = tmp_path / "grid"
    from deep4d_addon.io import objio
    from deep4d_addon.io.importers import import_mesh_folder
    (tmp_path / "g").mkdir()
    v = np.random.default_rng(0).random((10, 3))
    for t in range(3):
        objio.write_obj(tmp_path / "g" / f"f{t}.obj", v + t * 0.01, np.array([[0, 1, 2], [2, 3, 4]]))
    import_mesh_folder(tmp_path / "g", grid, landmarks=3)
    bpy.ops.deep4d.import_capture(directory=str(grid))
    with pytest.raises(RuntimeError, match="vertices"):
        bpy.ops.deep4d.load_model(directory=str(tiny_model))
    assert "deep4d_latents" not in bpy.context.active_object


def test_missing_model_folder_keeps_the_mesh_and_says_why(blender, tiny_capture, tiny_model, tmp_path):
    import bpy
    model = tmp_path / "model"
    shutil.copytree(tiny_model, model)
    bpy.ops.deep4d.import_capture(directory=str(tiny_capture))
    obj = bpy.context.active_object
    bpy.ops.deep4d.load_model(directory=str(model))
    bpy.context.scene.frame_set(obj.deep4d.frame_start + 5)
    last = world_vertices(bpy, obj)
    shutil.rmtree(model)
    blender.handlers._players.clear()        # as in a fresh session
    bpy.context.scene.frame_set(obj.deep4d.frame_start + 9)
    np.testing.assert_array_equal(world_vertices(bpy, obj), last)
    assert "model folder not found" in obj.deep4d.status


def test_training_python_without_torch_is_reported(blender, tiny_capture, tmp_path):
    import bpy
    shadow = tmp_path / "shadow"
    shadow.mkdir()
    (shadow / "torch.py").write_text("raise ImportError('No module named torch')\n")
    py = fake_python(tmp_path / "python-no-torch", f'PYTHONPATH="{shadow}:$PYTHONPATH" exec {sys.executable} "$@"')
    blender_prefs = bpy.context.preferences.addons["deep4d"].preferences
    blender_prefs.training_python = py
    bpy.ops.deep4d.import_capture(directory=str(tiny_capture))
    with pytest.raises(RuntimeError, match="PyTorch is not installed"):
        bpy.ops.deep4d.train(model_dir=str(tmp_path / "m"), preset='tiny')
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize("keep", [False, True])
def test_train_dialog_keep_checkpoint_is_passed_to_the_child(blender, tiny_capture, tmp_path, keep):
    import bpy
    argv = tmp_path / "argv.txt"
    py = fake_python(tmp_path / "python-argv", f'echo "$@" > "{argv}"; echo "error: stop here" >&2; exit 2')
    bpy.context.preferences.addons["deep4d"].preferences.training_python = py
    bpy.ops.deep4d.import_capture(directory=str(tiny_capture))
    with pytest.raises(RuntimeError, match="stop here"):
        bpy.ops.deep4d.train(model_dir=str(tmp_path / "m"), preset='tiny', keep_checkpoint=keep)
    assert ("--keep-checkpoint" in argv.read_text().split()) == keep


def test_crash_of_the_child_is_reported_with_its_last_lines(blender, tiny_capture, tmp_path):
    import bpy
    py = fake_python(tmp_path / "python-crash",
                     'echo \'{"event": "start"}\'; echo "loading capture" >&2; '
                     'echo "CUDA error: out of memory" >&2; kill -9 $$')
    bpy.context.preferences.addons["deep4d"].preferences.training_python = py
    bpy.ops.deep4d.import_capture(directory=str(tiny_capture))
    obj = bpy.context.active_object
    with pytest.raises(RuntimeError, match="Train failed: CUDA error: out of memory"):
        bpy.ops.deep4d.train(model_dir=str(tmp_path / "m"), preset='tiny')
    assert "deep4d_latents" not in obj


def _wait_for_end(job, limit_s=120):
    """Poll the job like the panel's timer until its child ended (the limit only stops a hung test)."""
    import time
    t0 = time.monotonic()
    while job.poll():
        if time.monotonic() - t0 > limit_s:
            job.proc.kill()
            pytest.fail("the child did not stop")
        time.sleep(0.05)


def test_cancel_is_a_line_on_the_childs_stdin(blender, tmp_path):
    """What Windows needs: the child reads ``cancel`` on stdin, saves and exits; it is never terminated."""
    jobs = blender.jobs
    py = fake_python(tmp_path / "python-reads-stdin",
                     f'echo "$DEEP4D_CANCEL_ON_STDIN" > "{tmp_path / "env.txt"}"; '
                     'echo \'{"event": "start"}\'; read line; '
                     f'echo "$line" > "{tmp_path / "got.txt"}"; '
                     'echo \'{"event": "cancelled", "part": "shape", "epoch": 4, "signal": "request", '
                     '"checkpoint": "/m/checkpoint.pt"}\'; echo "error: training cancelled by request" >&2; '
                     'exit 143')
    job = jobs.Job("Train", ["train"], python=py)
    job.cancel_grace_s = 1e9        # only the message may stop it
    job.start()

    def refuse():
        raise AssertionError("the child was terminated or killed instead of asked")

    job.proc.terminate = job.proc.kill = refuse
    job.cancel()
    _wait_for_end(job)
    assert (tmp_path / "got.txt").read_text() == "cancel\n"
    assert (tmp_path / "env.txt").read_text() == "1\n"
    assert job.proc.returncode == 143 and job.cancelled and job.result is None
    assert job.error == "Train: shape cancelled at epoch 4, checkpoint saved"
    assert job.proc.stdin.closed


def test_cancel_falls_back_to_terminate_for_a_child_that_does_not_read_stdin(blender, tmp_path):
    jobs = blender.jobs
    py = fake_python(tmp_path / "python-slow", 'echo \'{"event": "start"}\'; sleep 30')
    job = jobs.Job("Train", ["train"], python=py)
    job.cancel_grace_s = 0.0        # terminate at the first poll after the message
    job.start()
    job.cancel()
    _wait_for_end(job)
    assert job.proc.returncode == -15
    assert job.error == "Train: cancelled"


def test_cancel_of_a_child_that_already_ended_is_harmless(blender, tmp_path):
    jobs = blender.jobs
    py = fake_python(tmp_path / "python-done", 'exec 0<&-; echo \'{"event": "result", "capture": "/c"}\'')
    job = jobs.Job("Import", ["import"], python=py)
    job.start()
    job.proc.wait()
    job._send_cancel()               # its stdin is a broken pipe now: ignored
    job.cancel()                     # ended: nothing to do
    _wait_for_end(job)
    assert job.error is None and job.result == {"capture": "/c"} and not job.cancelled


def test_a_job_that_finished_before_it_read_the_cancel_is_done(blender, tmp_path):
    jobs = blender.jobs
    py = fake_python(tmp_path / "python-finishes", 'read line; echo \'{"event": "result", "capture": "/c"}\'')
    job = jobs.Job("Import", ["import"], python=py)
    job.cancel_grace_s = 1e9
    job.start()
    job.cancel()
    _wait_for_end(job)
    assert job.proc.returncode == 0 and job.result == {"capture": "/c"}
    assert job.error is None and not job.cancelled


def test_progress_text_of_the_child_is_the_panel_message(blender, tmp_path):
    jobs = blender.jobs
    from deep4d_addon.core.events import progress_text
    epoch = {"event": "epoch", "part": "shape", "epoch": 3, "epochs": 200, "val_rmse": 0.00425, "eta_s": 31.4}
    lines = [{"event": "start", "part": "shape", "epochs": 200, "start_epoch": 0}, epoch,
             {"event": "checkpoint", "part": "shape", "epoch": 3, "path": "/m/checkpoint.pt"}]
    job = jobs.Job("Train", ["train"])
    for e in lines:
        job._handle("out", json.dumps(e))
    assert job.message == progress_text(epoch) == "shape epoch 3/200, validation 4.2 mm, 31 s left"
    assert job.progress == pytest.approx(3 / 200)


def test_saved_blend_renders_decoded_frames_in_a_fresh_process(tiny_capture, tiny_model, tmp_path):
    """Farm path: save, reopen in a new process, render frames decoded from latents with Cycles."""
    run_blender_script(f"""
        import bpy, addon_utils
        bpy.ops.wm.read_factory_settings(use_empty=True)
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.deep4d.import_capture(directory={str(tiny_capture)!r})
        bpy.ops.deep4d.load_model(directory={str(tiny_model)!r})
        bpy.ops.deep4d.play_sequence(sequence="walk", frame_start=1)
        scene = bpy.context.scene
        scene.frame_start, scene.frame_end = 1, 30
        scene.frame_step = 29
        cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
        scene.collection.objects.link(cam); scene.camera = cam
        cam.location = (0.4, -5.5, 1.0); cam.rotation_euler = (1.5708, 0, 0)
        sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", 'SUN')); scene.collection.objects.link(sun)
        scene.render.engine = 'CYCLES'; scene.cycles.samples = 4; scene.cycles.use_denoising = False
        scene.render.resolution_x = scene.render.resolution_y = 64
        scene.render.filepath = {str(tmp_path / 'f_')!r}
        bpy.ops.wm.save_as_mainfile(filepath={str(tmp_path / 'shot.blend')!r})
    """, tmp=tmp_path)
    out = render_blend_in_fresh_process(tmp_path / "shot.blend", tmp=tmp_path, check="""
        assert obj.deep4d.playback == 'MODEL' and obj.deep4d.model_dir.startswith("//"), obj.deep4d.model_dir
    """)
    assert "STATUS ''" in out
    a = pngio.read_png(tmp_path / "f_0001.png")[..., :3].astype(int)
    b = pngio.read_png(tmp_path / "f_0030.png")[..., :3].astype(int)
    assert np.abs(a - b).mean() > 1.0, "frames 1 and 30 of the walk rendered the same"
