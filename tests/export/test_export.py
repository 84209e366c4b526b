"""Export of any performance (issue 26 part 4): ``export MODEL_DIR OUT`` writes a captured sequence, a planned
track or a mocap drive through Blender's own Alembic and USD exporters, and Blender's importers read back the
decoded vertices (within 1e-5 m, every frame) with their point velocities; every refusal is one line and
leaves nothing behind."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from _support import ROOT, cli, run_blender_script

TOL = 1e-5


@pytest.fixture(scope="module")
def model(tiny_capture, tmp_path_factory):
    """A briefly trained model with an appearance part (the round trip needs a real model, not a good one)."""
    from deep4d_addon import training
    out = tmp_path_factory.mktemp("export_model") / "model"
    training.train(tiny_capture, out, preset="tiny", epochs=3, appearance_epochs=9, emit=lambda e: None)
    return out


def _reference(model_dir, codes, pos, rot):
    from deep4d_addon.model.decoding import ShapeDecoder
    return ShapeDecoder(model_dir).decode_world(codes, pos, rot)


def reimported(path, fps, tmp, frames, start=1):
    """(frames, V, 3) vertices and velocities Blender's importer reads back from ``path`` at scene frames
    ``start`` .. ``start + frames - 1`` (a fresh process with the bpy module; the scene's rate set to ``fps``)."""
    dump = tmp / f"reimport_{path.stem}_{path.suffix[1:]}.npz"
    run_blender_script(f"""
import bpy, numpy as np
bpy.ops.wm.read_factory_settings(use_empty=True)
sc = bpy.context.scene
fps = {float(fps)!r}
sc.render.fps = max(1, round(fps)); sc.render.fps_base = sc.render.fps / fps
path = {str(path)!r}
if path.endswith(".abc"):
    bpy.ops.wm.alembic_import(filepath=path, as_background_job=False)
else:
    bpy.ops.wm.usd_import(filepath=path)
obj = [o for o in sc.objects if o.type == 'MESH'][0]
co, vel, tex = [], [], []
for f in range({start}, {start + frames}):
    sc.frame_set(f)
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    m = ev.data
    v = np.empty(len(m.vertices) * 3, np.float32); m.vertices.foreach_get("co", v)
    w = np.array(ev.matrix_world)
    v = v.reshape(-1, 3) @ w[:3, :3].T + w[:3, 3]
    co.append(v)
    a = m.attributes.get("velocity")
    u = np.zeros(len(m.vertices) * 3, np.float32)
    if a is not None:
        a.data.foreach_get("vector", u)
    vel.append(u.reshape(-1, 3))
images = [i.filepath for i in bpy.data.images]
np.savez({str(dump)!r}, co=np.array(co), vel=np.array(vel), images=np.array(images, dtype=str))
""", tmp=tmp)
    with np.load(dump) as z:
        return z["co"], z["vel"], list(z["images"])


def _export(*args, timeout=300):
    r = cli("export", *args, timeout=timeout)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _check_round_trip(out, expected, fps, tmp):
    co, vel, images = reimported(out, fps, tmp, len(expected))
    err = float(np.abs(co - expected).max())
    assert err <= TOL, f"{out.name}: max |delta| {err:.2e} m"
    want = np.zeros_like(expected)
    want[:-1] = (expected[1:] - expected[:-1]) * np.float32(fps)
    assert np.abs(vel - want).max() <= 1e-3 * max(1.0, float(np.abs(want).max()))
    return err, images


def test_a_captured_sequence_reimports_from_alembic_within_1e5_m_with_its_velocities(model, tmp_path):
    from deep4d_addon.model.modelfile import ModelFolder
    out = tmp_path / "walk.abc"
    res = _export(model, out, "--sequence", "walk")
    m = ModelFolder.open(model)
    expected = _reference(model, *m.latents("walk"))
    assert res["frames"] == len(expected) and res["kind"] == "captured"
    err, _ = _check_round_trip(out, expected, res["fps"], tmp_path)
    assert b".velocities" in out.read_bytes()
    tex = tmp_path / "walk_texture"
    assert sorted(p.name for p in tex.iterdir()) == sorted([f"{i:04d}.png" for i in range(1, 41)] + ["texture.json"])
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("reimport")
                  and not p.name.startswith("script") and p.name != "addon") == ["walk.abc", "walk_texture"]
    print(f"captured: max |delta| {err:.2e} m, {res['seconds']} s")


def test_a_planned_performance_reimports_within_1e5_m(model, tmp_path):
    graph, track, roots = tmp_path / "graph.json", tmp_path / "plan.npy", tmp_path / "roots.npy"
    assert cli("graph", model, graph, timeout=300).returncode == 0
    r = cli("animate", model, graph, track, "--frames", "30", "--roots", roots, "--request", "10:wave")
    assert r.returncode == 0, r.stderr
    out = tmp_path / "plan.abc"
    res = _export(model, out, "--track", track, "--roots", roots, "--frames", "5:25", "--no-texture")
    r7 = np.load(roots)
    expected = _reference(model, np.load(track)[5:25], r7[5:25, :3], r7[5:25, 3:])
    assert res["frames"] == 20 and res["texture"] is None and not (tmp_path / "plan_texture").exists()
    err, _ = _check_round_trip(out, expected, res["fps"], tmp_path)
    print(f"planned: max |delta| {err:.2e} m")


def test_a_mocap_drive_reimports_within_1e5_m_of_what_drive_decodes(model, tiny_capture, tmp_path):
    bvh = tiny_capture / "bvh" / "wave.bvh"
    meshes = tmp_path / "meshes.npy"
    r = cli("drive", model, bvh, tmp_path / "codes.npy", "--meshes", meshes)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "wave.abc"
    res = _export(model, out, "--bvh", bvh, "--no-texture")
    expected = np.load(meshes)
    assert res["kind"] == "mocap" and res["frames"] == len(expected)
    err, _ = _check_round_trip(out, expected, res["fps"], tmp_path)
    print(f"mocap: max |delta| {err:.2e} m")


def test_usd_exports_reimport_with_the_texture_sequence(model, tmp_path):
    from deep4d_addon.model.modelfile import ModelFolder
    out = tmp_path / "walk.usdc"
    res = _export(model, out, "--sequence", "walk", "--frames", "0:12", "--texture-size", "32")
    codes, pos, rot = ModelFolder.open(model).latents("walk")
    expected = _reference(model, codes[:12], pos[:12], rot[:12])
    err, images = _check_round_trip(out, expected, res["fps"], tmp_path)
    assert res["texture_size"] == 32 and any(p.endswith("0001.png") for p in images), images
    print(f"usd: max |delta| {err:.2e} m")


# -- refusals ----------------------------------------------------------------------------------------------

def _refused(*args):
    r = cli("export", *args)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    return lines[0]


def _left(folder):
    return sorted(p.name for p in folder.iterdir())


def test_a_missing_model_and_a_bad_suffix_are_refused_in_one_line(model, tmp_path):
    assert "model folder not found" in _refused(tmp_path / "nope", tmp_path / "a.abc", "--sequence", "walk")
    assert ".abc (Alembic)" in _refused(model, tmp_path / "a.fbx", "--sequence", "walk")
    assert "one performance" in _refused(model, tmp_path / "a.abc")
    assert "no sequence named" in _refused(model, tmp_path / "a.abc", "--sequence", "run", "--no-texture")
    assert _left(tmp_path) == []


def test_outputs_overlapping_the_inputs_are_refused(model, tmp_path):
    assert "may not be written inside" in _refused(model, model / "x.abc", "--sequence", "walk")
    track = tmp_path / "track.usda"
    with open(track, "wb") as f:
        np.save(f, np.zeros((3, 4), np.float32))
    before = track.read_bytes()
    assert "is the input" in _refused(model, track, "--track", track, "--overwrite")
    assert track.read_bytes() == before
    assert sorted(p.name for p in model.iterdir()) == sorted(os.listdir(model))


def test_an_existing_export_is_kept_without_overwrite_and_replaced_with_it(model, tmp_path):
    out = tmp_path / "walk.abc"
    out.write_bytes(b"someone's file")
    assert "exists" in _refused(model, out, "--sequence", "walk", "--no-texture")
    assert out.read_bytes() == b"someone's file"
    (tmp_path / "w.abc").write_bytes(b"")
    (tmp_path / "w_texture").mkdir()
    (tmp_path / "w_texture" / "mine.png").write_bytes(b"mine")
    assert "not a texture sequence an export wrote" in _refused(model, tmp_path / "w.abc", "--sequence", "walk",
                                                                "--overwrite")
    assert _left(tmp_path / "w_texture") == ["mine.png"]
    _export(model, tmp_path / "v.abc", "--sequence", "walk", "--frames", "0:4")
    res = _export(model, tmp_path / "v.abc", "--sequence", "walk", "--frames", "0:6", "--overwrite")
    assert res["frames"] == 6 and len(_left(tmp_path / "v_texture")) == 7
    assert _left(tmp_path) == ["v.abc", "v_texture", "w.abc", "w_texture", "walk.abc"]


def test_a_full_disk_leaves_nothing_behind(model, tmp_path):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    (out_dir / "keep.txt").write_text("mine")
    r = subprocess.run([sys.executable, str(ROOT / "tests" / "fault_writes.py"), "ENOSPC", str(out_dir), "--",
                        "export", str(model), str(out_dir / "walk.abc"), "--sequence", "walk"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "No space left on device" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert _left(out_dir) == ["keep.txt"]


def test_a_cancel_while_blender_runs_leaves_nothing_behind(model, tmp_path):
    from deep4d_addon.core.cancel import Cancelled
    from deep4d_addon.export import cache, performance
    perf = performance.captured(model, "walk").window((0, 3))
    verts = performance.world_vertices(model, perf)
    faces, uv = performance.topology(model)
    asked = []

    def cancel():
        asked.append(1)
        if len(asked) > 2:                  # the child has started
            raise Cancelled("export cancelled by request")

    with pytest.raises(Cancelled):
        cache.write_export(verts, faces, uv, tmp_path / "c.abc", fps=perf.fps,
                           textures=list(performance.texture_frames(model, perf, 16)), cancel=cancel)
    assert _left(tmp_path) == []


def test_the_pc2_point_cache_holds_every_frame_as_float32(tmp_path):
    from deep4d_addon.export.cache import write_pc2
    v = np.random.default_rng(0).random((4, 5, 3)).astype(np.float32)
    write_pc2(tmp_path / "p.pc2", v)
    raw = (tmp_path / "p.pc2").read_bytes()
    assert raw[:12] == b"POINTCACHE2\0"
    version, points, start, rate, samples = np.frombuffer(raw[12:32], dtype="<i4,<i4,<f4,<f4,<i4")[0]
    assert (version, points, start, rate, samples) == (1, 5, 0.0, 1.0, 4)
    assert np.array_equal(np.frombuffer(raw[32:], "<f4").reshape(4, 5, 3), v)
