"""The fitted LBS baseline reproduces exact linear blend skinning, on training and held-out frames."""
import numpy as np
import pytest

from deep4d_addon.geometry.spatial import rmse
from deep4d_addon.rig import lbs, quat
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.rig.skeleton import Motion, Skeleton, forward_kinematics


def _random_rig(rng, J=9, T=150):
    parents = [-1] + [int(rng.integers(0, j)) for j in range(1, J)]
    offsets = rng.normal(0.0, 0.25, (J, 3))
    skel = Skeleton([f"j{j}" for j in range(J)], parents, offsets)
    t = np.arange(T) / 30.0
    axes = rng.normal(size=(J, 3))
    freq = rng.uniform(0.2, 1.5, J)
    phase = rng.uniform(0, 2 * np.pi, J)
    amp = rng.uniform(0.3, 1.4, J)
    ang = amp[None] * np.sin(2 * np.pi * freq[None] * t[:, None] + phase[None])
    local = quat.from_axis_angle(np.broadcast_to(axes, (T, J, 3)), ang)
    # A second, differently paced turn so the rotations explore all axes.
    axes2 = rng.normal(size=(J, 3))
    local = quat.multiply(local, quat.from_axis_angle(np.broadcast_to(axes2, (T, J, 3)),
                                                      0.8 * np.cos(1.7 * t[:, None] + phase[None])))
    root = np.stack([np.sin(0.7 * t), 0.5 * t, 1.0 + 0.1 * np.sin(3 * t)], axis=1)
    pos, rot = forward_kinematics(skel, Motion(root, local, 30.0))
    return pos, rot


def _exact_lbs(rng, pos, rot, V=300):
    T, J = pos.shape[:2]
    rest = rng.normal(0.0, 0.3, (V, J, 3))                 # per-bone rest position of every vertex
    w = rng.uniform(0.0, 1.0, (V, J)) ** 3
    w[rng.uniform(size=(V, J)) < 0.5] = 0.0
    w[np.arange(V), rng.integers(0, J, V)] += 0.5
    w /= w.sum(axis=1, keepdims=True)
    R = quat.to_matrix(rot)                                # (T, J, 3, 3)
    return np.einsum("vj,tjab,vjb->tva", w, R, rest) + np.einsum("vj,tja->tva", w, pos)


def test_fit_is_exact_on_exact_lbs_data_and_on_held_out_frames():
    rng = np.random.default_rng(7)
    pos, rot = _random_rig(rng)
    verts = _exact_lbs(rng, pos, rot)
    train, test = slice(0, 100), slice(100, None)
    model = lbs.fit_lbs(rot[train], pos[train], verts[train])
    fit = rmse(model.predict(rot[train], pos[train]), verts[train])
    held = rmse(model.predict(rot[test], pos[test]), verts[test])
    print(f"exact LBS: training RMSE {fit:.2e} m, held-out RMSE {held:.2e} m")
    assert fit < 1e-6
    assert held < 1e-6
    assert model.coefficients.shape == (4 * pos.shape[1], verts.shape[1])


def test_chunked_accumulation_and_memmap_input_agree(tmp_path, monkeypatch):
    rng = np.random.default_rng(3)
    pos, rot = _random_rig(rng, J=6, T=90)
    verts = _exact_lbs(rng, pos, rot, V=120)
    verts = verts + rng.normal(0.0, 0.01, verts.shape)     # noisy: the fit is now a true least squares
    whole = lbs.fit_lbs(rot, pos, verts)
    path = tmp_path / "v.npy"
    np.save(path, verts.astype(np.float32))
    mm = np.load(path, mmap_mode="r")
    monkeypatch.setattr(lbs, "_CHUNK_VALUES", 1000)        # a few frames per chunk
    chunked = lbs.fit_lbs(rot, pos, mm)
    a = whole.predict(rot, pos)
    b = chunked.predict(rot, pos)
    assert rmse(a, b) < 1e-5                           # float32 storage is the only difference
    per_vertex = chunked.residual(rot, pos, mm)
    assert per_vertex.shape == (120,)
    assert abs(np.sqrt(np.mean(per_vertex ** 2)) - rmse(b, mm)) < 1e-9
    # the noise cannot be explained by skinning
    assert 0.005 < rmse(b, verts) < 0.02


def test_rmse_is_the_rms_of_euclidean_distances():
    a = np.zeros((2, 3, 3))
    b = np.zeros((2, 3, 3))
    b[..., 0] = 3.0
    b[..., 1] = 4.0
    assert rmse(a, b) == pytest.approx(5.0)
    assert np.allclose(lbs.per_vertex_rmse(a, b), 5.0)


def test_bad_shapes_raise_deep4d_errors():
    rot = np.tile(np.array([1.0, 0, 0, 0]), (4, 2, 1))
    pos = np.zeros((4, 2, 3))
    with pytest.raises(Deep4DError, match="vertices"):
        lbs.fit_lbs(rot, pos, np.zeros((5, 10, 3)))
    with pytest.raises(Deep4DError, match="joint_positions"):
        lbs.fit_lbs(rot, np.zeros((4, 3, 3)), np.zeros((4, 10, 3)))
    with pytest.raises(Deep4DError, match="NaN"):
        bad = np.zeros((4, 10, 3))
        bad[1, 2, 0] = np.nan
        lbs.fit_lbs(rot, pos, bad)
    with pytest.raises(Deep4DError):
        rmse(np.zeros((2, 3)), np.zeros((3, 3)))
