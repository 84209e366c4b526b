"""Fault corpus, Blender: a model of another capture, hostile ID properties, a capture folder that goes away,
a character linked from another .blend, undo around a bake, a job whose add-on is disabled or whose Blender
closes, and paths with spaces and non-ASCII characters through every operator (issue 9, items 11, 14 and
15, and the add-on's life cycle).

Each case asserts the exact message (an operator's report is the RuntimeError ``bpy.ops`` raises; the frame
handler's is ``obj.deep4d.status``), that its inputs and what was saved before (the capture, the model folder,
an earlier bake) are unchanged, and, where a case could take Blender down, it runs in a fresh process that
must exit normally with no traceback in its output.

The rules under test:

* load: a model is baked onto a character only when what it was trained on (model.json's ``capture``) is
  this character: the capture's skeleton, landmarks and triangles, the mesh's vertex count and triangles,
  each sequence's frame count (the character's sequence table), and the checksum of the capture's files
  when the capture is here.  A refusal names the difference and leaves the previous bake as it was.
* handler: no exception of any type escapes a frame handler.  The status says why (a Deep4DError's message,
  or the type and message of an unexpected error, whose traceback is printed once); the mesh keeps its last
  frame; the next frame builds the source again, so what was put right plays by itself.
* baked properties: each message names the property and sequence (``deep4d_root_rotation['walk']``) and the
  reason, never a numpy message.
* a capture folder that is gone is named (``capture folder not found: PATH``) within a second (it is looked
  at once a second, and when a read fails) and then on every frame, whatever was decoded ahead or is still
  open, and playback resumes when it is back.
* library data is read-only: a linked character is not played or baked and its status says why; a library
  override with a local mesh plays its library's bake with its own (overridable, saved) settings.
* a bake never reuses a ``bake_version`` of this session, so an undo followed by a new bake plays the new one.
* disabling the add-on while a job runs cancels the child by the stdin message, waits briefly, then
  terminates it; a child whose parent is gone (Blender closed) sees its stdin end, saves a checkpoint, exits.
"""
import hashlib
import json
import os
import shutil
import stat
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from _support import run_blender_script


TESTS = Path(__file__).resolve().parent
ODD = "Dossier été ✓"           # a folder name with spaces and non-ASCII characters, used throughout
T = 40                          # frames per sequence of the tiny capture
DIM = 128 + 7 * 22              # its model's code width: the latent, then the pose code (7 floats a joint)
AGAIN = "; load the model again"
BAKED = ("deep4d_latents", "deep4d_root_position", "deep4d_root_rotation")


# -- helpers -----------------------------------------------------------------------------------------------
def tree(root: Path) -> dict:
    """{relative path: sha256 of its bytes} for every file under ``root`` (what "unchanged" compares)."""
    root = Path(root)
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def bake_of(obj) -> dict:
    """A copy of everything a bake wrote on the character."""
    out = {"bake_version": obj.deep4d.bake_version, "model_dir": obj.deep4d.model_dir,
           "model_info": obj.deep4d.model_info, "latent_dim": obj.get("deep4d_latent_dim")}
    for key in BAKED:
        group = obj.get(key)
        out[key] = None if group is None else {n: np.array(group[n]) for n in group.keys()}
    return out


def assert_same_bake(a: dict, b: dict) -> None:
    assert {k: v for k, v in a.items() if k not in BAKED} == {k: v for k, v in b.items() if k not in BAKED}
    for key in BAKED:
        assert (a[key] is None) == (b[key] is None), key
        if a[key] is not None:
            assert a[key].keys() == b[key].keys(), key
            for n in a[key]:
                np.testing.assert_array_equal(a[key][n], b[key][n])


def refused(call) -> str:
    """The message of the error an operator reported (``bpy.ops`` raises it as a RuntimeError)."""
    with pytest.raises(RuntimeError) as e:
        call()
    text = str(e.value)
    assert text.startswith("Error: "), text
    return text[len("Error: "):].rstrip("\n")


def mesh_co(obj) -> np.ndarray:
    co = np.empty(len(obj.data.vertices) * 3, np.float32)
    obj.data.attributes["position"].data.foreach_get("vector", co)
    return co.reshape(-1, 3)


def copy_model(tiny_model, tmp_path, name="model") -> Path:
    out = tmp_path / "Modèles ✓" / name
    shutil.copytree(tiny_model, out)
    return out


def cut_sequence(model: Path, sequence: str, frames: int | None) -> None:
    """Make ``model`` a model trained on the first ``frames`` frames of ``sequence`` (None: without it)."""
    z = dict(np.load(model / "latents.npz"))
    keys = [f"{sequence}.{k}" for k in ("mu", "root_position", "root_rotation", "pose_code") if f"{sequence}.{k}" in z]
    for k in keys:
        if frames is None:
            del z[k]
        else:
            z[k] = z[k][:frames]
    np.savez(model / "latents.npz", **z)
    m = json.loads((model / "model.json").read_text())
    seqs = m["capture"]["sequences"]
    if frames is None:
        m["capture"]["sequences"] = [s for s in seqs if s["name"] != sequence]
        del m["split"][sequence]
    else:
        next(s for s in seqs if s["name"] == sequence)["frames"] = frames
        m["split"][sequence] = {k: [i for i in v if i < frames] for k, v in m["split"][sequence].items()}
    (model / "model.json").write_text(json.dumps(m))


def decode(model_dir, sequence, frame, shift=0.0):
    from deep4d_addon.model.decoding import ShapeDecoder
    from deep4d_addon.model.modelfile import ModelFolder
    model = ModelFolder.open(model_dir)
    code = model.latents(sequence)[0][frame].copy()
    code[:model.latent_dim] += np.float32(shift)          # the latent; a corrective model's pose code follows
    return ShapeDecoder(model).decode(code).copy()


@pytest.fixture
def capture(tiny_capture, tmp_path):
    """A copy of the tiny capture under a folder with spaces and non-ASCII characters."""
    out = tmp_path / ODD / "tiny"
    shutil.copytree(tiny_capture, out)
    return out


@pytest.fixture
def character(blender, capture, tiny_model):
    """The tiny character with the tiny model baked, playing the walk from frame 1, shown at frame 3."""
    import bpy
    assert bpy.ops.deep4d.import_capture(directory=str(capture)) == {'FINISHED'}
    obj = bpy.context.active_object
    assert bpy.ops.deep4d.load_model(directory=str(tiny_model)) == {'FINISHED'}
    assert bpy.ops.deep4d.play_sequence(sequence="walk", frame_start=1) == {'FINISHED'}
    bpy.context.scene.frame_set(3)
    assert obj.deep4d.status == ""
    return obj


@pytest.fixture
def clock(blender, monkeypatch):
    """The add-on's ``playback.clock`` moved by hand: what is on disk is looked at once a second, not on every
    frame (``advance()``: a second goes by), without sleeping."""
    class Clock:
        now = 100.0

        def advance(self, seconds=blender.deep4d_addon.playback.frames.CHECK_EVERY):
            self.now += seconds
    c = Clock()
    monkeypatch.setattr(blender.deep4d_addon.playback.frames, "clock", lambda: c.now)
    return c


# -- item 11: a model of another capture is refused at load ------------------------------------------------
@pytest.mark.parametrize("capture_here", [True, False], ids=["capture here", "capture moved away"])
def test_a_model_trained_on_fewer_frames_is_refused_at_load_and_the_bake_kept(character, capture, tiny_model,
                                                                                  tmp_path, capture_here):
    import bpy
    bad = copy_model(tiny_model, tmp_path, "fewer frames")
    cut_sequence(bad, "walk", 30)
    before, trees = bake_of(character), (tree(capture), tree(bad), tree(tiny_model))
    if not capture_here:
        capture.rename(capture.with_name("away"))
    assert refused(lambda: bpy.ops.deep4d.load_model(directory=str(bad))) == (
        f"{bad}: model trained on 30 frames of sequence 'walk', tiny's has 40; train it on this capture")
    assert_same_bake(before, bake_of(character))
    if not capture_here:
        capture.with_name("away").rename(capture)
    assert (tree(capture), tree(bad), tree(tiny_model)) == trees
    bpy.context.scene.frame_set(36)           # the earlier bake still plays, to the walk's last frames
    assert character.deep4d.status == ""
    np.testing.assert_allclose(mesh_co(character), decode(tiny_model, "walk", 35), atol=1e-5)


def test_a_model_trained_on_another_capture_of_the_same_body_is_refused(blender, capture, tiny_model):
    import bpy
    other = capture.with_name("other capture")
    shutil.copytree(capture, other)
    walk = other / "walk" / "vertices.npy"
    v = np.load(walk)
    v[:, :, 2] += np.float32(0.25)            # the same body, the same frame counts, other frames
    np.save(walk, v)
    assert bpy.ops.deep4d.import_capture(directory=str(other)) == {'FINISHED'}
    obj = bpy.context.active_object
    trees = tree(other), tree(tiny_model)
    assert refused(lambda: bpy.ops.deep4d.load_model(directory=str(tiny_model))) == (
        f"{tiny_model}: model trained on another capture than {other} (the checksum of its files differs: "
        "another capture of the same body, or this one changed since); train it on this capture")
    assert "deep4d_latents" not in obj and obj.deep4d.model_dir == "" and obj.deep4d.bake_version == 0
    assert (tree(other), tree(tiny_model)) == trees
    bpy.context.scene.frame_set(5)
    assert obj.deep4d.status == "" and obj.deep4d.playback == 'CAPTURE'


def test_a_model_without_one_of_the_sequences_is_refused(character, capture, tiny_model, tmp_path):
    import bpy
    bad = copy_model(tiny_model, tmp_path, "walk only")
    cut_sequence(bad, "wave", None)
    before, trees = bake_of(character), (tree(capture), tree(bad))
    assert refused(lambda: bpy.ops.deep4d.load_model(directory=str(bad))) == (
        f"{bad}: no latents for sequence(s) wave of tiny (the model was trained on walk); train it on this capture")
    assert_same_bake(before, bake_of(character))
    assert (tree(capture), tree(bad)) == trees


@pytest.mark.parametrize("capture_here", [True, False], ids=["capture here", "capture moved away"])
def test_a_model_of_other_triangles_is_refused(character, capture, tiny_model, tmp_path, capture_here):
    import bpy
    bad = copy_model(tiny_model, tmp_path, "other triangles")
    m = json.loads((bad / "model.json").read_text())
    m["capture"]["topology"] = hashlib.sha256(b"another face list").hexdigest()
    (bad / "model.json").write_text(json.dumps(m))
    before = bake_of(character)
    if capture_here:        # the capture's own triangles are compared first (ModelFolder.check_capture)
        want = (f"{capture}: the capture's triangles differ from the model's (1,690 faces trained on, capture has "
                "1,690 or a different face list)")
    else:                   # else the mesh's
        capture.rename(capture.with_name("away"))
        want = (f"{bad}: model trained on another face list than tiny's mesh (1,690 faces trained on, the mesh "
                "has 1,690)")
    assert refused(lambda: bpy.ops.deep4d.load_model(directory=str(bad))) == want
    assert_same_bake(before, bake_of(character))


# -- items 11 and 15: whatever the ID properties hold, the handler names it and never raises ---------------
def _set(obj, key, value):
    obj[key] = value


def _set_in(obj, key, seq, value):
    obj[key][seq] = value


def _replace_in(obj, key, seq, value):
    """A new table with one entry replaced (assigning into an existing array writes in place, same length)."""
    table = {n: np.array(obj[key][n]) for n in obj[key].keys()}
    table[seq] = value
    obj[key] = table


def _pop(obj, key, seq):
    obj[key].pop(seq)


def _sequence_frames(obj, n):
    obj.deep4d.sequences["walk"].frames = n


# (id, change, status): each change is made on the freshly baked character, then the next frame is shown.
HOSTILE = [
    ("deleted latents", lambda o: o.pop("deep4d_latents"),
     "no latents baked on this character (no deep4d_latents); train or load a model"),
    ("deleted root positions", lambda o: o.pop("deep4d_root_position"),
     f"deep4d_root_position is missing (the character has deep4d_latents){AGAIN}"),
    ("deleted root rotations", lambda o: o.pop("deep4d_root_rotation"),
     f"deep4d_root_rotation is missing (the character has deep4d_latents){AGAIN}"),
    ("deleted latent size", lambda o: o.pop("deep4d_latent_dim"),
     f"deep4d_latent_dim is missing (the character has deep4d_latents){AGAIN}"),
    ("deleted walk latents", lambda o: _pop(o, "deep4d_latents", "walk"),
     f"no baked latents for sequence 'walk' (baked: wave){AGAIN}"),
    ("deleted walk root positions", lambda o: _pop(o, "deep4d_root_position", "walk"),
     f"deep4d_root_position['walk'] is missing{AGAIN}"),
    ("latents are text", lambda o: _set(o, "deep4d_latents", "mu"),
     f"deep4d_latents is text, not a table of sequences{AGAIN}"),
    ("latents are a number", lambda o: _set(o, "deep4d_latents", 3),
     f"deep4d_latents is the single number 3, not a table of sequences{AGAIN}"),
    ("root positions are an array", lambda o: _set(o, "deep4d_root_position", [1.0, 2.0, 3.0]),
     f"deep4d_root_position is a list of 3 items, not a table of sequences{AGAIN}"),
    ("latents are an empty table", lambda o: _set(o, "deep4d_latents", {}),
     f"deep4d_latents holds no sequence{AGAIN}"),
    ("walk latents are text", lambda o: _set_in(o, "deep4d_latents", "walk", "x"),
     f"deep4d_latents['walk'] is text, not an array of numbers{AGAIN}"),
    ("walk latents are a table", lambda o: _set_in(o, "deep4d_latents", "walk", {"mu": [1.0]}),
     f"deep4d_latents['walk'] is a table, not an array of numbers{AGAIN}"),
    ("walk latents are rows of 5", lambda o: _set_in(o, "deep4d_latents", "walk", [[1.0] * 5] * 7),
     f"deep4d_latents['walk'] is an array of shape (7, 5), expected {DIM} numbers per frame{AGAIN}"),
    ("walk latents one short", lambda o: _replace_in(o, "deep4d_latents", "walk", np.zeros(T * DIM - 1)),
     f"deep4d_latents['walk'] holds {T * DIM - 1:,} numbers; the character's sequence has 40 frames of {DIM} "
     f"(deep4d_latent_dim), {T * DIM:,} numbers{AGAIN}"),
    ("walk latents empty", lambda o: _replace_in(o, "deep4d_latents", "walk", np.zeros(0, np.float32)),
     f"deep4d_latents['walk'] holds 0 numbers; the character's sequence has 40 frames of {DIM} "
     f"(deep4d_latent_dim), {T * DIM:,} numbers{AGAIN}"),
    ("walk latents NaN", lambda o: _replace_in(o, "deep4d_latents", "walk", np.full(T * DIM, np.nan, np.float32)),
     f"deep4d_latents['walk']: frame 0 holds nan (number 0), not a finite float32{AGAIN}"),
    ("walk latents beyond float32", lambda o: _replace_in(o, "deep4d_latents", "walk",
                                                          np.r_[np.zeros(300), 1e39, np.zeros(T * DIM - 301)]),
     f"deep4d_latents['walk']: frame {300 // DIM} holds 1e+39 (number {300 % DIM}), not a finite float32{AGAIN}"),
    ("walk root rotations zero", lambda o: _replace_in(o, "deep4d_root_rotation", "walk", np.zeros(T * 4)),
     f"deep4d_root_rotation['walk']: frame 0 is not a unit quaternion (w, x, y, z){AGAIN}"),
    ("walk root positions short", lambda o: _replace_in(o, "deep4d_root_position", "walk", np.zeros(3 * (T - 1))),
     f"deep4d_root_position['walk'] holds 117 numbers; the character's sequence has 40 frames of 3, 120 "
     f"numbers{AGAIN}"),
    ("an extra sequence of 7 numbers", lambda o: _set_in(o, "deep4d_latents", "zzz", [1.0] * 7),
     f"deep4d_latents['zzz'] holds 7 numbers, not whole frames of {DIM} (deep4d_latent_dim){AGAIN}"),
    ("latent size 2.5", lambda o: _set(o, "deep4d_latent_dim", 2.5),
     f"deep4d_latent_dim must be a whole number of at least 1, got 2.5{AGAIN}"),
    ("latent size text", lambda o: _set(o, "deep4d_latent_dim", "128"),
     f"deep4d_latent_dim must be a whole number of at least 1, got '128'{AGAIN}"),
    ("latent size 0", lambda o: _set(o, "deep4d_latent_dim", 0),
     f"deep4d_latent_dim must be a whole number of at least 1, got 0{AGAIN}"),
    ("latent size 64", lambda o: _set(o, "deep4d_latent_dim", 64),
     f"deep4d_latents['walk'] holds {T * DIM:,} numbers; the character's sequence has 40 frames of 64 "
     f"(deep4d_latent_dim), 2,560 numbers{AGAIN}"),
    ("latent size huge", lambda o: _set(o, "deep4d_latent_dim", 2 ** 31 - 1),
     f"deep4d_latents['walk'] holds {T * DIM:,} numbers; the character's sequence has 40 frames of 2147483647 "
     f"(deep4d_latent_dim), 85,899,345,880 numbers{AGAIN}"),
    ("schema text", lambda o: _set(o, "deep4d_schema", "1"), "tiny: deep4d_schema is '1', expected a whole number"),
    ("schema newer", lambda o: _set(o, "deep4d_schema", 99),
     "tiny was saved by a newer Deep4D (character schema 99, this one reads up to 1); update the add-on"),
    ("sequence table says 0 frames", lambda o: _sequence_frames(o, 0),
     f"deep4d_latents['walk'] holds {T * DIM:,} numbers; the character's sequence has 0 frames of {DIM} "
     f"(deep4d_latent_dim), 0 numbers{AGAIN}"),
    ("sequence table emptied", lambda o: o.deep4d.sequences.clear(), "sequence 'walk' is not one of this character's"),
    ("sequence that is not one", lambda o: setattr(o.deep4d, "sequence", "nope"),
     "sequence 'nope' is not one of this character's"),
    ("mesh of no vertices", lambda o: setattr(o, "data", __import__("bpy").data.meshes.new("empty")),
     "walk: 935 vertices per frame, the object's mesh has 0"),
]


def apply_hostile(obj, change) -> None:
    """Make a change a person or a script could make, as a script would: then a new bake_version."""
    change(obj)
    obj.deep4d.bake_version += 1


@pytest.mark.parametrize("change, status", [h[1:] for h in HOSTILE], ids=[h[0] for h in HOSTILE])
def test_hostile_id_properties_are_named_in_the_status_never_raised(character, capture, change, status):
    import bpy
    last, trees = mesh_co(character).copy(), tree(capture)
    apply_hostile(character, change)
    for f in (4, 5):                # the next frames: the same status, the mesh as it was
        bpy.context.scene.frame_set(f)
        assert character.deep4d.status == status
    if len(character.data.vertices) == len(last):
        np.testing.assert_array_equal(mesh_co(character), last)
    assert tree(capture) == trees


def test_deleting_a_baked_property_needs_no_new_bake_version_and_loading_again_repairs_it(character,
                                                                                             tiny_model):
    import bpy
    version = character.deep4d.bake_version
    del character["deep4d_root_rotation"]           # as a person would in the Custom Properties panel, ...
    character.update_tag()                          # ... which tags the object: a depsgraph update tells
    bpy.context.view_layer.update()
    bpy.context.scene.frame_set(4)
    assert character.deep4d.status == f"deep4d_root_rotation is missing (the character has deep4d_latents){AGAIN}"
    assert character.deep4d.bake_version == version
    assert bpy.ops.deep4d.load_model(directory=str(tiny_model)) == {'FINISHED'}     # what the status says
    bpy.context.scene.frame_set(5)
    assert character.deep4d.status == ""
    np.testing.assert_allclose(mesh_co(character), decode(tiny_model, "walk", 4), atol=1e-5)


def test_an_unexpected_error_of_any_type_is_a_status_and_one_traceback(blender, character, capfd):
    import bpy
    pb = blender.deep4d_addon.playback.frames

    class Broken(pb.FrameSource):
        name, frames, num_vertices = "broken", 10, 935

        def __init__(self, fail):
            super().__init__()
            self.fail = fail

        def shape(self, key, out):
            if self.fail == "shape":
                raise IndexError("list index out of range")
            out[...] = 0.0

        def root(self, i0, i1, f):
            return None if self.fail == "root" else super().root(i0, i1, f)   # Matrix(None): a TypeError

    last = mesh_co(character).copy()
    capfd.readouterr()
    blender.sources.attach(character, Broken("shape"))
    for f in (4, 5, 6):
        bpy.context.scene.frame_set(f)
    want = "unexpected IndexError: list index out of range (see the console; please report it)"
    assert character.deep4d.status == want
    np.testing.assert_array_equal(mesh_co(character), last)
    out = capfd.readouterr()
    assert (out.out + out.err).count(want) == 1, "printed once, not once a frame"
    assert (out.out + out.err).count("Traceback") == 1
    blender.sources.attach(character, Broken("root"))
    bpy.context.scene.frame_set(7)
    assert character.deep4d.status.startswith("unexpected TypeError: ")
    blender.sources.detach(character)
    bpy.context.scene.frame_set(8)
    assert character.deep4d.status == ""


@pytest.mark.slow
def test_hostile_id_properties_in_a_fresh_process_and_in_a_saved_blend(capture, tiny_model, tmp_path):
    """The same changes in a new Blender, each read from scratch; one of them saved and opened again."""
    out = run_blender_script(f"""
        import sys, json
        sys.path[:0] = [{str(TESTS)!r}, {str(TESTS.parent)!r}]
        import bpy, addon_utils
        from test_faults_blender import HOSTILE, apply_hostile
        bpy.ops.wm.read_factory_settings(use_empty=True)
        addon_utils.enable("deep4d", default_set=True)
        statuses = {{}}
        for name, change, _ in HOSTILE:
            bpy.ops.wm.read_homefile(use_empty=True)            # a new file; the add-on stays enabled
            bpy.ops.deep4d.import_capture(directory={str(capture)!r})
            obj = bpy.context.active_object
            bpy.ops.deep4d.load_model(directory={str(tiny_model)!r})
            bpy.ops.deep4d.play_sequence(sequence="walk", frame_start=1)
            apply_hostile(obj, change)
            bpy.context.scene.frame_set(4)
            statuses[name] = obj.deep4d.status
            if name == "walk latents NaN":
                bpy.ops.wm.save_as_mainfile(filepath={str(tmp_path / 'hostile.blend')!r})
        bpy.ops.wm.open_mainfile(filepath={str(tmp_path / 'hostile.blend')!r})
        obj = next(o for o in bpy.context.scene.objects if o.deep4d.is_character)
        bpy.context.scene.frame_set(6)
        statuses["reopened"] = obj.deep4d.status
        print("STATUSES", json.dumps(statuses))
    """, tmp=tmp_path)
    got = json.loads(out.split("STATUSES ", 1)[1].splitlines()[0])
    assert got == {**{name: status for name, _, status in HOSTILE},
                   "reopened": f"deep4d_latents['walk']: frame 0 holds nan (number 0), not a finite float32{AGAIN}"}


# -- item 14: the capture folder goes away during playback -------------------------------------------------
def test_a_capture_folder_gone_during_playback_is_named_and_playback_resumes_when_it_is_back(blender,
                                                                                                 capture, clock):
    import bpy
    from deep4d_addon.io.capture import Capture
    frames = np.asarray(Capture.open(capture).vertices("walk"))
    assert bpy.ops.deep4d.import_capture(directory=str(capture)) == {'FINISHED'}
    obj = bpy.context.active_object
    scene = bpy.context.scene
    for f in (1, 2, 3):                     # forward: frames ahead are read and their textures decoded
        scene.frame_set(f)
    last = mesh_co(obj).copy()
    away = capture.with_name("moved away")
    capture.rename(away)
    clock.advance()                         # the folder is looked at once a second (or when a read fails)
    for f in (4, 5):
        scene.frame_set(f)
        assert obj.deep4d.status == f"capture folder not found: {capture}"
        np.testing.assert_array_equal(mesh_co(obj), last)
    away.rename(capture)
    scene.frame_set(6)
    assert obj.deep4d.status == ""
    np.testing.assert_array_equal(mesh_co(obj), frames[5])
    copy = capture.with_name("kept")
    shutil.copytree(capture, copy)
    shutil.rmtree(capture)                  # deleted: the files it had open are still readable
    clock.advance()
    scene.frame_set(7)
    assert obj.deep4d.status == f"capture folder not found: {capture}"
    np.testing.assert_array_equal(mesh_co(obj), frames[5])
    copy.rename(capture)                    # a copy put back: read afresh
    scene.frame_set(8)
    assert obj.deep4d.status == ""
    np.testing.assert_array_equal(mesh_co(obj), frames[7])


def test_a_shape_only_model_plays_its_shapes_without_the_capture_and_says_so(blender, capture,
                                                                                tiny_shape_cli, clock):
    import bpy
    from deep4d_addon.io.textures import to_blender_pixels
    from deep4d_addon.io.capture import Capture
    model = tiny_shape_cli[0]
    textures = Capture.open(capture)
    assert bpy.ops.deep4d.import_capture(directory=str(capture)) == {'FINISHED'}
    obj = bpy.context.active_object
    assert bpy.ops.deep4d.load_model(directory=str(model)) == {'FINISHED'}
    assert bpy.ops.deep4d.play_sequence(sequence="walk", frame_start=1) == {'FINISHED'}
    scene = bpy.context.scene

    def pixels():
        w, h = obj.deep4d.texture.size
        px = np.empty(w * h * 4, np.float32)
        obj.deep4d.texture.pixels.foreach_get(px)
        return px.reshape(h, w, 4)
    scene.frame_set(3)
    assert obj.deep4d.status == ""
    np.testing.assert_allclose(pixels(), to_blender_pixels(textures.texture("walk", 2)), atol=1e-6)
    capture.rename(capture.with_name("away"))
    clock.advance()
    scene.frame_set(4)
    assert obj.deep4d.status == (f"capture folder not found: {capture}; the model's shapes play without the "
                                 "capture's textures")
    np.testing.assert_allclose(mesh_co(obj), decode(model, "walk", 3), atol=1e-5)
    capture.with_name("away").rename(capture)
    clock.advance()                         # the shapes play on: the capture is found back within a second
    scene.frame_set(5)
    assert obj.deep4d.status == ""
    np.testing.assert_allclose(pixels(), to_blender_pixels(textures.texture("walk", 4)), atol=1e-6)


@pytest.mark.slow
def test_a_capture_folder_deleted_while_rendering_frames_in_a_fresh_process(capture, tmp_path):
    out = run_blender_script(f"""
        import shutil, bpy, addon_utils
        bpy.ops.wm.read_factory_settings(use_empty=True)
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.deep4d.import_capture(directory={str(capture)!r})
        obj = bpy.context.active_object
        scene = bpy.context.scene
        from deep4d.deep4d_addon.playback import frames as playback       # a second goes by while the frames render:
        now = [100.0]
        playback.clock = lambda: now[0]
        for f in range(1, 6):
            scene.frame_set(f)
        shutil.rmtree({str(capture)!r})
        now[0] += playback.CHECK_EVERY
        for f in range(6, 12):
            scene.frame_set(f)
        print("STATUS", repr(obj.deep4d.status))
    """, tmp=tmp_path)
    assert f"STATUS {f'capture folder not found: {capture}'!r}" in out


# -- a character linked from another .blend ---------------------------------------------------------------
@pytest.mark.slow
def test_a_linked_character_is_not_written_into_and_an_override_with_a_local_mesh_plays(capture, tiny_model,
                                                                                        tmp_path):
    lib = tmp_path / "Bibliothèque ✓" / "characters.blend"
    user = tmp_path / "shots" / "shot 1" / "shot.blend"      # another depth: the library's "//" paths differ
    lib.parent.mkdir()
    user.parent.mkdir(parents=True)
    out = run_blender_script(f"""
        import json, sys, numpy as np
        sys.path[:0] = [{str(TESTS)!r}, {str(TESTS.parent)!r}]
        import bpy, addon_utils
        from test_faults_blender import mesh_co, refused
        bpy.ops.wm.read_factory_settings(use_empty=True)
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.deep4d.import_capture(directory={str(capture)!r})
        bpy.ops.deep4d.load_model(directory={str(tiny_model)!r})
        bpy.ops.deep4d.play_sequence(sequence="walk", frame_start=1)
        bpy.context.scene.frame_set(1)
        bpy.ops.wm.save_as_mainfile(filepath={str(lib)!r})
        lib_bytes = open({str(lib)!r}, "rb").read()

        bpy.ops.wm.read_homefile(use_empty=True)
        bpy.ops.wm.save_as_mainfile(filepath={str(user)!r})
        with bpy.data.libraries.load({str(lib)!r}, link=True, relative=True) as (src, dst):
            dst.objects = ["tiny"]
        linked = dst.objects[0]
        bpy.context.scene.collection.objects.link(linked)
        bpy.context.view_layer.objects.active = linked
        r = {{}}
        co, basis = mesh_co(linked).copy(), np.array(linked.matrix_basis)
        props = {{k: np.array(linked[k]["walk"]) for k in ("deep4d_latents", "deep4d_root_position")}}
        bpy.context.scene.frame_set(9)
        r["linked status"] = linked.deep4d.status
        r["linked untouched"] = bool(np.array_equal(co, mesh_co(linked)) and
                                     np.array_equal(basis, np.array(linked.matrix_basis)) and
                                     all(np.array_equal(v, np.array(linked[k]["walk"])) for k, v in props.items()))
        r["load_model"] = refused(lambda: bpy.ops.deep4d.load_model(directory={str(tiny_model)!r}))
        r["play_sequence"] = refused(lambda: bpy.ops.deep4d.play_sequence(sequence="wave", frame_start=1))
        bpy.ops.wm.save_mainfile()
        r["linked capture_dir"] = linked.deep4d.capture_dir        # save_pre leaves the library's paths alone

        over = linked.override_hierarchy_create(bpy.context.scene, bpy.context.view_layer, do_fully_editable=True)
        bpy.context.scene.frame_set(10)
        r["override status"] = over.deep4d.status
        bpy.context.view_layer.objects.active = over
        r["override load_model"] = refused(lambda: bpy.ops.deep4d.load_model(directory={str(tiny_model)!r}))
        over.data = over.data.copy()                 # a local mesh: the override plays
        bpy.context.view_layer.objects.active = over
        assert bpy.ops.deep4d.play_sequence(sequence="wave", frame_start=1) == {{'FINISHED'}}
        bpy.context.scene.frame_set(12)
        r["override playing"] = [over.deep4d.status, mesh_co(over).tolist()]
        bpy.ops.wm.save_mainfile()
        bpy.ops.wm.open_mainfile(filepath={str(user)!r})
        over = next(o for o in bpy.context.scene.objects if o.override_library is not None)
        bpy.context.scene.frame_set(12)
        r["reopened override"] = [over.deep4d.sequence, over.deep4d.status, mesh_co(over).tolist()]
        r["library unchanged"] = open({str(lib)!r}, "rb").read() == lib_bytes
        print("RESULT", json.dumps(r))
    """, tmp=tmp_path)
    r = json.loads(out.split("RESULT ", 1)[1].splitlines()[0])
    how = "Object > Relations > Make Local > Selected Objects and Data"
    assert r["linked status"] == (f"linked from {lib}: library data is read-only, so it is not played here; make it "
                                  f"local ({how}), or make a library override with a local mesh, to play it")
    assert r["linked untouched"] and r["library unchanged"]
    assert r["load_model"] == (f"tiny is linked from {lib}: a bake would not be saved with this file; load the "
                               f"model in {lib}, or make the character local ({how})")
    assert r["play_sequence"] == f"tiny: {r['linked status']}"
    assert r["linked capture_dir"] == "//../" + capture.parent.name + "/tiny"
    assert r["override status"] == (f"its mesh 'tiny' is linked from {lib}: library data is read-only, so it is "
                                    f"not played here; make the mesh local ({how}) to play it")
    assert r["override load_model"] == (f"tiny is a library override of a character in {lib}: a bake would not "
                                        f"be saved with this file; load the model in {lib}, or make the character "
                                        f"local ({how})")
    want = decode(tiny_model, "wave", 11)
    assert r["override playing"][0] == "" and r["reopened override"][:2] == ["wave", ""]
    np.testing.assert_allclose(np.array(r["override playing"][1]), want, atol=1e-5)
    np.testing.assert_allclose(np.array(r["reopened override"][2]), want, atol=1e-5)


# -- undo and redo around a bake ---------------------------------------------------------------------------
def test_undo_and_redo_around_a_bake_play_the_bake_they_bring_back(blender, capture, tiny_model, tmp_path):
    import bpy

    def shifted(name, shift):
        m = copy_model(tiny_model, tmp_path, name)
        z = dict(np.load(m / "latents.npz"))
        z["walk.mu"] = z["walk.mu"] + np.float32(shift)
        np.savez(m / "latents.npz", **z)
        return m
    models = {"A": (tiny_model, 0.0), "B": (shifted("B", 0.5), 0.5), "C": (shifted("C", -0.5), -0.5)}
    want = {k: decode(tiny_model, "walk", 4, shift) for k, (_, shift) in models.items()}

    def shown():
        obj = bpy.data.objects["tiny"]
        bpy.context.scene.frame_set(5)
        assert obj.deep4d.status == ""
        co = mesh_co(obj)
        for k, w in want.items():
            if np.abs(co - w).max() < 1e-5:
                return k
        return None

    def load(k):
        bpy.context.view_layer.objects.active = bpy.data.objects["tiny"]
        assert bpy.ops.deep4d.load_model(directory=str(models[k][0])) == {'FINISHED'}
        bpy.ops.ed.undo_push(message=f"Load Model {k}")     # what the UI does after an UNDO operator
    bpy.ops.deep4d.import_capture(directory=str(capture))
    bpy.ops.deep4d.play_sequence(sequence="walk", frame_start=1)
    bpy.ops.ed.undo_push(message="Import")
    load("A")
    assert shown() == "A"
    load("B")
    assert shown() == "B"
    bpy.ops.ed.undo()
    assert shown() == "A"
    bpy.ops.ed.redo()
    assert shown() == "B"
    bpy.ops.ed.undo()               # back to A's bake, and straight to another load, no frame between
    load("C")
    assert shown() == "C"
    bpy.ops.ed.undo()
    assert shown() == "A"


# -- jobs: the add-on disabled while one runs; Blender closed while training --------------------------------
def fake_python(path: Path, body: str) -> str:
    path.write_text("#!/bin/sh\n" + body + "\n")
    path.chmod(path.stat().st_mode | stat.S_IEXEC)
    return str(path)


def test_disabling_the_addon_cancels_the_running_job_by_its_stdin_message(blender, tmp_path, capfd):
    import addon_utils
    import bpy
    jobs = blender.jobs
    py = fake_python(tmp_path / "python-reads-stdin",
                     'echo \'{"event": "start"}\'; read line; '
                     f'echo "$line" > "{tmp_path / "got.txt"}"; '
                     'echo \'{"event": "cancelled", "part": "shape", "epoch": 4, "signal": "request", '
                     '"checkpoint": "/m/checkpoint.pt"}\'; exit 143')
    job = jobs.Job("Train", ["train"], python=py, scene=bpy.context.scene)
    jobs.start(job)
    terminated = []
    job.proc.terminate = lambda: terminated.append("terminate")
    job.proc.kill = lambda: terminated.append("kill")
    addon_utils.disable("deep4d", default_set=True)
    assert job.proc.returncode == 143 and not terminated, "stopped by the message, never terminated"
    assert (tmp_path / "got.txt").read_text() == "cancel\n"
    assert not bpy.app.timers.is_registered(jobs._timer) and jobs.current() is None
    assert ("Deep4D: Train: stopped because the add-on was disabled: shape cancelled at epoch 4, checkpoint "
            "saved (exit status 143)") in capfd.readouterr().out
    addon_utils.enable("deep4d", default_set=True)
    assert jobs.current() is None
    again = jobs.Job("Import", ["import"], python=fake_python(tmp_path / "python-done",
                                                              'echo \'{"event": "result", "capture": "/c"}\''))
    jobs.run_blocking(again)            # a new job runs as before
    assert again.error is None and again.result == {"capture": "/c"}


def test_disabling_the_addon_terminates_a_child_that_does_not_stop_on_the_message(blender, tmp_path):
    import addon_utils
    import bpy
    jobs = blender.jobs
    py = fake_python(tmp_path / "python-deaf", 'echo \'{"event": "start"}\'; exec sleep 60')
    job = jobs.Job("Train", ["train"], python=py, scene=bpy.context.scene)
    job.unregister_grace_s = 0.2
    jobs.start(job)
    addon_utils.disable("deep4d", default_set=True)
    assert job.proc.returncode == -15, "terminated after the short wait"
    addon_utils.enable("deep4d", default_set=True)
    s = bpy.context.scene.deep4d
    assert not s.job_running and s.job_message == "Train: stopped because the add-on was disabled"


def _wait_gone(pid: int, limit_s: float = 300.0) -> None:
    """Until process ``pid`` ended (gone, or a zombie nobody reaps); the limit only stops a hung test."""
    t0 = time.monotonic()
    while True:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (FileNotFoundError, ProcessLookupError, IndexError):
            return
        if state == "Z":
            return
        if time.monotonic() - t0 > limit_s:
            os.kill(pid, 9)
            pytest.fail(f"the training child {pid} did not stop after its parent closed")
        time.sleep(0.1)


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="watches the orphaned child through /proc")
def test_blender_closed_while_training_the_child_saves_a_checkpoint_and_exits(capture, tmp_path):
    """A fresh Blender starts a training job and dies (os._exit: its pipes close with it, as when Blender is
    closed or crashes); the child sees its stdin end, saves a checkpoint and exits."""
    model = tmp_path / ODD / "model"
    out = run_blender_script(f"""
        import os, time, bpy, addon_utils
        bpy.ops.wm.read_factory_settings(use_empty=True)
        mod = addon_utils.enable("deep4d", default_set=True)
        job = mod.jobs.Job("Train", ["train", {str(capture)!r}, {str(model)!r}, "--preset", "tiny"],
                           json_flag=None)
        job.start()
        while job.poll() and (job.last_event or {{}}).get("event") != "epoch":
            time.sleep(0.05)
        print("CHILD", job.proc.pid, (job.last_event or {{}}).get("event"), flush=True)
        os._exit(0)
    """, tmp=tmp_path)
    pid, event = out.split("CHILD ", 1)[1].split()[:2]
    assert event == "epoch"
    _wait_gone(int(pid))
    import torch
    ckpt = torch.load(model / "checkpoint.pt", map_location="cpu", weights_only=True)
    assert ckpt["format"] == "deep4d-train-checkpoint" and ckpt["epoch"] >= 1
    assert not (model / "model.json").exists()


@pytest.mark.slow
def test_a_job_child_whose_pipe_is_closed_exits_with_its_checkpoint(blender, capture, tmp_path):
    jobs = blender.jobs
    model = tmp_path / "model"
    job = jobs.Job("Train", ["train", str(capture), str(model), "--preset", "tiny"], json_flag=None)
    job.cancel_grace_s = 1e9                        # only the end of stdin may stop it
    job.start()
    while job.poll() and (job.last_event or {}).get("event") != "epoch":
        time.sleep(0.05)
    job._close_stdin()                              # what the child sees when Blender closes
    while job.poll():
        time.sleep(0.05)
    assert job.proc.returncode == 143 and job.result is None
    assert job.cancelled_event["checkpoint"] == str(model / "checkpoint.pt")
    assert (model / "checkpoint.pt").is_file() and not (model / "model.json").exists()


# -- paths with spaces and non-ASCII characters through every operator ---------------------------------------
@pytest.mark.slow
def test_paths_with_spaces_and_non_ascii_characters_through_every_operator(blender, tiny_capture, tiny_model,
                                                                            tmp_path):
    import bpy
    from deep4d_addon.io import objio
    from deep4d_addon.io.capture import Capture
    base = tmp_path / ODD
    base.mkdir()
    scene = bpy.context.scene

    def character_of(path):
        return next(o for o in scene.objects if o.deep4d.is_character
                    and os.path.normpath(bpy.path.abspath(o.deep4d.capture_dir)) == str(path))

    synth = base / "synthétique ✓"
    assert bpy.ops.deep4d.synthesize_capture(directory=str(synth), preset='tiny') == {'FINISHED'}
    assert character_of(synth).deep4d.status == ""

    meshes = base / "maillages ✓"
    meshes.mkdir()
    v = np.random.default_rng(0).random((6, 3)).astype(np.float32)
    for t in range(3):
        objio.write_obj(meshes / f"f{t}.obj", v + 0.01 * t, np.array([[0, 1, 2], [2, 3, 4], [3, 4, 5]]))
    assert bpy.ops.deep4d.import_mesh_folder(directory=str(meshes), sequence_name="walk") == {'FINISHED'}
    obj = character_of(Path(str(meshes) + "_capture"))

    bpy.context.view_layer.objects.active = obj
    from_object = base / "depuis l'objet ✓"
    assert bpy.ops.deep4d.import_scene_sequence(capture_dir=str(from_object), frame_start=1, frame_end=3,
                                                sequence_name="walk") == {'FINISHED'}
    assert Capture.open(from_object).sequences[0].frames == 3

    cap = base / "capture ü"
    shutil.copytree(tiny_capture, cap)
    model = base / "modèle ✓"
    shutil.copytree(tiny_model, model)
    assert bpy.ops.deep4d.import_capture(directory=str(cap)) == {'FINISHED'}
    obj = bpy.context.active_object
    assert bpy.ops.deep4d.load_model(directory=str(model)) == {'FINISHED'}
    assert bpy.ops.deep4d.play_sequence(sequence="wave", frame_start=1) == {'FINISHED'}
    scene.frame_set(6)
    assert obj.deep4d.status == ""

    # train: a real child training in a folder of that name, two epochs of the shape part only
    py = fake_python(base / "python court ✓", f'exec "{sys.executable}" "$@" --epochs 2 --parts shape')
    bpy.context.preferences.addons["deep4d"].preferences.training_python = py
    trained = base / "entraîné ✓"
    assert bpy.ops.deep4d.train(model_dir=str(trained), preset='tiny') == {'FINISHED'}
    assert obj.deep4d.model_dir == str(trained) and (trained / "model.json").is_file()
    scene.frame_set(7)
    assert obj.deep4d.status == ""

    blend = base / "scène ✓.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    assert obj.deep4d.model_dir == "//entraîné ✓" and obj.deep4d.capture_dir == "//capture ü"
    out = run_blender_script(f"""
        import bpy, addon_utils
        addon_utils.enable("deep4d", default_set=True)
        bpy.ops.wm.open_mainfile(filepath={str(blend)!r})
        obj = bpy.data.objects[{obj.name!r}]
        bpy.context.scene.frame_set(9)
        print("STATUS", repr(obj.deep4d.status), obj.deep4d.playback)
    """, tmp=tmp_path)
    assert "STATUS '' MODEL" in out
