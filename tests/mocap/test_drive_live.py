"""The mocap drive one frame at a time (``drive.LiveDrive``, what Blender's live drive runs each frame) and
keeping a driven latent near the captured ones (``drive.LearntSpace``, ``drive.pull``)."""
from __future__ import annotations

import numpy as np
import pytest

from deep4d_addon.mocap import drive
from deep4d_addon.io.bvh import load_bvh
from deep4d_addon.io.capture import Capture
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.model.modelfile import ModelFolder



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


def _upsampled(motion, factor):
    """The motion at ``factor`` times its rate: the original frames at every ``factor``-th frame, slerped between."""
    from deep4d_addon.rig import quat
    T = (motion.num_frames - 1) * factor + 1
    t = np.arange(T) / factor
    f0 = np.minimum(np.floor(t).astype(int), motion.num_frames - 2)
    w = t - f0
    root = (1 - w)[:, None] * motion.root_positions[f0] + w[:, None] * motion.root_positions[f0 + 1]
    local = quat.slerp(motion.local_rotations[f0], motion.local_rotations[f0 + 1],
                       np.broadcast_to(w[:, None], (T, motion.local_rotations.shape[1])))
    return root, local


def test_a_rate_blender_rounds_is_taken_as_the_multiple_it_is(tiny_model, wave):
    """Blender's BVH importer gives a 60 fps clip fps 60 / fps_base 1.00002: the live window still steps two
    scene frames per capture frame (no interpolation), so each even frame has the 30 fps drive's code."""
    skel, motion = wave
    root, local = _upsampled(motion, 2)
    at30 = drive.LiveDrive(tiny_model, skel, motion.fps, learnt_space=False)
    at60 = drive.LiveDrive(tiny_model, skel, 2 * motion.fps / 1.00002, learnt_space=False)
    assert at60.step == 2.0
    for f in range(len(root)):
        at60.pose(f, local[f], root[f])
        c60 = at60.code(f)
        if f % 2 == 0:
            at30.pose(f // 2, motion.local_rotations[f // 2], motion.root_positions[f // 2])
            assert np.abs(c60["code"] - at30.code(f // 2)["code"]).max() < 1e-4, f
    assert not at60._between                               # nothing was interpolated
    assert drive.LiveDrive(tiny_model, skel, 29.97, learnt_space=False).step == pytest.approx(29.97 / 30)


def test_interpolated_windows_are_solved_once_and_dropped_with_their_frames(tiny_model, wave):
    """A 24 fps scene on a 30 fps capture: the window falls between scene frames.  Each interpolated pose is
    kept for later frames' windows; the codes are the ones solved afresh, and giving a frame's pose again
    (or forgetting) drops what was interpolated from the old one."""
    skel, motion = wave
    times = np.arange(0, (motion.num_frames - 1) / motion.fps, 1 / 24)
    root, local = _upsampled(motion, 4)                    # at 120 fps: frame k at time k / 120
    pick = np.round(times * 120).astype(int)
    live = drive.LiveDrive(tiny_model, skel, 24.0, learnt_space=False)
    assert live.step == pytest.approx(0.8)
    codes = []
    for f, k in enumerate(pick):
        live.pose(f, local[k], root[k])
        codes.append(live.code(f)["code"])
    assert live._between
    for f in (5, 17, len(pick) - 1):
        live._between.clear()
        np.testing.assert_array_equal(live.code(f)["code"], codes[f])
    f = 20
    live.code(f + 1)
    live.pose(f, local[pick[f]][::-1].copy(), root[pick[f]] + 0.3)             # another pose at frame 20
    assert f not in live._between and f - 1 not in live._between
    changed = live.code(f + 1)["code"]
    live._between.clear()
    np.testing.assert_array_equal(live.code(f + 1)["code"], changed)
    assert np.abs(changed - codes[f + 1]).max() > 1e-3
    live.forget()
    assert not live._between


def test_interpolated_windows_decode_within_a_millimetre_of_solving_them_again(tiny_model, wave):
    """Between two scene frames the window's joints are lerped and world rotations nlerped from the two
    frames' solved poses, instead of slerping the local rotations and solving forward kinematics again: the
    decoded meshes stay within 1 mm (RMS per frame) of that exact window's, on a fast wave at 24 fps."""
    from deep4d_addon.rig import quat
    from deep4d_addon.model.decoding import ShapeDecoder
    skel, motion = wave
    root, local = _upsampled(motion, 4)
    pick = np.round(np.arange(0, (motion.num_frames - 1) / motion.fps, 1 / 24) * 120).astype(int)

    def codes(exact):
        live = drive.LiveDrive(tiny_model, skel, 24.0, learnt_space=False)
        if exact:
            def solved(t, self=live):
                f0 = int(np.floor(t + 1e-9))
                a, b, w = self._poses.get(f0), self._poses.get(f0 + 1), t - f0
                if a is None or (w > 1e-9 and b is None):
                    return None
                if w < 1e-9:
                    return a
                r = (1 - w) * a[0] + w * b[0]
                q = quat.slerp(a[1], b[1], np.full(a[1].shape[:-1], w))
                joints, rotations = self._fk(r, q)
                return r, q, np.array(joints), np.array(rotations)
            live._at = solved
        out = []
        for f, k in enumerate(pick):
            live.pose(f, local[k], root[k])
            out.append(live.code(f)["code"])
        return np.array(out)

    fast, exact = codes(False), codes(True)
    assert np.abs(fast - exact).max() > 0                   # the windows do differ
    dec = ShapeDecoder(tiny_model)
    rms = [np.sqrt(np.mean(np.sum((dec.decode(a).copy() - dec.decode(b)) ** 2, axis=-1)))
           for a, b in zip(fast, exact)]
    assert max(rms) < 1e-3, max(rms)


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


def test_the_grouped_learnt_space_search_finds_what_measuring_every_captured_pose_finds(tiny_capture, tiny_model):
    """LearntSpace.nearest (groups pruned by the triangle inequality, one pose at a time) against
    nearest_all (every captured pose measured): the same frames, the same targets, for captured poses, poses
    near them, poses far from all of them and a jump between the two."""
    model = ModelFolder.open(tiny_model)
    cap = Capture.open(tiny_capture)
    space = drive.LearntSpace(model, cap)
    assert 1 < len(space.centres) < len(space.poses), "the tiny capture makes several groups"
    rng = np.random.default_rng(3)
    measured = []
    for name in model.sequence_names:
        joints, rot = np.asarray(cap.joints(name)), cap.rotations(name)
        rot = None if rot is None else np.asarray(rot)
        for scale in (0.0, 0.01, 0.1, 1.0):
            moved = joints + rng.normal(0.0, scale, joints.shape)
            order = np.r_[np.arange(len(moved)), rng.permutation(len(moved))]   # in order, then jumps
            for f in order:
                one = (moved[f:f + 1], None if rot is None else rot[f:f + 1])
                np.testing.assert_array_equal(space.targets(*one), space.targets(*one, pruned=False))
                measured.append(f)
    from deep4d_addon.model.poseinput import to_root_frame
    q = to_root_frame(joints, *space.pose_input.roots(joints, rot)).reshape(len(joints), -1)
    for i in range(len(q)):
        assert set(space.nearest(q[i])) == set(space.nearest_all(q[i:i + 1])[0])
    assert len(measured) > 100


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
