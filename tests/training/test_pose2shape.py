"""Pose2Shape pieces: root frame and pose features, PCA, ONNX export, the model folder reader, decoding,
metrics and the ridge baseline."""
import json
import shutil

import numpy as np
import pytest

import torch

from deep4d_addon.evaluation import metrics
from deep4d_addon.geometry import spatial
from deep4d_addon.model import modelfile as mf
from deep4d_addon.model import poseinput, protocol
from deep4d_addon.rig import quat
from deep4d_addon import synth, training
from deep4d_addon.io.capture import Capture
from deep4d_addon.model.decoding import ShapeDecoder, ShapeEncoder, to_world
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.model.ridge import RidgeCV
from deep4d_addon.training.networks.pose2shape import decoder_onnx, encoder_onnx, random_model


@pytest.fixture(scope="session")
def tiny(tiny_capture):
    return Capture.open(tiny_capture)


@pytest.fixture(scope="session")
def quick_model(tiny, tmp_path_factory):
    """A briefly trained model folder (the reader and decoder tests need a real one, not a good one)."""
    out = tmp_path_factory.mktemp("p2s_model") / "model"
    training.train(tiny.root, out, parts="shape", preset="tiny", epochs=4, emit=lambda e: None)
    return out


def _yaw(angle):
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


# -- root frame and pose features ----------------------------------------------------------------------

def test_heading_from_the_thigh_joints_and_from_the_root_rotation(tiny):
    joints = np.asarray(tiny.joints(tiny.sequences[0].name), dtype=np.float64)
    rots = np.asarray(tiny.rotations(tiny.sequences[0].name), dtype=np.float64)
    spec = poseinput.root_spec_for(tiny)
    assert spec["mode"] == "hips" and tiny.joint_names[spec["left"]] == "LeftUpLeg"
    # Turning the whole motion by 70 degrees about Z (and moving it) turns the heading by 70 degrees and
    # leaves the root-frame joints unchanged.
    q = _yaw(np.radians(70.0))
    moved = quat.rotate(q, joints) + np.array([2.0, -1.0, 0.0])
    moved_rots = quat.multiply(np.broadcast_to(q, rots.shape), rots)
    for mode in ({"mode": "hips", "joint": 0, "left": spec["left"], "right": spec["right"]},
                 {"mode": "twist", "joint": 0}):
        p0, r0 = poseinput.root_transforms(mode, joints, rots)
        p1, r1 = poseinput.root_transforms(mode, moved, moved_rots)
        np.testing.assert_allclose(p1, quat.rotate(q, p0) + [2.0, -1.0, 0.0], atol=1e-9)
        rel = quat.multiply(r1, quat.conjugate(r0))
        assert np.allclose(np.abs(rel), np.abs(q), atol=1e-6), mode
        np.testing.assert_allclose(poseinput.to_root_frame(moved, p1, r1), poseinput.to_root_frame(joints, p0, r0), atol=1e-5)
        assert np.allclose(r0[:, 1:3], 0.0)            # a pure rotation about Z
    # to_world undoes to_root_frame.
    p, r = poseinput.root_transforms(spec, joints, rots)
    verts = np.asarray(tiny.vertices(tiny.sequences[0].name))
    local = poseinput.to_root_frame(verts, p, r)
    np.testing.assert_allclose(to_world(local, p, r), verts, atol=1e-5)
    np.testing.assert_allclose(to_world(local[3], p[3], r[3]), verts[3], atol=1e-5)


def test_landmark_root_is_the_centroid_without_rotation():
    pts = np.random.default_rng(0).normal(size=(5, 7, 3))
    p, r = poseinput.root_transforms({"mode": "centroid"}, pts)
    np.testing.assert_allclose(p, pts.mean(axis=1))
    np.testing.assert_allclose(r, np.tile([1.0, 0, 0, 0], (5, 1)))


def test_velocity_features_are_root_frame_metres_per_second():
    T, J = 6, 3
    joints = np.zeros((T, J, 3))
    joints[:, 1, 0] = 1.0                          # left joint at +X, right at -X: heading 0
    joints[:, 2, 0] = -1.0
    joints[:, :, 1] = (np.arange(T) * 0.1)[:, None]   # moving along +Y at 0.1 m a frame
    spec = {"root": {"mode": "hips", "joint": 0, "left": 1, "right": 2}, "joints": J, "velocity_lags": [1, 2],
            "fps": 30.0}
    f = poseinput.PoseInput(spec).features(joints)
    assert f.shape == (T, J * 3 * 3)
    vel1 = f[:, J * 3:2 * J * 3].reshape(T, J, 3)
    vel2 = f[:, 2 * J * 3:].reshape(T, J, 3)
    np.testing.assert_allclose(vel1[0], 0.0)                  # the first frame reads as at rest
    np.testing.assert_allclose(vel1[1:, :, 1], 3.0, atol=1e-5)  # 0.1 m/frame * 30 fps
    np.testing.assert_allclose(vel2[2:, :, 1], 3.0, atol=1e-5)
    # Seen from a root turned by 90 degrees, the same motion is along the root's -X.
    q = _yaw(np.pi / 2)
    f2 = poseinput.PoseInput(spec).features(quat.rotate(q, joints))
    np.testing.assert_allclose(f2, f, atol=1e-5)


def test_split_is_per_sequence_seeded_and_about_80_20():
    a = protocol.sequence_split([("walk", 100), ("run", 41)], seed=3)
    b = protocol.sequence_split([("walk", 100), ("run", 41)], seed=3)
    c = protocol.sequence_split([("walk", 100), ("run", 41)], seed=4)
    assert a == b and a != c
    for name, T in (("walk", 100), ("run", 41)):
        tr, va = set(a[name]["train"]), set(a[name]["val"])
        assert not tr & va and tr | va == set(range(T))
        assert abs(len(va) - 0.2 * T) <= 1


def test_pca_is_orthonormal_and_reconstructs_low_rank_data():
    rng = np.random.default_rng(0)
    Y = rng.normal(size=(40, 5)) @ rng.normal(size=(5, 90)) + rng.normal(size=90)
    mean, comps, sigma, total = training.fit_pca(Y, 8)
    np.testing.assert_allclose(comps @ comps.T, np.eye(len(comps)), atol=1e-9)
    rec = mean + ((Y - mean) @ comps[:5].T) @ comps[:5]
    np.testing.assert_allclose(rec, Y, atol=1e-8)
    assert np.all(np.diff(sigma[:5]) <= 1e-12) and sigma[5:].max() < 1e-6 * sigma[0]


# -- ONNX export ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("variant", ["deep4d+", "paper"])
def test_onnx_parts_match_torch(variant, tmp_path):
    import onnxruntime as ort
    cfg = {"variant": variant, "in_dim": 30, "latent_dim": 128, "num_vertices": 50, "enc_hidden": [32, 16],
           "dec_hidden": [16, 32], "decoder": "pca" if variant == "deep4d+" else "vertices",
           "skip": variant == "deep4d+", "enc_skip": variant == "deep4d+", "pca_k": 12}
    m = random_model(cfg, seed=1)
    with torch.no_grad():
        m.in_mean.normal_()
        m.in_std.uniform_(0.5, 2.0)
        m.out_mean.normal_()
    x = np.random.default_rng(0).normal(size=(7, 30)).astype(np.float32)
    enc, dec = encoder_onnx(m), decoder_onnx(m)
    assert enc.opset_import[0].version >= 17 and dec.opset_import[0].version >= 17
    assert dec.graph.input[0].type.tensor_type.shape.dim[0].dim_param == "N"     # dynamic batch
    se = ort.InferenceSession(enc.SerializeToString(), providers=["CPUExecutionProvider"])
    sd = ort.InferenceSession(dec.SerializeToString(), providers=["CPUExecutionProvider"])
    mu, lv = se.run(["mu", "logvar"], {"pose": x})
    with torch.no_grad():
        mu_t, lv_t = m.encode(torch.as_tensor(x))
        v_t = m.decode(mu_t).numpy().reshape(7, 50, 3)
    np.testing.assert_allclose(mu, mu_t.numpy(), atol=1e-5)
    np.testing.assert_allclose(lv, lv_t.numpy(), atol=1e-5)
    np.testing.assert_allclose(sd.run(["vertices"], {"latent": mu})[0], v_t, atol=1e-5)


# -- the model folder ---------------------------------------------------------------------------------------

def test_model_folder_reads_latents_and_matches_its_capture(quick_model, tiny):
    model = mf.ModelFolder.open(quick_model)
    assert model.manifest["format"] == "deep4d-model" and model.latent_dim == 128
    for s in tiny.sequences:
        code, pos, rot = model.latents(s.name)
        mu = model.mu(s.name)
        assert mu.shape == (s.frames, 128) and pos.shape == (s.frames, 3) and rot.shape == (s.frames, 4)
        assert code.shape == (s.frames, model.code_dim) and np.array_equal(code[:, :128], mu)
        assert code.nbytes / s.frames <= 2048      # a frame's code, against 44 KB of mesh
        np.testing.assert_allclose(pos, np.asarray(tiny.joints(s.name))[:, 0], atol=1e-6)
    model.check_capture(tiny)
    with pytest.raises(Deep4DError, match="no sequence named 'dance'"):
        model.latents("dance")


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_model_folder_errors(quick_model, tmp_path):
    with pytest.raises(Deep4DError, match="model folder not found"):
        mf.ModelFolder.open(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(Deep4DError, match="not a Deep4D model"):
        mf.ModelFolder.open(tmp_path / "empty")

    newer = _copy(quick_model, tmp_path / "newer")
    m = json.loads((newer / "model.json").read_text())
    m["version"] = 2
    (newer / "model.json").write_text(json.dumps(m))
    with pytest.raises(Deep4DError) as e:
        mf.ModelFolder.open(newer)
    assert str(e.value) == ("model.json: model schema version 2 is newer than this Deep4D understands (1); "
                            "update the add-on")

    bad_json = _copy(quick_model, tmp_path / "bad_json")
    (bad_json / "model.json").write_text("{not json")
    with pytest.raises(Deep4DError, match="unreadable JSON"):
        mf.ModelFolder.open(bad_json)

    no_dec = _copy(quick_model, tmp_path / "no_dec")
    (no_dec / "shape_decoder.onnx").unlink()
    with pytest.raises(Deep4DError, match="shape_decoder.onnx: missing"):
        mf.ModelFolder.open(no_dec)

    bad_lat = _copy(quick_model, tmp_path / "bad_lat")
    with np.load(bad_lat / "latents.npz") as z:
        d = {k: z[k] for k in z.files}
    first = json.loads((bad_lat / "model.json").read_text())["capture"]["sequences"][0]["name"]
    d[f"{first}.mu"] = d[f"{first}.mu"][:, :64].copy()
    np.savez(bad_lat / "latents.npz", **d)
    with pytest.raises(Deep4DError, match=rf"'{first}.mu' has shape \({len(d[f'{first}.mu'])}, 64\)"):
        mf.ModelFolder.open(bad_lat)


def test_corrupted_onnx_names_the_file(quick_model, tmp_path):
    broken = _copy(quick_model, tmp_path / "broken")
    (broken / "shape_decoder.onnx").write_bytes(b"\x08\x07garbage" * 100)
    model = mf.ModelFolder.open(broken)
    with pytest.raises(Deep4DError, match=r"shape_decoder.onnx: corrupted"):
        ShapeDecoder(model)
    ShapeEncoder(model)            # the other part is fine


def test_decoder_reuses_buffers_and_decodes_batches(quick_model, tiny):
    model = mf.ModelFolder.open(quick_model)
    dec = ShapeDecoder(model)
    mu, pos, rot = model.latents(tiny.sequences[0].name)
    a = dec.decode(mu[0])
    a_copy = a.copy()
    b = dec.decode(mu[1])
    assert a.shape == (tiny.num_vertices, 3) and a.dtype == np.float32
    assert np.shares_memory(a, b) and not np.allclose(a_copy, b)     # the same buffer, overwritten
    batch = dec.decode(mu[:5])
    np.testing.assert_allclose(batch[1], b, atol=1e-6)
    np.testing.assert_allclose(batch[0], a_copy, atol=1e-6)
    out = np.zeros((tiny.num_vertices, 3), dtype=np.float32)
    assert dec.decode(mu[0], out=out) is out
    np.testing.assert_allclose(out, a_copy, atol=1e-6)
    with pytest.raises(Deep4DError, match="latent has shape"):
        dec.decode(np.zeros(64, dtype=np.float32))
    # The encoder reproduces the baked latents from the captured poses.
    enc = ShapeEncoder(model)
    first = tiny.sequences[0].name
    mu2, pos2, rot2 = enc.encode_motion(np.asarray(tiny.joints(first)), np.asarray(tiny.rotations(first)))
    np.testing.assert_allclose(mu2, mu, atol=1e-4)
    np.testing.assert_allclose(pos2, pos, atol=1e-6)
    world = dec.decode_world(mu[2], pos[2], rot[2])
    err = np.sqrt(((world - np.asarray(tiny.vertices(tiny.sequences[0].name)[2])) ** 2).sum(axis=1)).mean()
    assert err < 0.2                                          # placed on the character, not at the origin


def test_check_capture_names_the_mismatch(quick_model, tiny, tmp_path):
    model = mf.ModelFolder.open(quick_model)
    bad = json.loads((quick_model / "model.json").read_text())
    bad["capture"]["vertices"] = 4102
    (tmp_path / "m").mkdir()
    other = mf.ModelFolder(tmp_path / "m", bad)
    with pytest.raises(Deep4DError) as e:
        other.check_capture(tiny)
    assert f"model trained on 4,102 vertices, capture has {tiny.num_vertices:,}" in str(e.value)
    bad = json.loads((quick_model / "model.json").read_text())
    bad["capture"]["joint_names"][3] = "Chest"
    with pytest.raises(Deep4DError, match="joints"):
        mf.ModelFolder(tmp_path / "m", bad).check_capture(tiny)
    model.check_capture(tiny)


# -- metrics and baselines -----------------------------------------------------------------------------------

def test_hausdorff_is_exact():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(300, 3))
    table = spatial.neighbour_table(ref, k=6)
    for scale in (0.001, 0.05, 1.0):
        a = ref + rng.normal(scale=scale, size=ref.shape)
        b = ref + rng.normal(scale=scale, size=ref.shape)
        b[17] += 3.0                                        # an outlier on one side
        assert metrics.hausdorff(a, b, table) == pytest.approx(metrics.hausdorff_bruteforce(a, b), rel=1e-9)


def test_error_stats():
    rng = np.random.default_rng(1)
    truth = rng.normal(size=(4, 20, 3))
    pred = truth + rng.normal(scale=0.01, size=truth.shape)
    st = metrics.ErrorStats(spatial.neighbour_table(truth[0]))
    st.add(pred[:2], truth[:2])
    st.add(pred[2:], truth[2:])
    r = st.result()
    e = np.sqrt(((pred - truth) ** 2).sum(axis=2))
    assert r["frames"] == 4
    assert r["mesh_rmse"] == pytest.approx(np.sqrt((e ** 2).mean()))
    assert r["mesh_std"] == pytest.approx(e.std())
    assert r["mesh_hausdorff"] == pytest.approx(np.mean([metrics.hausdorff_bruteforce(p, t)
                                                         for p, t in zip(pred, truth)]))


def test_ridge_cv_matches_explicit_cross_validation():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(60, 8))
    Y = X @ rng.normal(size=(8, 5)) + 0.3 * rng.normal(size=(60, 5)) + 2.0
    grid = np.logspace(-4, 2, 7)
    r = RidgeCV(folds=4, grid=grid, seed=0).fit(X, Y)
    # Explicit k-fold CV with the same folds and penalties.
    Xd = RidgeCV._design(X)
    fold_of = np.random.default_rng(0).permutation(60) % 4
    scale = np.trace(X.T @ X) / X.shape[1]
    errs = []
    for lam in grid:
        e = 0.0
        for f in range(4):
            tr, va = fold_of != f, fold_of == f
            W = np.linalg.solve(Xd[tr].T @ Xd[tr] + lam * scale * np.eye(9), Xd[tr].T @ Y[tr])
            e += ((Xd[va] @ W - Y[va]) ** 2).sum()
        errs.append(e)
    assert r.lam == grid[int(np.argmin(errs))]
    assert np.sqrt(((r.predict(X) - Y) ** 2).mean()) < 0.3        # the noise level


def test_model_module_is_the_only_torch_user():
    """modelfile, decoding, metrics, evaluation, appearance and onnx_prune import without torch (Blender has none)."""
    import ast
    from _support import ROOT
    for name in ("model/modelfile", "model/checksums", "model/poseinput", "model/protocol", "model/decoding",
                 "evaluation/metrics", "evaluation/evaluate", "evaluation/matching", "evaluation/sequences",
                 "evaluation/trainingset", "evaluation/baselines", "evaluation/textures", "io/textures",
                 "model/onnx_prune"):
        tree = ast.parse((ROOT / "deep4d_addon" / f"{name}.py").read_text())
        mods = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        mods |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module
                 and n.level == 0}
        assert "torch" not in mods and "onnx" not in mods, name
