"""Fitting a skeleton and skinning to a mesh-only capture (issue 25): the solve recovers an exact LBS rig, the
humanoid template and the round trip on the tiny synthetic capture, the ``rig`` command's capture and each
of its refusals."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from _support import cli, cli_until_sigterm, tree_digest
from deep4d_addon.rig import quat, skeleton_fit, skeleton_template
from deep4d_addon.io.bvh_write import write_bvh
from deep4d_addon.io.capture import Capture
from deep4d_addon.io.capture_writer import CaptureWriter
from deep4d_addon.rig.jointmap import CANONICAL_JOINTS, CANONICAL_PARENTS
from deep4d_addon.rig.skeleton import Motion, Skeleton, forward_kinematics
from deep4d_addon.io.fitted_skeleton import SKINNING_FILE, read_skinning
from deep4d_addon.synth import rig as synth_rig

def tube_rig(names, parents, C, ends, frames=60, seed=0, rings=4, around=6, radius=0.04, amplitude=35.0):
    """A capture made by exact LBS: a tube of vertices around every bone (from each joint to its first
    child, or to its end ``ends[j]`` (J, 3 offsets) for a leaf), each vertex on its bone and, near the joint
    it starts at, blended with the parent bone (convex, two bones); every joint turning about all three axes
    (up to ``amplitude`` degrees), the root travelling.  Returns (frames (T, V, 3), true weights (V, J), joints
    (T, J, 3), rotations (T, J, 4), skeleton, motion)."""
    rng = np.random.default_rng(seed)
    J = len(names)
    child = {}
    for j, p in enumerate(parents):
        if p >= 0:
            child.setdefault(p, j)
    verts, W = [], []
    for j in range(J):
        a = C[j]
        b = C[child[j]] if j in child else a + ends[j]
        ax = (b - a) / np.linalg.norm(b - a)
        e1 = np.cross(ax, [0.3, 0.5, 0.8])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(ax, e1)
        for s in np.linspace(0.05, 0.95, rings):
            for k in range(around):
                ang = 2 * np.pi * (k + 0.5 * s) / around
                verts.append(a + s * (b - a) + radius * (np.cos(ang) * e1 + np.sin(ang) * e2))
                w = np.zeros(J)
                if parents[j] >= 0 and s < 0.3:
                    w[j] = 0.5 + 0.5 * s / 0.3
                    w[parents[j]] = 1.0 - w[j]
                else:
                    w[j] = 1.0
                W.append(w)
    U, W = np.array(verts), np.array(W)
    skel = Skeleton(list(names), list(parents),
                    np.array([C[j] if p < 0 else C[j] - C[p] for j, p in enumerate(parents)]),
                    {j: ends[j] for j in range(J) if j not in child})
    t = np.arange(frames) / 30.0
    amp = np.radians(rng.uniform(0.4 * amplitude, amplitude, (J, 3)))
    om, ph = rng.uniform(2, 6, (J, 3)), rng.uniform(0, 2 * np.pi, (J, 3))
    ang = amp[None] * (np.sin(om[None] * t[:, None, None] + ph[None]) - np.sin(ph[None]))     # 0 at frame 0
    motion = Motion(C[0] + np.stack([0.5 * t, 0.2 * np.sin(t), 0.02 * np.sin(3 * t)], 1),
                    quat.from_euler(ang, "XYZ"), 30.0)
    pos, rot = forward_kinematics(skel, motion)
    R = quat.to_matrix(rot)
    X = np.einsum("vj,tjab,vjb->tva", W, R, U[:, None, :] - C[None]) + np.einsum("vj,tja->tva", W, pos)
    return X, W, pos, rot, skel, motion


def stick_rig(frames=60, seed=0):
    """:func:`tube_rig` on the canonical skeleton (the synthetic body's T-pose joints; each joint's first
    child is the one its bone points at); also returns the rest joints."""
    names, parents = list(CANONICAL_JOINTS), list(CANONICAL_PARENTS)
    C, ends = synth_rig.rest_positions(), synth_rig.end_offsets()
    X, W, pos, rot, skel, motion = tube_rig(names, parents, C, ends, frames, seed)
    return X, W, pos, rot, skel, motion, C


def _dense(rig, J):
    W = np.zeros((len(rig.rest), J))
    np.add.at(W, (np.arange(len(rig.rest))[:, None], rig.support), rig.weights)
    return W


def test_exact_lbs_rig_is_recovered():
    X, W, pos, rot, skel, _motion, C = stick_rig()
    rng = np.random.default_rng(1)
    guess = C + rng.normal(0.0, 0.02, C.shape)          # a template 2 cm off (3.5 cm apart) on every joint
    guess[0] = C[0]                                      # but the root, which no motion can place
    fit = skeleton_fit.fit_skeleton(X, skeleton_fit.Template(skel.names, skel.parents, guess), 0)
    err = np.linalg.norm(fit.joints - pos, axis=-1).mean(axis=0)
    assert np.linalg.norm(guess - C, axis=1).max() > 0.02
    assert err.max() < 0.005, dict(zip(skel.names, np.round(err * 1000, 2)))
    assert np.abs(_dense(fit.rig, len(C)) - W).max() < 0.05
    # Bone lengths are constant and the rotations are unit quaternions, identity on the rest frame.
    lengths = np.linalg.norm(fit.joints[:, 1:] - fit.joints[:, np.array(skel.parents[1:])], axis=-1)
    assert np.ptp(lengths, axis=0).max() < 1e-9
    assert np.allclose(np.linalg.norm(fit.rotations, axis=-1), 1.0)
    assert fit.report["held_out_rmse"] < 0.002


def test_pivots_move_a_placed_template_to_the_joints_the_motion_turns_about(monkeypatch):
    """A template not refined by the LBS centres (the humanoid's kind), placed 2 cm off every joint and naming
    every joint as a pivot: the pivot refinement (each joint where its two bones' free rigid motions agree)
    brings the joints to their true centres and the bones to their true lengths; without it they stay placed."""
    X, W, pos, rot, skel, _motion, C = stick_rig(frames=90)
    rng = np.random.default_rng(2)
    guess = C + rng.normal(0.0, 0.02, C.shape)
    guess[0] = C[0]

    def fit(rounds):
        monkeypatch.setattr(skeleton_fit, "PIVOT_ROUNDS", rounds)
        tpl = skeleton_fit.Template(skel.names, skel.parents, guess, kind="humanoid", refine=False,
                                    pivots=tuple(range(1, len(C))))
        return skeleton_fit.fit_skeleton(X, tpl, 0)

    par = np.array(skel.parents[1:])
    true_len = np.linalg.norm(C[1:] - C[par], axis=1)
    for rounds in (0, 6):
        f = fit(rounds)
        err = np.linalg.norm(f.joints - pos, axis=-1).mean(axis=0)[1:]
        length = np.linalg.norm(f.rest_joints[1:] - f.rest_joints[par], axis=1)
        if rounds == 0:
            before_err, before_len = err, np.abs(length - true_len)
        else:
            after_err, after_len = err, np.abs(length - true_len)
    assert before_err.mean() > 0.02
    assert after_err.mean() < 0.3 * before_err.mean(), (before_err.mean(), after_err.mean())
    assert after_len.mean() < 0.3 * before_len.mean(), (before_len.mean(), after_len.mean())


def test_held_out_blocks_are_per_sequence():
    seq = np.repeat([0, 1], [40, 100])
    held = skeleton_fit.held_out_frames(seq)
    assert 0.1 < held[:40].mean() < 0.3 and 0.1 < held[40:].mean() < 0.3
    assert not held[0] and not held[40]


# -- the command ----------------------------------------------------------------------------------------

def _mesh_only(path, X, faces=None, names=("walk",), fps=30.0):
    """A landmark (mesh-only) capture of frames X, split into ``names`` sequences."""
    V = X.shape[1]
    if faces is None:
        faces = np.array([[i, (i + 1) % V, (i + 2) % V] for i in range(0, V - 2, 3)], dtype=np.int32)
    lm = [0, V // 3, 2 * V // 3]
    parts = np.array_split(np.arange(len(X)), len(names))
    with CaptureWriter(path, fps=fps, joints=[f"landmark_{i:04d}" for i in lm], parents=[-1] * 3, faces=faces,
                       uv=np.zeros((len(faces), 3, 2), np.float32), texture_size=(0, 0),
                       extra={"landmarks": lm, "appearance": False}) as w:
        for name, idx in zip(names, parts):
            s = w.add_sequence(name, len(idx))
            for k, t in enumerate(idx):
                s.write_frame(k, vertices=X[t], joints=X[t][lm])
    return Path(path)


def _error_line(r):
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    return lines[0]


@pytest.fixture(scope="module")
def stick(tmp_path_factory):
    X, W, pos, rot, skel, motion, C = stick_rig()
    root = tmp_path_factory.mktemp("stick")
    cap = _mesh_only(root / "mesh_only", X.astype(np.float32), names=("a", "b"))
    bvh = root / "template.bvh"
    write_bvh(bvh, skel, Motion(motion.root_positions[:1], motion.local_rotations[:1], 30.0))
    return {"capture": cap, "bvh": bvh, "skel": skel, "motion": motion, "pos": pos, "root": root}


def _snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def test_rig_with_a_bvh_template_writes_a_skeleton_capture(stick, tmp_path):
    before = _snapshot(stick["capture"])
    out = tmp_path / "rigged"
    r = cli("rig", stick["capture"], out, "--template", stick["bvh"], "--json-progress")
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines() if x.strip()]
    assert any(e.get("event") == "progress" for e in lines)
    result = lines[-1]
    assert result["event"] == "result" and result["template"] == "bvh:template.bvh"
    assert _snapshot(stick["capture"]) == before                  # the input is never modified
    cap = Capture.open(out)
    assert cap.has_skeleton and "landmarks" not in cap.meta
    assert cap.joint_names == list(CANONICAL_JOINTS) and cap.parents == list(CANONICAL_PARENTS)
    joints = np.concatenate([np.asarray(cap.joints(s)) for s in cap.sequence_names])
    assert np.linalg.norm(joints - stick["pos"], axis=-1).mean(axis=0).max() < 0.005
    assert all(cap.rotations(s) is not None for s in cap.sequence_names)
    assert np.array_equal(np.asarray(cap.vertices("b")), np.asarray(Capture.open(stick["capture"]).vertices("b")))
    sk = read_skinning(out)
    assert sk["weights"].shape == sk["joints"].shape and np.allclose(sk["weights"].sum(axis=1), 1.0, atol=1e-5)
    assert (sk["weights"] >= 0).all() and sk["rest_sequence"] == "a" and sk["rest_frame"] == 0
    assert cap.meta["skeleton_fit"]["skinning"] == SKINNING_FILE
    summary = json.loads(cli("inspect", out).stdout)
    assert summary["pose_input"]["kind"] == "skeleton"


def _json_template(stick, path, shift=(0.0, 0.0, 0.0), **change):
    d = {"format": "deep4d-skeleton-template", "version": 1, "names": list(stick["skel"].names),
         "parents": list(stick["skel"].parents), "joints": (stick["pos"][0] + np.array(shift)).tolist()}
    d.update(change)
    path.write_text(json.dumps(d))
    return path


def test_rig_with_a_json_template_in_the_captures_space_keeps_its_names(stick, tmp_path):
    tpl = _json_template(stick, tmp_path / "template.json")
    out = tmp_path / "rigged"
    r = cli("rig", stick["capture"], out, "--template", tpl, "--rest-frame", "a:0")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["template"] == "json:template.json"
    cap = Capture.open(out)
    assert cap.joint_names == list(stick["skel"].names) and cap.parents == list(stick["skel"].parents)
    joints = np.concatenate([np.asarray(cap.joints(s)) for s in cap.sequence_names])
    assert np.linalg.norm(joints - stick["pos"], axis=-1).mean(axis=0).max() < 0.005


@pytest.mark.parametrize("change, words", [
    ({"names": ["a", "a"]}, "field 'names' names a joint twice"),
    ({"parents": "x"}, "field 'parents' must give each joint's parent index"),
    ({"joints": [[0.0, 0.0]]}, "field 'joints' must be"),
    ({"joints": None}, "field 'joints' hold object values; expected real numbers"),
    ({"format": "x"}, "not a Deep4D skeleton template"),
])
def test_a_bad_json_template_is_one_line_naming_the_field(stick, tmp_path, change, words):
    if change.get("names") == ["a", "a"]:
        change = {**change, "parents": [-1, 0], "joints": [[0.0, 0.0, 1.0], [0.0, 0.0, 0.5]]}
    tpl = _json_template(stick, tmp_path / "bad.json", **change)
    line = _error_line(cli("rig", stick["capture"], tmp_path / "out", "--template", tpl))
    assert words in line and "bad.json" in line, line
    assert not (tmp_path / "out").exists()


def test_a_json_template_off_the_body_is_refused(stick, tmp_path):
    tpl = _json_template(stick, tmp_path / "off.json", shift=(1.5, 0.0, 0.0))
    line = _error_line(cli("rig", stick["capture"], tmp_path / "out", "--template", tpl))
    assert "off the body" in line
    assert not (tmp_path / "out").exists()


def test_cancel_during_the_fit_leaves_nothing(stick, tmp_path):
    before = tree_digest(stick["capture"])
    out = tmp_path / "rigged"
    rc, seen, err = cli_until_sigterm(["rig", stick["capture"], out, "--template", stick["bvh"], "--json-progress"],
                                      lambda evs: any(str(e.get("stage", "")).startswith("fit skeleton")
                                                      for e in evs))
    assert rc == 143 and "cancelled" in err
    assert seen[-1]["event"] == "cancelled"
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    assert tree_digest(stick["capture"]) == before


def test_refuses_a_capture_too_short(stick, tmp_path):
    X = np.asarray(Capture.open(stick["capture"]).vertices("a"))[:skeleton_fit.MIN_FRAMES - 1]
    short = _mesh_only(tmp_path / "short", X)
    line = _error_line(cli("rig", short, tmp_path / "out", "--template", stick["bvh"]))
    assert "needs at least" in line and "frames" in line
    assert not (tmp_path / "out").exists()


def test_refuses_a_template_off_the_body(stick, tmp_path):
    m = stick["motion"]
    moved = Motion(m.root_positions[:1] + np.array([1.5, 0.0, 0.0]), m.local_rotations[:1], 30.0)
    bvh = tmp_path / "off.bvh"
    write_bvh(bvh, stick["skel"], moved)
    line = _error_line(cli("rig", stick["capture"], tmp_path / "out", "--template", bvh))
    assert "off the body" in line and "from the mesh" in line
    assert not (tmp_path / "out").exists()


def _box_animal(frames=20):
    """A four-legged box (a horse-like shape: longer than tall, four legs), walking stiffly."""
    rng = np.random.default_rng(0)
    body = rng.uniform([-0.8, -0.2, 0.7], [0.8, 0.2, 1.1], (400, 3))
    legs = [rng.uniform([x - 0.06, y - 0.06, 0.0], [x + 0.06, y + 0.06, 0.7], (80, 3))
            for x in (-0.6, 0.6) for y in (-0.15, 0.15)]
    V = np.concatenate([body] + legs)
    t = np.arange(frames)[:, None, None]
    return V[None] + np.array([0.02, 0.0, 0.0]) * t


def test_refuses_a_non_humanoid_without_a_template(tmp_path):
    cap = _mesh_only(tmp_path / "animal", _box_animal().astype(np.float32))
    line = _error_line(cli("rig", cap, tmp_path / "out"))
    assert "does not look like an upright person" in line and "--template" in line
    assert not (tmp_path / "out").exists()


def test_a_non_humanoid_is_fitted_from_its_template(tmp_path):
    # A four-legged animal with its own joint names: refused without a template, fitted from one.
    names = ["pelvis", "chest", "neck", "head", "hip_l", "knee_l", "hip_r", "knee_r", "shoulder_l", "elbow_l",
             "shoulder_r", "elbow_r"]
    parents = [-1, 0, 1, 2, 0, 4, 0, 6, 1, 8, 1, 10]
    C = np.array([[-0.4, 0.0, 0.8], [0.4, 0.0, 0.8], [0.6, 0.0, 0.9], [0.75, 0.0, 1.1], [-0.45, 0.12, 0.75],
                  [-0.45, 0.12, 0.4], [-0.45, -0.12, 0.75], [-0.45, -0.12, 0.4], [0.45, 0.12, 0.75],
                  [0.45, 0.12, 0.4], [0.45, -0.12, 0.75], [0.45, -0.12, 0.4]])
    ends = {3: np.array([0.2, 0.0, 0.0]), 5: np.array([0.0, 0.0, -0.35]), 7: np.array([0.0, 0.0, -0.35]),
            9: np.array([0.0, 0.0, -0.35]), 11: np.array([0.0, 0.0, -0.35])}
    X, W, pos, rot, skel, motion = tube_rig(names, parents, C, ends, frames=40, amplitude=25.0)
    cap = _mesh_only(tmp_path / "animal", X.astype(np.float32))
    assert "--template" in _error_line(cli("rig", cap, tmp_path / "out"))
    rng = np.random.default_rng(3)
    off = Skeleton(names, parents, skel.offsets + np.where(np.arange(len(names))[:, None] > 0,
                                                           rng.normal(0.0, 0.01, skel.offsets.shape), 0.0),
                   skel.end_sites)
    bvh = tmp_path / "animal.bvh"
    write_bvh(bvh, off, Motion(motion.root_positions[:1], motion.local_rotations[:1], 30.0))
    r = cli("rig", cap, tmp_path / "out", "--template", bvh)
    assert r.returncode == 0, r.stderr
    out = Capture.open(tmp_path / "out")
    # The joints come in the file's order (a BVH lists each subtree in turn), with their names and hierarchy.
    order = [names.index(n) for n in out.joint_names]
    assert sorted(order) == list(range(len(names)))
    assert [names[parents[j]] if parents[j] >= 0 else None for j in order] == \
        [out.joint_names[p] if p >= 0 else None for p in out.parents]
    err = np.linalg.norm(np.asarray(out.joints("walk")) - pos[:, order], axis=-1).mean(axis=0)
    assert err.max() < 0.005, dict(zip(out.joint_names, np.round(err * 1000, 1)))


def test_refuses_a_fit_over_the_rmse_limit_naming_the_worst_region(stick, tmp_path):
    cap = Capture.open(stick["capture"])
    X = np.concatenate([np.asarray(cap.vertices(s)) for s in cap.sequence_names]).copy()
    # The left hand's tube (the last vertices of joint 9's bone) flaps like no rig can.
    per_bone = len(X[0]) // len(CANONICAL_JOINTS)
    hand = np.arange(9 * per_bone, 10 * per_bone)
    X[:, hand] += np.random.default_rng(2).normal(0.0, 0.05, (len(X), len(hand), 3)).astype(np.float32)
    noisy = _mesh_only(tmp_path / "noisy", X, names=("a", "b"))
    line = _error_line(cli("rig", noisy, tmp_path / "out", "--template", stick["bvh"], "--max-rmse", "0.005"))
    assert "over the limit of 5.0 mm" in line and "worst region 'LeftHand'" in line
    assert not (tmp_path / "out").exists()


# -- the humanoid template and the synthetic round trip ------------------------------------------------------

def _landmark_copy(src, dst):
    """The tiny capture with its skeleton stripped: its meshes (and textures) as a landmark capture."""
    cap = Capture.open(src)
    lm = [0, 100, 200]
    extra = {"landmarks": lm, "source": {"stripped_from": str(src)}}
    with CaptureWriter(dst, fps=cap.fps, joints=[f"landmark_{i:04d}" for i in lm], parents=[-1] * 3,
                       faces=cap.faces, uv=cap.uv, texture_size=cap.texture_size, extra=extra) as w:
        for s in cap.sequences:
            out = w.add_sequence(s.name, s.frames)
            verts = cap.vertices(s.name)
            for k in range(s.frames):
                out.write_frame(k, vertices=verts[k], joints=verts[k][lm], texture_file=cap.texture_path(s.name, k))
    return Path(dst)


def test_humanoid_template_on_the_synthetic_body(tiny_capture):
    cap = Capture.open(tiny_capture)
    X = np.concatenate([np.asarray(cap.vertices(s), dtype=np.float64) for s in cap.sequence_names])
    true = np.concatenate([np.asarray(cap.joints(s), dtype=np.float64) for s in cap.sequence_names])
    r = skeleton_template.detect_rest_frame(X)
    tpl = skeleton_template.place_humanoid(X[r])
    err = np.linalg.norm(tpl.joints - true[r], axis=1)
    assert tpl.names == list(CANONICAL_JOINTS) and tpl.kind == "humanoid"
    assert err.mean() < 0.05, dict(zip(tpl.names, np.round(err * 1000)))
    # Turned to face another way and moved, it is placed alike.
    q = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), 2.0)
    turned = skeleton_template.place_humanoid(quat.rotate(q, X[r]) + np.array([3.0, -1.0, 0.0]))
    back = quat.rotate(quat.conjugate(q), turned.joints - np.array([3.0, -1.0, 0.0]))
    assert np.linalg.norm(back - true[r], axis=1).mean() < 0.05


def test_synthetic_round_trip(tiny_capture, tmp_path):
    stripped = _landmark_copy(tiny_capture, tmp_path / "mesh_only")
    out = tmp_path / "rigged"
    r = cli("rig", stripped, out)
    assert r.returncode == 0, r.stderr
    cap, truth = Capture.open(out), Capture.open(tiny_capture)
    assert cap.has_skeleton and cap.joint_names == truth.joint_names and cap.has_textures
    fitted = np.concatenate([np.asarray(cap.joints(s)) for s in cap.sequence_names])
    true = np.concatenate([np.asarray(truth.joints(s)) for s in truth.sequence_names])
    err = np.linalg.norm(fitted - true, axis=-1).mean(axis=0)
    assert err.mean() < 0.05, dict(zip(cap.joint_names, np.round(err * 1000)))
    assert cap.texture_path("walk", 3).read_bytes() == truth.texture_path("walk", 3).read_bytes()


# -- real data: the crane ----------------------------------------------------------------------------------

def _pose_rig(rigged, bvh_path):
    """The fitted rig (skinning.npz over the capture's rest frame) driven by a BVH through the retarget the
    drive uses: world meshes (T, V, 3) and the driving skeleton's height."""
    from deep4d_addon.io.bvh import load_bvh
    from deep4d_addon.rig.classic_lbs import ClassicLbs
    from deep4d_addon.rig.retarget import retarget_motion
    cap = Capture.open(rigged)
    sk = read_skinning(rigged)
    rest = sk["rest_joints"].astype(np.float64)
    offsets = np.array([rest[j] - rest[p] if p >= 0 else np.zeros(3) for j, p in enumerate(cap.parents)])
    target = Skeleton(cap.joint_names, cap.parents, offsets)
    src_skel, src_motion, _scale = load_bvh(bvh_path)
    m = retarget_motion(target, src_skel, src_motion, source_name=Path(bvh_path).name)
    pos, rot = forward_kinematics(target, m)
    rig = ClassicLbs(sk["weights"].astype(np.float64), sk["joints"].astype(np.int64),
                     sk["rest_vertices"].astype(np.float64), quat.identity((len(rest),)), rest, 0)
    return rig.predict(rot, pos), pos


@pytest.mark.slow
def test_the_crane_fit_drives_without_nan(shared_data, tmp_path):
    src = shared_data / "meshseq" / "vlasic_crane"
    bvh = shared_data / "bvh" / "cmu_mb_fairmotion" / "01_01.bvh"
    if not (src / "mesh_0000.obj").is_file() or not bvh.is_file():
        pytest.skip("the crane or the CMU BVH is not in the shared data")
    part = tmp_path / "crane_obj"                      # its first 20 frames keep the test short
    part.mkdir()
    for k in range(20):
        (part / f"mesh_{k:04d}.obj").symlink_to(src / f"mesh_{k:04d}.obj")
    assert cli("import", part, tmp_path / "crane").returncode == 0
    r = cli("rig", tmp_path / "crane", tmp_path / "rigged")
    assert r.returncode == 0, r.stderr
    meshes, joints = _pose_rig(tmp_path / "rigged", bvh)
    assert np.isfinite(meshes).all() and len(meshes) > 100
    height = float(np.ptp(np.asarray(Capture.open(tmp_path / "crane").vertices("crane_obj"))[0][:, 2]))
    assert 0.8 * height < np.ptp(meshes[0][:, 2]) < 1.2 * height


def test_classic_lbs_takes_the_candidate_joints_it_is_given():
    from deep4d_addon.rig import classic_lbs
    from deep4d_addon.core.errors import Deep4DError
    X, W, pos, rot, _skel, _motion, _C = stick_rig(frames=20)
    # A shin vertex near the knee: its nearest joints by distance leave out the thigh it is blended with;
    # given candidates that include it (here its true joints), the exact weights come back.
    i = int(np.flatnonzero((W[:, CANONICAL_JOINTS.index("LeftUpLeg")] > 0.1)
                           & (W[:, CANONICAL_JOINTS.index("LeftLeg")] > 0.5))[0])
    by_joint = classic_lbs.nearest_order(X[0], pos[0], 4)
    assert CANONICAL_JOINTS.index("LeftUpLeg") not in by_joint[i]
    order = np.argsort(-W, axis=1, kind="stable")[:, :4]
    rig = classic_lbs.fit_classic_lbs(rot, pos, X, k=4, order=order)
    assert np.abs(_dense(rig, W.shape[1]) - W).max() < 1e-3
    with pytest.raises(Deep4DError, match="candidate joints"):
        classic_lbs.fit_classic_lbs(rot, pos, X, k=4, order=order[:, :2])
