"""Driving a trained character with BVH mocap, the engine's part (``python -m deep4d_addon drive``): BVH files
the project writes itself (the tiny capture's own motions) and real ones of two conventions."""
from __future__ import annotations

import json

import numpy as np
import pytest

from _support import cli
from deep4d_addon.model import modelfile as mf
from deep4d_addon.io.capture import Capture



def _drive(model, bvh, tmp_path, *extra):
    out = tmp_path / f"{bvh.stem}.npy"
    r = cli("drive", model, bvh, out, "--roots", tmp_path / f"{bvh.stem}_roots.npy", "--meshes",
            tmp_path / f"{bvh.stem}_meshes.npy", *extra)
    assert r.returncode == 0, r.stderr
    return (json.loads(r.stdout), np.load(out), np.load(tmp_path / f"{bvh.stem}_roots.npy"),
            np.load(tmp_path / f"{bvh.stem}_meshes.npy"))


def test_its_own_walk_as_mocap_gives_back_the_captured_walk(tiny_capture, tiny_model, tmp_path):
    """The synthetic capture's walk, written as BVH by the generator, drives the model: the root follows the
    captured root and the mesh the captured meshes (within the model's error plus what a position-based
    retarget loses: a bone's twist)."""
    res, codes, roots, meshes = _drive(tiny_model, tiny_capture / "bvh" / "walk.bvh", tmp_path)
    cap = Capture.open(tiny_capture)
    joints = np.asarray(cap.joints("walk"))
    verts = np.asarray(cap.vertices("walk"))
    assert codes.shape == (len(verts), res["code_dim"]) and res["frames"] == len(verts) and res["fps"] == cap.fps
    assert np.abs(roots[:, :3] - joints[:, 0]).max() < 1e-3
    rmse = np.sqrt(((meshes - verts) ** 2).sum(-1).mean())
    assert rmse < 0.025, rmse
    assert res["distance_m"]["max"] < 0.1
    # Each frame's surface stretch, measured on the meshes it decodes (as eval's): its own captured walk
    # stretches about as the captured frames do.
    from deep4d_addon.geometry import surface
    from deep4d_addon.mocap.drive import stretch_reference
    st = res["stretch"]
    assert len(st["per_frame"]) == res["frames"] and st["max"] == pytest.approx(max(st["per_frame"]), abs=1e-4)
    edges, ref = stretch_reference(mf.ModelFolder.open(tiny_model), cap)
    assert st["per_frame"] == pytest.approx(surface.frame_stretch(meshes, edges, ref), abs=2e-3)
    assert st["median"] < 2 * st["captured"]["median"] + 0.05


def test_a_raised_arm_in_the_mocap_raises_the_characters_hand(tiny_capture, tiny_model, tmp_path):
    from deep4d_addon.evaluation.matching import capture_parts
    ranges, _, _ = capture_parts(Capture.open(tiny_capture))
    hands = np.concatenate([np.arange(*r) for k, r in ranges.items() if "hand" in k.lower()])
    assert len(hands)
    _, _, _, walk = _drive(tiny_model, tiny_capture / "bvh" / "walk.bvh", tmp_path)
    _, _, _, wave = _drive(tiny_model, tiny_capture / "bvh" / "wave.bvh", tmp_path)
    lift = lambda m: float((m[:, hands, 2].max(axis=1) - m[:, :, 2].min(axis=1)).max())     # noqa: E731
    assert lift(wave) > lift(walk) + 0.2


@pytest.mark.parametrize("convention, name", [("cmu_mb_fairmotion", "01_01.bvh"),
                                              ("mixamo_ganimator", "Walk-In-Circle.bvh")])
def test_real_mocap_of_two_conventions_drives_it(shared_data, tiny_capture, tiny_model, tmp_path, convention,
                                                 name):
    res, codes, roots, meshes = _drive(tiny_model, shared_data / "bvh" / convention / name, tmp_path)
    assert res["frames"] > 10 and np.isfinite(codes).all() and np.isfinite(meshes).all()
    assert res["distance_m"]["max"] > 0                    # not a captured pose: it says how far it is
    height = lambda m: np.median(m[:, :, 2].max(axis=1) - m[:, :, 2].min(axis=1))      # noqa: E731
    captured = height(np.asarray(Capture.open(tiny_capture).vertices("walk")))
    assert abs(height(meshes) - captured) < 0.15 * captured    # the character's own size, whatever the mocap's
    travelled = np.linalg.norm(np.diff(roots[:, :2], axis=0), axis=1).sum()
    assert travelled > 0.5                                      # both clips walk (one in a circle): the root travels


def test_in_place_keeps_the_root_on_its_spot(tiny_capture, tiny_model, tmp_path):
    _, _, roots, _ = _drive(tiny_model, tiny_capture / "bvh" / "walk.bvh", tmp_path, "--in-place")
    assert np.abs(roots[:, :2] - roots[0, :2]).max() < 1e-6


def test_bad_mocap_is_refused_naming_the_file(tiny_model, tmp_path):
    bad = tmp_path / "broken.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0\n")
    r = cli("drive", tiny_model, bad, tmp_path / "out.npy")
    assert r.returncode == 2 and "error: broken.bvh line 4: OFFSET needs 3 numbers" in r.stderr
    assert not (tmp_path / "out.npy").exists()
    r = cli("drive", tiny_model, tmp_path / "missing.bvh", tmp_path / "out.npy")
    assert r.returncode == 2 and "missing.bvh: mocap file not found" in r.stderr
    r = cli("drive", tiny_model, bad, tmp_path / "out.npy", "--map", "klingon")
    assert r.returncode == 2
