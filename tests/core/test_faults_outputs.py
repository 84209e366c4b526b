"""Fault corpus, issue 23 items 4, 5 and 6: one rule for every output of every command and operator
(``fileio.check_output_files``), checked for all outputs before anything is written.

An output may never be an input of the same command, a file inside a capture or model folder the command
reads, an existing path that is not a regular file, or the path of another output.  Before: ``animate M
g.json g.json --overwrite`` replaced the graph it read, ``drive M walk.bvh walk.bvh --overwrite`` the BVH,
``drive ... CAP/walk/joints.npy --overwrite`` the training capture, a FIFO or a device given as OUT became
a regular file, ``export_joint_map`` replaced the character's capture.json, ``graph --image`` replaced a
user's PNG, wrote PNGs into the model folder and left OUT.json behind when the image folder was missing,
``--roots`` equal to OUT (``--meshes`` equal to ``--roots``) exited 0 with one output replacing the other.
Each refusal: exit 2, one ``error:`` line, every input folder and the output folder byte-identical.
"""
from __future__ import annotations

import json
import os
import shutil
import stat

import numpy as np
import pytest

from _support import cli, tree_digest
from deep4d_addon.core import fileio
from deep4d_addon.core.errors import Deep4DError



@pytest.fixture(scope="module")
def setup(tiny_capture, tiny_model, tmp_path_factory):
    """A copy of the tiny capture and model (the model's model.json names the copy), a graph of it, and the
    walk BVH: (root, capture, model, graph, bvh)."""
    root = tmp_path_factory.mktemp("outputs")
    cap, model = root / "cap", root / "model"
    shutil.copytree(tiny_capture, cap)
    shutil.copytree(tiny_model, model)
    mj = model / "model.json"
    mj.write_text(mj.read_text().replace(json.dumps(str(tiny_capture))[1:-1], json.dumps(str(cap))[1:-1]))
    assert json.loads(mj.read_text())["capture"]["path"] == str(cap)
    graph = root / "in" / "g.json"
    graph.parent.mkdir()
    r = cli("graph", model, graph, timeout=300)
    assert r.returncode == 0, r.stderr
    bvh = root / "in" / "walk.bvh"
    shutil.copy(cap / "bvh" / "walk.bvh", bvh)
    return root, cap, model, graph, bvh


def refused(setup, *args) -> str:
    """Run a command expecting exit 2 with one ``error:`` line and nothing under the test folder changed."""
    root = setup[0]
    before = tree_digest(root)
    r = cli(*args, timeout=120)
    assert r.returncode == 2, (r.returncode, r.stdout[-500:], r.stderr)
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert tree_digest(root) == before, "a refused command wrote nothing"
    return lines[0][len("error: "):]


# -- item 4: inputs are never outputs ------------------------------------------------------------------------
def test_animate_refuses_to_write_over_the_graph_it_reads(setup):
    _, _, model, graph, _ = setup
    assert refused(setup, "animate", model, graph, graph, "--frames", "10", "--overwrite") == \
        f"{graph}: is the input {graph} of this command; choose another path for the latent track"
    assert refused(setup, "animate", model, graph, graph.parent / "t.npy", "--roots", graph, "--frames", "10",
                   "--overwrite") == \
        f"{graph}: is the input {graph} of this command; choose another path for the root track"


def test_drive_refuses_to_write_over_the_bvh_it_reads_even_through_a_link(setup):
    root, _, model, _, bvh = setup
    assert refused(setup, "drive", model, bvh, bvh, "--overwrite") == \
        f"{bvh}: is the input {bvh} of this command; choose another path for the latent track"
    link = root / "link.npy"
    os.symlink(bvh, link)
    try:
        assert refused(setup, "drive", model, bvh, link, "--overwrite") == \
            f"{link}: is the input {bvh} of this command; choose another path for the latent track"
    finally:
        link.unlink()


def test_drive_refuses_to_write_into_the_training_capture_or_the_model(setup):
    _, cap, model, _, bvh = setup
    joints = cap / "walk" / "joints.npy"
    assert refused(setup, "drive", model, bvh, joints, "--overwrite") == \
        f"{joints}: latent track may not be written inside {cap}; choose a path outside it"
    assert refused(setup, "drive", model, bvh, cap.parent / "ok.npy", "--meshes", cap / "capture.json",
                   "--overwrite") == \
        f"{cap / 'capture.json'}: mesh track may not be written inside {cap}; choose a path outside it"
    assert refused(setup, "drive", model, bvh, model / "model.json", "--overwrite") == \
        f"{model / 'model.json'}: latent track may not be written inside {model}; choose a path outside it"


def test_drive_refuses_to_write_over_its_joint_map_file(setup):
    root, _, model, _, bvh = setup
    jm = root / "in" / "map.json"
    jm.write_text('{"format": "deep4d-joint-map"}')
    try:
        assert refused(setup, "drive", model, bvh, root / "in" / "t.npy", "--roots", jm, "--map", jm,
                       "--overwrite") == \
            f"{jm}: is the input {jm} of this command; choose another path for the root track"
    finally:
        jm.unlink()


def test_a_fifo_or_a_device_given_as_an_output_is_never_replaced(setup, tmp_path):
    _, _, model, graph, bvh = setup
    fifo = tmp_path / "fifo"            # outside the digested folder: reading a FIFO would block
    os.mkfifo(fifo)
    try:
        msg = f"{fifo}: exists and is not a regular file (a device, FIFO or socket); choose another path for the " \
              "latent track"
        assert refused(setup, "drive", model, bvh, fifo, "--overwrite") == msg
        assert refused(setup, "animate", model, graph, fifo, "--frames", "5", "--overwrite") == msg
        assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    finally:
        fifo.unlink()
    dev = tmp_path / "null"
    try:
        os.mknod(dev, stat.S_IFCHR | 0o666, os.makedev(1, 3))
    except (PermissionError, OSError):
        pytest.skip("no mknod here: the FIFO case stands for devices")
    r = cli("drive", model, bvh, dev, "--overwrite", timeout=120)
    assert r.returncode == 2 and r.stderr.splitlines() == [
        f"error: {dev}: exists and is not a regular file (a device, FIFO or socket); choose another path for the "
        "latent track"], r.stderr
    assert stat.S_ISCHR(os.lstat(dev).st_mode)


def test_the_rule_itself_on_hard_links_and_a_folder(tmp_path):
    a = tmp_path / "a.bvh"
    a.write_text("x")
    hard = tmp_path / "hard.npy"
    os.link(a, hard)
    with pytest.raises(Deep4DError) as e:
        fileio.check_output_files([fileio.Output(hard, "latent track")], input_files=[a], overwrite=True)
    assert str(e.value) == f"{hard}: is the input {a} of this command; choose another path for the latent track"
    with pytest.raises(Deep4DError) as e:
        fileio.check_output_files([fileio.Output(tmp_path, "latent track")])
    assert str(e.value) == f"{tmp_path}: is a folder; give a file name for the latent track"


# -- item 5: graph --image -----------------------------------------------------------------------------------
def test_graph_image_never_replaces_a_users_png_and_writes_nothing(setup):
    root, _, model, _, _ = setup
    mine = root / "in" / "pic_graph.png"
    mine.write_bytes(b"my picture")
    out = root / "in" / "new.json"
    try:
        assert refused(setup, "graph", model, out, "--image", root / "in" / "pic") == \
            f"{mine}: exists and is not a graph picture written by Deep4D; give another name or --overwrite"
        assert not out.exists() and mine.read_bytes() == b"my picture"
    finally:
        mine.unlink()


def test_graph_image_refuses_the_model_folder_and_a_missing_folder_before_building(setup):
    root, _, model, _, _ = setup
    out = root / "in" / "new.json"
    assert refused(setup, "graph", model, out, "--image", model / "pic") == \
        f"{model / 'pic_graph.png'}: graph picture may not be written inside {model}; choose a path outside it"
    assert refused(setup, "graph", model, out, "--image", root / "nowhere" / "pic") == \
        f"{root / 'nowhere'}: folder not found (for the graph picture)"
    assert not out.exists()


# -- item 6: outputs that collide -----------------------------------------------------------------------------
def test_roots_equal_to_out_and_meshes_equal_to_roots_are_refused(setup):
    root, _, model, graph, bvh = setup
    t = root / "in" / "t.npy"
    np.save(t, np.arange(3.0))
    try:
        assert refused(setup, "animate", model, graph, t, "--roots", t, "--frames", "5", "--overwrite") == \
            f"{t}: is also the latent track; give each output its own path"
        assert refused(setup, "drive", model, bvh, t, "--roots", t, "--overwrite") == \
            f"{t}: is also the latent track; give each output its own path"
        r = root / "in" / "r.npy"
        assert refused(setup, "drive", model, bvh, t, "--roots", r, "--meshes", r, "--overwrite") == \
            f"{r}: is also the root track; give each output its own path"
    finally:
        t.unlink()


def test_distinct_outputs_are_still_written(setup):
    root, _, model, graph, bvh = setup
    out = root / "written"
    out.mkdir(exist_ok=True)
    r = cli("drive", model, bvh, out / "t.npy", "--roots", out / "r.npy", "--meshes", out / "m.npy", timeout=300)
    assert r.returncode == 0, r.stderr
    assert all((out / n).is_file() for n in ("t.npy", "r.npy", "m.npy"))
    shutil.rmtree(out)


# -- item 4 in Blender: export_joint_map -----------------------------------------------------------------------
def test_export_joint_map_never_writes_into_the_characters_capture_or_model(blender, tiny_capture, tiny_model,
                                                                           tmp_path):
    import bpy
    cap, model = tmp_path / "cap", tmp_path / "model"
    shutil.copytree(tiny_capture, cap)
    shutil.copytree(tiny_model, model)
    bpy.ops.deep4d.import_capture(directory=str(cap))
    obj = bpy.context.active_object
    obj.deep4d.model_dir = str(model)              # what Load Model stores (the copy is never opened here)
    item = obj.deep4d.joint_map.add()
    item.target, item.source = "Hips", "Hips"
    before = tree_digest(tmp_path)
    for target, folder in ((cap / "capture.json", cap), (model / "model.json", model)):
        with pytest.raises(RuntimeError) as e:
            bpy.ops.deep4d.export_joint_map(filepath=str(target), overwrite=True)
        assert str(e.value).strip().endswith(
            f"{target}: joint map preset may not be written inside {folder}; choose a path outside it"), str(e.value)
    assert tree_digest(tmp_path) == before
