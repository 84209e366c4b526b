"""The mocap drive one frame at a time (``drive.LiveDrive``, what Blender's live drive runs each frame) and
keeping a driven latent near the captured ones (``drive.LearntSpace``, ``drive.pull``)."""
from __future__ import annotations

import numpy as np
import pytest

from deep4d_addon import drive
from deep4d_addon.bvh import load_bvh
from deep4d_addon.capture import Capture
from deep4d_addon.errors import Deep4DError
from deep4d_addon.modelfile import ModelFolder

pytest.importorskip("onnxruntime")


@pytest.fixture(scope="module")
def wave(tiny_capture):
    skel, motion, _ = load_bvh(tiny_capture / "bvh" / "wave.bvh")
    return skel, motion


def test_frame_by_frame_gives_the_bakes_codes(tiny_model, wave):
    """Played forward from the first frame, each frame's code is the one the whole-clip drive gives (frame 0
    aside: the clip looks ahead for its first frame's velocity, a live frame cannot)."""
    skel, motion = wave
    model = ModelFolder.open(tiny_model)
    assert abs(motion.fps - model.manifest["capture"]["fps"]) < 1e-6
    whole = drive.drive_motion(model, skel, motion)
    live = drive.LiveDrive(model, skel, motion.fps, learnt_space=False)
    got = []
    for f in range(motion.num_frames):
        live.pose(f + 10, motion.local_rotations[f], motion.root_positions[f])
        got.append(live.code(f + 10))
    assert [g["history"] for g in got[:3]] == [0, 1, 2]
    codes = np.array([g["code"] for g in got])
    assert np.abs(codes[1:] - whole["codes"][1:]).max() < 1e-4
    assert np.abs(np.array([g["root_position"] for g in got]) - whole["root_position"]).max() < 1e-5
    dist = np.array([g["distance"] for g in got])
    assert np.abs(dist[1:] - whole["distance"][1:]).max() < 5e-4   # float32 Gram form: sqrt of ~0 is noisy


def test_a_jump_in_the_timeline_starts_again_without_inventing_motion(tiny_model, wave):
    skel, motion = wave
    live = drive.LiveDrive(tiny_model, skel, motion.fps, learnt_space=False)
    live.pose(30, motion.local_rotations[30], motion.root_positions[30])
    assert live.code(30)["history"] == 0
    live.pose(29, motion.local_rotations[29], motion.root_positions[29])
    assert live.code(30)["history"] == 1
    live.forget()
    with pytest.raises(Deep4DError, match="no pose given for frame 30"):
        live.code(30)


def test_in_place_keeps_the_root_at_the_first_frames_spot(tiny_model, wave):
    skel, motion = wave
    origin = (motion.root_positions[0], motion.local_rotations[0])
    live = drive.LiveDrive(tiny_model, skel, motion.fps, in_place_origin=origin, learnt_space=False)
    whole = drive.drive_motion(tiny_model, skel, motion, in_place=True)
    for f in (0, 17, motion.num_frames - 1):
        live.pose(f, motion.local_rotations[f], motion.root_positions[f])
        assert np.abs(live.code(f)["root_position"] - whole["root_position"][f]).max() < 1e-5


def test_a_bad_pose_is_refused_naming_the_frame(tiny_model, wave):
    skel, motion = wave
    live = drive.LiveDrive(tiny_model, skel, motion.fps, learnt_space=False)
    bad = motion.local_rotations[3].copy()
    bad[2, 0] = np.nan
    with pytest.raises(Deep4DError, match="frame 3 holds NaN"):
        live.pose(3, bad, motion.root_positions[3])
    with pytest.raises(Deep4DError, match="expected"):
        live.pose(3, bad[:4], motion.root_positions[3])


def test_a_captured_pose_is_its_own_learnt_space_target(tiny_capture, tiny_model):
    model = ModelFolder.open(tiny_model)
    cap = Capture.open(tiny_capture)
    space = drive.LearntSpace(model, cap)
    name = model.sequence_names[0]
    joints, rot = np.asarray(cap.joints(name)), cap.rotations(name)
    t = space.targets(joints[::7], None if rot is None else np.asarray(rot)[::7])
    mu = np.asarray(model.mu(name))[::7]
    assert np.abs(t - mu).max() < 0.02 * np.abs(mu).max()


def test_pull_moves_only_the_latent_by_the_strength(tiny_model, wave):
    skel, motion = wave
    res = drive.drive_motion(tiny_model, skel, motion, learnt_space=0.0)
    codes, near = res["codes"], res["nearest"]
    L = near.shape[1]
    assert np.array_equal(drive.pull(codes, near, 0.0), codes)
    full = drive.pull(codes, near, 1.0)
    assert np.allclose(full[:, :L], near, atol=1e-6) and np.array_equal(full[:, L:], codes[:, L:])
    half = drive.pull(codes, near, 0.5)
    assert np.allclose(half[:, :L], 0.5 * (codes[:, :L] + near), atol=1e-5)
    assert np.abs(near - codes[:, :L]).max() > 1e-3       # the wave is not a captured motion: it moves
    pulled = drive.drive_motion(tiny_model, skel, motion, learnt_space=1.0)
    assert np.allclose(pulled["codes"], full, atol=1e-6)
    with pytest.raises(Deep4DError, match="outside 0..1"):
        drive.pull(codes, near, 1.5)


def test_the_cli_pulls_by_the_strength_and_reports_the_map(tiny_capture, tiny_model, tmp_path):
    import json
    from _support import cli
    bvh = tiny_capture / "bvh" / "wave.bvh"
    r0 = cli("drive", tiny_model, bvh, tmp_path / "free.npy")
    r1 = cli("drive", tiny_model, bvh, tmp_path / "pulled.npy", "--learnt-space", "1")
    assert r0.returncode == 0 and r1.returncode == 0, r1.stderr
    out = json.loads(r1.stdout)
    assert out["learnt_space"] == 1.0 and out["joint_map"]["LeftHand"] == "LeftHand"
    assert out["unmapped"]["required"] == [] and isinstance(out["unmapped"]["optional"], dict)
    free, pulled = np.load(tmp_path / "free.npy"), np.load(tmp_path / "pulled.npy")
    L = ModelFolder.open(tiny_model).latent_dim
    assert np.abs(free[:, :L] - pulled[:, :L]).max() > 1e-3 and np.array_equal(free[:, L:], pulled[:, L:])
    r = cli("drive", tiny_model, bvh, tmp_path / "bad.npy", "--learnt-space", "1.5")
    assert r.returncode == 2 and "must be from 0 to 1" in r.stderr and not (tmp_path / "bad.npy").exists()
