"""The corrective Pose2Shape (issues 12 and 13): a base from the pose (skinned where the capture has joint
rotations, linear on landmarks) plus a learnt corrective that is zero at a zero latent and fades away from the
training poses."""
from __future__ import annotations

import json

import numpy as np
import pytest

from deep4d_addon.model import modelfile as mf
from deep4d_addon.model import poseinput
from deep4d_addon.rig import quat
from deep4d_addon.model import shapebase
from deep4d_addon.io.capture import Capture
from deep4d_addon.io.capture_writer import CaptureWriter

from _support import cli


def _rms_mm(a, b) -> float:
    return float(np.sqrt(((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2).sum(-1).mean()) * 1000)


def _skinned_capture(src, out):
    """The tiny capture's skeleton with vertices exactly skinned to it (no cloth): each vertex follows a blend
    of its two nearest joints, rigidly from frame 0 of the first sequence.  Its sequences: the tiny capture's
    (walk, wave), and "poses", 120 frames in which every joint turns by up to 45 degrees about a random axis
    from the walk's pose (so that training on it sees every joint move on its own)."""
    from deep4d_addon.rig.skeleton import Motion, Skeleton, forward_kinematics
    cap = Capture.open(src)
    s0 = cap.sequences[0].name
    j0 = np.asarray(cap.joints(s0)[0], np.float64)
    q0 = np.asarray(cap.rotations(s0)[0], np.float64)
    r0 = quat.to_matrix(q0)
    v0 = np.asarray(cap.vertices(s0)[0], np.float64)
    V = len(v0)
    d = np.linalg.norm(v0[:, None] - j0[None], axis=-1)
    near = np.argsort(d, axis=1)[:, :2]
    w = 1.0 / (d[np.arange(V)[:, None], near] + 0.02)
    w /= w.sum(axis=1, keepdims=True)
    local = np.einsum("vkji,vkj->vki", r0[near], v0[:, None] - j0[near])

    parents = list(cap.parents)
    offsets = np.array([np.zeros(3) if p < 0 else r0[p].T @ (j0[j] - j0[p]) for j, p in enumerate(parents)])
    skel = Skeleton(list(cap.joint_names), parents, offsets)
    walk_q = np.asarray(cap.rotations(s0), np.float64)
    rng = np.random.default_rng(3)
    T = 120
    base_local = np.array([q0[j] if p < 0 else quat.multiply(quat.conjugate(q0[p]), q0[j]) for j, p in enumerate(parents)])
    axis = rng.normal(size=(T, len(parents), 3))
    turn = quat.from_axis_angle(axis / np.linalg.norm(axis, axis=-1, keepdims=True),
                                rng.uniform(0, np.pi / 4, size=(T, len(parents))))
    local_q = quat.multiply(np.broadcast_to(base_local, turn.shape), turn)
    root = parents.index(-1)
    pj, pq = forward_kinematics(skel, Motion(root_positions=np.broadcast_to(j0[root], (T, 3)).copy(),
                                             local_rotations=local_q, fps=cap.fps))
    assert walk_q.shape[1] == len(parents)

    motions = [(s.name, np.asarray(cap.joints(s.name), np.float64), np.asarray(cap.rotations(s.name), np.float64))
               for s in cap.sequences] + [("poses", pj, pq)]
    with CaptureWriter(out, fps=cap.fps, joints=cap.joint_names, parents=cap.parents, faces=cap.faces, uv=cap.uv,
                       texture_size=(0, 0)) as wr:
        for name, J, Q in motions:
            R = quat.to_matrix(Q)
            seq = wr.add_sequence(name, len(J), with_rotations=True)
            for t in range(len(J)):
                v = np.einsum("vk,vkij,vkj->vi", w, R[t][near], local) + np.einsum("vk,vki->vi", w, J[t][near])
                seq.write_frame(t, vertices=v.astype(np.float32), joints=J[t].astype(np.float32),
                                rotations=Q[t].astype(np.float32))
    return out


@pytest.fixture(scope="module")
def skinned_model(tiny_capture, tmp_path_factory):
    base = tmp_path_factory.mktemp("skinned")
    cap = _skinned_capture(tiny_capture, base / "capture")
    r = cli("train", cap, base / "model", "--parts", "shape", "--preset", "tiny", "--split", "sequence:wave",
            "--threads", "1")
    assert r.returncode == 0, r.stderr
    return cap, base / "model"


def test_pose_code_is_root_frame_rotations_then_positions(tiny_capture):
    cap = Capture.open(tiny_capture)
    j = np.asarray(cap.joints("walk"))
    r = np.asarray(cap.rotations("walk"))
    spec = {"root": poseinput.root_spec_for(cap), "joints": cap.num_joints}
    pos, rot = poseinput.root_transforms(spec["root"], j, r)
    code = shapebase.pose_code("lbs", j, r, pos, rot)
    J = cap.num_joints
    assert code.shape == (len(j), 7 * J)
    q, p = shapebase.split_code("lbs", code, J)
    np.testing.assert_allclose(p, poseinput.to_root_frame(j, pos, rot), atol=1e-5)
    # the root-frame rotation, turned back by the heading, is the world rotation (up to sign)
    back = quat.multiply(np.broadcast_to(rot[:, None], q.shape), q)
    assert np.allclose(np.abs((back * r).sum(-1)), 1.0, atol=1e-5)
    assert shapebase.pose_code("linear", j, None, pos, rot).shape == (len(j), 3 * J)
    with pytest.raises(Exception, match="needs joint rotations"):
        shapebase.pose_code("lbs", j, None, pos, rot)


def test_rigid_frames_find_the_joint_a_vertex_rides_on():
    rng = np.random.default_rng(1)
    T, J = 30, 3
    q = quat.normalize(rng.normal(size=(T, J, 4)))
    p = rng.normal(size=(T, J, 3))
    local = rng.normal(size=(4, 3)) * 0.1
    owner = np.array([2, 0, 1, 2])
    verts = np.einsum("tvij,vj->tvi", quat.to_matrix(q)[:, owner], local) + p[:, owner]
    verts = np.concatenate([verts, np.full((T, 1, 3), 0.3)], axis=1)       # a vertex that never moves
    assert shapebase.rigid_frames(q, p, verts).tolist() == [2, 0, 1, 2, J]


def test_the_gate_chosen_among_equals_falls_back_soonest():
    a = {"scale": 1.0, "width": None}
    b = {"scale": 1.0, "start": 0.01, "width": 0.02}
    c = {"scale": 0.5, "start": 0.01, "width": 0.02}
    z = {"scale": 0.0, "width": None}
    assert sorted([a, b, c, z], key=shapebase.conservative_rank) == [z, c, b, a]


def test_gate_falls_from_its_scale_to_zero():
    g = shapebase.gate(np.array([0.0, 0.01, 0.02, 0.05, 1.0]), {"scale": 0.5, "start": 0.01, "width": 0.01})
    np.testing.assert_allclose(g[:2], 0.5)
    assert g[2] == pytest.approx(0.5 * np.exp(-0.5))
    assert g[-1] < 1e-12
    assert shapebase.gate(np.array([5.0]), {"scale": 1.0, "width": None})[0] == 1.0
    table = np.zeros((3, 2, 3))
    table[1] += 0.1
    table[2] += [0.0, 0.0, 0.5]
    np.testing.assert_allclose(shapebase.leave_one_out_distance(table), np.sqrt([0.03, 0.03, 0.18]))


@pytest.mark.slow
def test_exactly_skinned_capture_is_reproduced_on_an_unseen_motion(skinned_model):
    from deep4d_addon.model.decoding import ShapeDecoder, ShapeEncoder, to_world
    cap_dir, model_dir = skinned_model
    model = mf.ModelFolder.open(model_dir)
    manifest = json.loads((model_dir / "model.json").read_text())
    assert manifest["variant"] == "corrective" and manifest["corrective"]["base"]["kind"] == "lbs"
    assert manifest["split"]["wave"]["train"] == [] and manifest["split"]["wave"]["val"] == []
    cap = Capture.open(cap_dir)
    code, pos, rot = ShapeEncoder(model).encode_motion(np.asarray(cap.joints("wave")), np.asarray(cap.rotations("wave")))
    assert code.shape[1] == model.code_dim == 128 + 7 * cap.num_joints
    world = to_world(ShapeDecoder(model).decode(code), pos, rot)
    assert _rms_mm(world, cap.vertices("wave")) < 1.0
    assert manifest["metrics"]["test_rmse"] < 1e-3


def test_corrective_is_zero_far_from_the_training_poses(tiny_model, tiny_capture):
    """Far from anything captured the model decodes its base: the latent is gated to zero, and a zero latent
    adds nothing.  Near the training poses the corrective is active."""
    from deep4d_addon.model.decoding import ShapeDecoder, ShapeEncoder
    model = mf.ModelFolder.open(tiny_model)
    assert model.variant == "corrective"
    enc, dec = ShapeEncoder(model), ShapeDecoder(model)
    cap = Capture.open(tiny_capture)
    j, r = np.asarray(cap.joints("walk")), np.asarray(cap.rotations("walk"))
    pose = model.pose_input
    roots = pose.roots(j, r)
    feats = pose.features(j, r, roots=roots)
    code = pose.code(j, r, roots=roots)
    mu, dist = enc.encode_features(feats, distance=True)
    train = np.asarray(model.split["walk"]["train"])
    assert float(np.abs(dist[train]).max()) < 1e-3          # a training pose is at distance 0 (float32: ~0.3 mm)
    L = model.latent_dim
    zero = np.concatenate([np.zeros_like(mu), code], axis=1)
    near = dec.decode(np.concatenate([mu, code], axis=1)).copy()
    assert _rms_mm(near[train], dec.decode(zero)[train].copy()) > 0.1      # the corrective is doing something
    far = feats.copy()
    far[:, :3 * cap.num_joints] *= 2.0                                      # limbs twice as long
    mu_far, dist_far = enc.encode_features(far, distance=True)
    assert float(dist_far.min()) > 0.1
    assert float(np.abs(mu_far).max()) < 1e-6
    a = dec.decode(np.concatenate([mu_far, code], axis=1)).copy()
    np.testing.assert_allclose(a, dec.decode(zero), atol=1e-6)
    assert model.code_dim == L + 7 * cap.num_joints


def test_model_json_records_base_input_choice_and_gate(tiny_model):
    m = json.loads((tiny_model / "model.json").read_text())
    c = m["corrective"]
    assert c["base"]["kind"] == "lbs" and c["base"]["fitted_on"] == "training frames"
    assert sum(c["base"]["frames"]["joints"]) + c["base"]["frames"]["root"] == m["capture"]["vertices"]
    assert c["input_choice"]["velocity_lags"] in c["input_choice"]["candidates"]
    assert c["input_choice"]["velocity_lags"] == m["input"]["velocity_lags"]
    gate = c["gate"]
    assert gate["chosen_on"] == "validation" and gate["tried"]
    best = min(t["val_rmse"] for t in gate["tried"])
    chosen = [t for t in gate["tried"] if all(t.get(k) == gate.get(k) for k in ("scale", "start", "width"))]
    assert chosen and chosen[0]["val_rmse"] <= best * 1.002 + 1e-9
    assert m["network"]["code_dim"] == 128 + m["input"]["code"]["dim"]
    if m["input"]["velocity_lags"]:         # the second gate, on the velocities, chosen by the same rule
        vel = gate["velocity"]
        assert vel["chosen_on"] == "validation" and vel["tried"][0]["width"] is None    # "none" is a candidate
        best = min(t["val_rmse"] for t in vel["tried"])
        chosen = [t for t in vel["tried"] if all(t.get(k) == vel.get(k) for k in ("scale", "start", "width"))]
        assert chosen and chosen[0]["val_rmse"] <= best * 1.002 + 1e-9
        assert vel["training_spacing"]["median"] <= vel["training_spacing"]["max"]
        assert vel["acts_on"] == "input"                  # trained with velocity dropout (the default)
        assert {"scale": 0.0, "width": None}.items() <= next(t for t in vel["tried"] if t["scale"] == 0.0).items()
    else:
        assert "velocity" not in gate


def _landmark_capture(src, out, landmarks=(0, 100, 200, 300, 400, 500, 600, 700, 800, 900)):
    """The tiny capture's meshes with landmark vertices as the pose input (no skeleton, no rotations)."""
    cap = Capture.open(src)
    lm = list(landmarks)
    with CaptureWriter(out, fps=cap.fps, joints=[f"vertex_{i}" for i in lm], parents=[-1] * len(lm),
                       faces=cap.faces, uv=cap.uv, texture_size=(0, 0), extra={"landmarks": lm}) as wr:
        for s in cap.sequences:
            seq = wr.add_sequence(s.name, s.frames)
            for t in range(s.frames):
                v = np.asarray(cap.vertices(s.name)[t])
                seq.write_frame(t, vertices=v, joints=v[lm])
    return out


@pytest.mark.slow
def test_a_landmark_model_has_a_linear_base_that_its_decoder_reproduces(tiny_capture, tmp_path):
    """Without rotations the base is the ridge from the landmarks; the exported decoder of [0 | pose code] is
    that base, and the trained model is no worse than it on the validation frames."""
    import torch
    from deep4d_addon.model.decoding import ShapeDecoder, ShapeEncoder
    from deep4d_addon.training.networks.pose2shape import Pose2Shape, corrective_base
    cap_dir = _landmark_capture(tiny_capture, tmp_path / "landmarks")
    model_dir = tmp_path / "model"
    r = cli("train", cap_dir, model_dir, "--parts", "shape", "--preset", "tiny", "--threads", "1",
            "--keep-checkpoint")
    assert r.returncode == 0, r.stderr
    m = json.loads((model_dir / "model.json").read_text())
    assert m["corrective"]["base"]["kind"] == "linear" and m["input"]["code"]["dim"] == 30
    model = mf.ModelFolder.open(model_dir)
    cap = Capture.open(cap_dir)
    joints = np.asarray(cap.joints("walk"))
    code, pos, rot = ShapeEncoder(model).encode_motion(joints)
    assert code.shape[1] == 128 + 30
    weights = torch.load(model_dir / "shape.pt", weights_only=True)
    net = Pose2Shape(weights["config"])
    net.load_state_dict(weights["state_dict"])
    base = corrective_base(net).predict(code[:, 128:])
    zero = code.copy()
    zero[:, :128] = 0
    # The decoder is the compacted export (float16 weights, int8 basis): the base within its tolerance.
    from deep4d_addon.training.export import compaction_tolerance
    decoded = ShapeDecoder(model).decode(zero)
    largest, rms = compaction_tolerance("vertices", float(np.ptp(base)))
    diff = np.abs(decoded - base)
    assert diff.max() <= largest and np.sqrt(np.mean(diff ** 2)) <= rms, (diff.max(), np.sqrt(np.mean(diff ** 2)))
    tried = m["corrective"]["gate"]["tried"]
    base_alone = next(t["val_rmse"] for t in tried if t["scale"] == 0.0)
    assert m["metrics"]["val_rmse"] <= base_alone * 1.002 + 1e-9


def test_the_base_skins_what_rides_a_bone_and_keeps_what_does_not_near_its_mean():
    """Each vertex's penalty is chosen by cross-validation over the training motions: a vertex rigidly on a
    joint gets a weak one (skinned exactly on new poses), a vertex the pose does not explain (noise about a
    mean, as loose cloth is on unseen motion) a strong one (it stays near its mean on new poses)."""
    rng = np.random.default_rng(4)
    T, J = 80, 3
    q = quat.normalize(rng.normal(size=(2 * T, J, 4)))
    p = rng.normal(size=(2 * T, J, 3))
    local = rng.normal(size=(5, 3)) * 0.1
    rigid = np.einsum("tij,vj->tvi", quat.to_matrix(q)[:, 0], local) + p[:, None, 0]
    loose = rng.normal(size=(4, 3)) + rng.normal(size=(2 * T, 4, 3)) * 0.05
    verts = np.concatenate([rigid, loose], axis=1)
    code = np.concatenate([q.reshape(2 * T, -1), p.reshape(2 * T, -1)], axis=1)
    base = shapebase.fit_lbs_base(code[:T], verts[:T], J, folds=np.repeat([0, 1], T // 2))
    assert base.penalty[:5].max() <= 1e-5 < 1e-2 <= base.penalty[5:].min()
    pred = base.predict(code[T:])
    assert _rms_mm(pred[:, :5], verts[T:, :5]) < 0.01
    # the free fit moves the loose vertices with the new poses; the base keeps them at their mean
    free = shapebase.LbsBase(*_free_fit(code[:T], verts[:T], J), np.zeros(9, np.int64), J).predict(code[T:])
    at_mean = np.broadcast_to(verts[:T, 5:].mean(axis=0), pred[:, 5:].shape)      # their training mean
    assert _rms_mm(pred[:, 5:], at_mean) < 0.5 * _rms_mm(free[:, 5:], at_mean)


def _free_fit(code, verts, J):
    from deep4d_addon.rig import lbs
    q, p = shapebase.split_code("lbs", code, J)
    qa = np.concatenate([q, np.broadcast_to(quat.identity((1, 1)), (len(q), 1, 4))], axis=1)
    pa = np.concatenate([p, np.zeros((len(p), 1, 3))], axis=1)
    C = lbs.fit_lbs(qa, pa, verts).coefficients
    return C[:-4], C[-4:-1].T


def test_model_json_records_the_gradient_clip(tiny_model):
    from deep4d_addon.training.config import VARIANT_SETTINGS
    m = json.loads((tiny_model / "model.json").read_text())
    assert m["training"]["grad_clip"] == VARIANT_SETTINGS["corrective"]["grad_clip"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("clip", [1e-4, 0])
def test_every_step_is_clipped_to_the_gradient_norm_setting(tiny_capture, tmp_path, monkeypatch, clip):
    """With ``grad_clip`` each Adam step sees a gradient of norm <= grad_clip (the demo's seed 4 diverged at the
    full rate without it); with 0 no step is clipped."""
    import torch
    from deep4d_addon import training
    norms, clipped = [], []
    real_step, real_clip = torch.optim.Adam.step, torch.nn.utils.clip_grad_norm_

    def step(self, *a, **k):
        grads = [p.grad for g in self.param_groups for p in g["params"] if p.grad is not None]
        norms.append(float(torch.sqrt(sum((g.double() ** 2).sum() for g in grads))))
        return real_step(self, *a, **k)

    def clip_spy(params, max_norm, *a, **k):
        clipped.append(max_norm)
        return real_clip(params, max_norm, *a, **k)

    monkeypatch.setattr(torch.optim.Adam, "step", step)
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", clip_spy)
    training.train_shape(tiny_capture, tmp_path / "model", preset="tiny", epochs=2, threads=1, emit=lambda e: None,
                         settings={"grad_clip": clip})
    assert norms
    if clip:
        assert len(clipped) == len(norms) and set(clipped) == {clip}
        assert max(norms) <= clip * (1 + 1e-3)
    else:
        assert not clipped and max(norms) > 1e-4
    m = json.loads((tmp_path / "model" / "model.json").read_text())
    assert m["training"]["grad_clip"] == (clip or None)


def _velocity_gated_model(seed: int, rng_seed: int, enc_skip: bool, vgate_on: str | None = None):
    """A small random corrective model with a velocity gate (3 joints, 2 lags) and the 20 training frames
    its gates measure against: (model, training features, each velocity feature's spread, position width).
    With ``vgate_on`` its input normalisation is random too (position std 1, velocity std the spread)."""
    import torch
    from deep4d_addon.training.networks.pose2shape import random_model
    J, lags, M = 3, 2, 20
    D3, Dv = 3 * J, 3 * J * lags
    cfg = {"variant": "deep4d+", "in_dim": D3 + Dv, "latent_dim": 128, "num_vertices": 10, "enc_hidden": [16],
           "dec_hidden": [16], "decoder": "pca", "skip": False, "enc_skip": enc_skip, "pca_k": 4, "corrective": True,
           "base": "linear", "base_joints": J, "gate_frames": M, "gate_dims": D3, "vgate_dims": Dv}
    if vgate_on:
        cfg["vgate_on"] = vgate_on
    m = random_model(cfg, seed=seed)
    rng = np.random.default_rng(rng_seed)
    train = rng.normal(size=(M, D3 + Dv)).astype(np.float32)
    spread = rng.uniform(0.5, 2.0, size=Dv).astype(np.float32)
    with torch.no_grad():
        if vgate_on:
            m.in_mean.copy_(torch.as_tensor(rng.normal(size=D3 + Dv).astype(np.float32)))
            m.in_std.copy_(torch.as_tensor(np.concatenate([np.ones(D3, np.float32), spread])))
        m.gate_table.copy_(torch.as_tensor(train[:, :D3]))
        m.vgate_inv_std.copy_(torch.as_tensor(1.0 / spread))
        m.vgate_table.copy_(torch.as_tensor((train[:, D3:] / spread).astype(np.float16).astype(np.float32)))
    return m, train, spread, D3


def test_the_velocity_gate_falls_off_with_unseen_velocities_and_exports_as_trained():
    """The second gate: a frame whose velocity features are far from every training frame's (each feature
    over its training spread) gets a weaker corrective, one whose velocities a training frame has keeps it;
    the exported encoder computes the same gated mu and the pose distance, with the second gate or without."""
    import onnxruntime as ort
    import torch
    from deep4d_addon.training.networks.pose2shape import encoder_onnx
    m, train, spread, D3 = _velocity_gated_model(seed=3, rng_seed=0, enc_skip=False)
    seen = train[:4].copy()
    unseen = seen.copy()
    unseen[:, D3:] += 6.0 * spread                         # the same poses, velocities no training frame has
    x = np.concatenate([seen, unseen])
    X = torch.as_tensor(x)
    vd = m.velocity_distance(X).numpy()
    assert np.allclose(vd[:4], 0.0, atol=1e-3) and np.all(vd[4:] > 3.0)
    np.testing.assert_allclose(m.distance(X).numpy()[:4], m.distance(X).numpy()[4:], atol=1e-6)
    for params in ([1.0, 0.0, 0.0], [1.0, 1.0, 1.0]):       # no fall-off (the default), then one from 1 over 1
        with torch.no_grad():
            m.vgate_params.copy_(torch.tensor(params))
            want = m.encode_gated(X).numpy()
            mu_raw = m.encode(X)[0].numpy()
        s = ort.InferenceSession(encoder_onnx(m).SerializeToString(), providers=["CPUExecutionProvider"])
        mu, dist = s.run(["mu", "distance"], {"pose": x})
        np.testing.assert_allclose(mu, want, atol=1e-5)
        np.testing.assert_allclose(dist, m.distance(X).numpy(), atol=1e-5)
        ratio = np.abs(want).sum(axis=1) / np.abs(mu_raw).sum(axis=1)
        np.testing.assert_allclose(ratio[:4], 1.0, atol=1e-5)           # seen velocities: the corrective kept
        if params[2]:
            assert np.all(ratio[4:] < 1e-3)                               # unseen: back to the base
        else:
            np.testing.assert_allclose(ratio[4:], 1.0, atol=1e-5)


def test_a_velocity_gate_on_the_input_falls_back_to_the_pose_only_prediction_and_exports_as_trained():
    """Where the velocity gate acts on the encoder's input (models trained with velocity dropout), a frame
    with velocities no training frame has is encoded as if moving at the training mean velocity (its
    normalised velocity features zero: what the dropout trained the network to predict from the pose alone),
    not sent back to the base; a frame with seen velocities is encoded as it is.  The pose gate still scales
    the latent, and the exported encoder gives the same mu and distance."""
    import onnxruntime as ort
    import torch
    from deep4d_addon.training.networks.pose2shape import encoder_onnx
    m, train, spread, D3 = _velocity_gated_model(seed=4, rng_seed=1, enc_skip=True, vgate_on="input")
    seen = train[:4].copy()
    seen[:, :D3] += 0.1                                   # near, not at, training poses (a distance to compare)
    unseen = seen.copy()
    unseen[:, D3:] += 6.0 * spread
    x = np.concatenate([seen, unseen])
    X = torch.as_tensor(x)
    at_mean = x.copy()
    at_mean[:, D3:] = m.in_mean.numpy()[D3:]                   # the same poses at the training mean velocity
    for pose_gate in ([1.0, 0.0, 0.0], [0.5, 0.2, 2.0]):
        for params in ([1.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]):
            with torch.no_grad():
                m.gate_params.copy_(torch.tensor(pose_gate))
                m.vgate_params.copy_(torch.tensor(params))
                want = m.encode_gated(X).numpy()
                g = m.gate(X).numpy()[:, None]
                as_is = m.encode(X)[0].numpy() * g
                pose_only = m.encode(torch.as_tensor(at_mean))[0].numpy() * g
            s = ort.InferenceSession(encoder_onnx(m).SerializeToString(), providers=["CPUExecutionProvider"])
            mu, dist = s.run(["mu", "distance"], {"pose": x})
            np.testing.assert_allclose(mu, want, atol=1e-5)
            np.testing.assert_allclose(dist, m.distance(X).numpy(), atol=1e-5)
            assert np.abs(as_is - pose_only).max() > 1e-2           # the velocities do change this network's mu
            if params[0] == 0.0:                                   # the gate shut: pose-only everywhere
                np.testing.assert_allclose(want, pose_only, atol=1e-5)
                continue
            np.testing.assert_allclose(want[:4], as_is[:4], atol=1e-5)          # seen: encoded as they are
            if params[2]:
                np.testing.assert_allclose(want[4:], pose_only[4:], atol=1e-4)  # unseen: pose-only
            else:
                np.testing.assert_allclose(want[4:], as_is[4:], atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("dropout", [0.25, 0.0])
def test_velocity_dropout_trains_that_fraction_of_frames_at_the_mean_velocity(tiny_capture, tmp_path, monkeypatch,
                                                                               dropout):
    """With ``velocity_dropout`` p about p of the training frames are encoded with their normalised velocity
    features zeroed (the training mean velocity), the rest as they are, and the model's velocity gate acts
    on the input; with 0 every frame is encoded as it is and the gate acts on the latent (the earlier
    models')."""
    import torch
    from deep4d_addon import training
    from deep4d_addon.training.networks.pose2shape import Pose2Shape
    scales = []
    real_forward = Pose2Shape.forward

    def forward(self, raw, sample=True, velocity_scale=None):          # the training step's pass only
        scales.append(None if velocity_scale is None else velocity_scale.detach().clone())
        return real_forward(self, raw, sample, velocity_scale)

    monkeypatch.setattr(Pose2Shape, "forward", forward)
    training.train_shape(tiny_capture, tmp_path / "model", preset="tiny", epochs=3, threads=1, emit=lambda e: None,
                         settings={"velocity_dropout": dropout, "velocity_lags": [1, 2], "lag_choices": [[1, 2]]})
    m = json.loads((tmp_path / "model" / "model.json").read_text())
    vel = m["corrective"]["gate"]["velocity"]
    assert scales
    if dropout:
        assert vel["acts_on"] == "input" and all(v is not None for v in scales)
        allv = torch.cat(scales)
        assert set(allv.unique().tolist()) <= {0.0, 1.0}
        assert abs(float((allv == 0).double().mean()) - dropout) < 0.08
    else:
        assert vel["acts_on"] == "latent" and all(v is None for v in scales)


def _local_model(seed: int = 0):
    """A small random local corrective (``corrective_input: "local"``): 4 joints, positions and one velocity
    lag, 4 vertices in two groups (vertices 0, 1 read joints 0, 1; vertices 2, 3 read joints 2, 3), two PCA
    components per group, zero outside its vertices."""
    import torch
    from deep4d_addon.training.networks.localmask import allocate
    from deep4d_addon.training.networks.pose2shape import random_model
    J, M, V = 4, 20, 4
    local = {"joints": J, "blocks": 2, "reads": [[0, 1], [2, 3]], "comp_group": [0, 0, 1, 1],
             "latent_group": allocate(128, [2, 2]), "enc_group": [allocate(16, [2, 2])] * 2,
             "dec_group": [allocate(16, [2, 2])]}
    cfg = {"variant": "corrective", "in_dim": 6 * J, "latent_dim": 128, "num_vertices": V, "enc_hidden": [16, 16],
           "dec_hidden": [16], "decoder": "pca", "skip": True, "enc_skip": True, "pca_k": 4, "corrective": True,
           "base": "linear", "base_joints": J, "gate_frames": M, "gate_dims": 3 * J, "local": local}
    m = random_model(cfg, seed=seed)
    rng = np.random.default_rng(seed)
    basis = np.zeros((4, 3 * V), np.float32)
    basis[:2, :6] = np.linalg.qr(rng.normal(size=(6, 2)))[0].T * 0.01
    basis[2:, 6:] = np.linalg.qr(rng.normal(size=(6, 2)))[0].T * 0.01
    train = rng.normal(size=(M, 6 * J)).astype(np.float32)
    with torch.no_grad():
        for p in m.parameters():            # every weight random (the masks applied again), so a leak would show
            p.copy_(torch.randn_like(p) * 0.3)
        m.apply_masks()
        m.basis.copy_(torch.as_tensor(basis))
        m.gate_table.copy_(torch.as_tensor(train[:, :3 * J]))
        m.gate_group_inv.copy_(torch.tensor([0.5, 2.0]))
    return m, train


def test_a_local_corrective_moves_no_vertex_for_a_joint_it_does_not_read():
    """corrective_input "local": changing a far joint's features (its position, its velocity) leaves the
    corrective of the vertices whose group does not read it unchanged, gate included (each group's gate
    measures only its own joints), and changes the others'; masked weights stay zero through an optimiser
    step; the exported encoder gives the same gated latent."""
    import onnxruntime as ort
    import torch
    from deep4d_addon.training.networks.pose2shape import encoder_onnx
    m, train = _local_model()
    with torch.no_grad():
        m.gate_params.copy_(torch.tensor([1.0, 0.2, 2.0]))
    x = train[:5] + np.float32(0.3)
    far = x.copy()
    far[:, 3 * 3:3 * 4] += 0.7                     # joint 3's position
    far[:, 12 + 3 * 3:12 + 3 * 4] -= 0.5           # joint 3's velocity

    def corrective(feats):
        with torch.no_grad():
            o = m.outputs(m.encode_gated(torch.as_tensor(feats)))
        return (o @ m.basis).numpy().reshape(len(feats), 4, 3)
    a, b = corrective(x), corrective(far)
    np.testing.assert_array_equal(a[:, :2], b[:, :2])
    assert np.abs(a[:, 2:] - b[:, 2:]).max() > 1e-4
    g = m.gate(torch.as_tensor(far)).numpy()
    assert g.shape == (5, 128) and len(np.unique(np.round(g[0], 6))) == 2      # one gate per group
    s = ort.InferenceSession(encoder_onnx(m).SerializeToString(), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        np.testing.assert_allclose(s.run(["mu"], {"pose": far})[0], m.encode_gated(torch.as_tensor(far)).numpy(),
                                   atol=1e-5)
    zero = {n: (p == 0) for n, p in m.named_parameters() if p.dim() == 2}
    opt = torch.optim.Adam(m.parameters(), lr=0.1)
    loss = (m.outputs(m(torch.as_tensor(far))[2]) ** 2).sum()
    loss.backward()
    opt.step()
    for n, p in m.named_parameters():
        if n in zero:
            assert (p[zero[n]] == 0).all(), n
