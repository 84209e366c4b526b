"""Classic linear blend skinning (convex weights over a vertex's nearest joints, one rest shape) and the surface
stretch figure: pinned on cases with a known answer."""
import math

import numpy as np
import pytest

from deep4d_addon.rig import classic_lbs, quat
from deep4d_addon.geometry import surface


def _chain(T, rng, joints=4, bone=0.3):
    """A chain of ``joints`` joints with random world rotations per frame: (T, J, 4), (T, J, 3)."""
    axis = rng.normal(size=(T, joints, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = rng.uniform(-1.2, 1.2, size=(T, joints, 1))
    q = np.concatenate([np.cos(angle / 2), np.sin(angle / 2) * axis], axis=-1)
    q[0] = quat.identity((joints,))          # frame 0 is the rest pose: the chain straight up
    R = quat.to_matrix(q)
    p = np.zeros((T, joints, 3))
    p[:, 0] = rng.normal(size=(T, 3)) * 0.2
    for j in range(1, joints):
        p[:, j] = p[:, j - 1] + R[:, j - 1] @ np.array([0.0, 0.0, bone])
    return q, p


def _skinned(rng, k_true, T=90, V=240):
    """A capture made by exact convex LBS from a known rig (rest = frame 0) with ``k_true`` joints a vertex."""
    q, p = _chain(T, rng)
    t = rng.uniform(0, 1, size=V) * 0.9
    rest = np.stack([rng.normal(size=V) * 0.05, rng.normal(size=V) * 0.05, t], axis=1)
    support = classic_lbs.nearest_joints(rest, p[0], k_true)
    w = rng.uniform(0.2, 1.0, size=support.shape)
    w /= w.sum(axis=1, keepdims=True)
    rig = classic_lbs.ClassicLbs(w, support, rest, q[0], p[0], 0)
    return q, p, rig.predict(q, p), rig


def test_a_capture_skinned_by_a_known_convex_rig_is_recovered_on_motion_it_never_saw():
    rng = np.random.default_rng(3)
    q, p, verts, truth = _skinned(rng, k_true=2)
    seq = np.repeat(["a", "b", "c"], 30)
    rig = classic_lbs.choose_classic_lbs(q[:60], p[:60], verts[:60], seq[:60])
    held = rig.predict(q[60:], p[60:])                       # sequence "c": never fitted on
    assert math.sqrt(((held - verts[60:]) ** 2).sum(-1).mean()) < 1e-6
    assert rig.k == 2 and np.array_equal(rig.support, truth.support)
    assert np.abs(rig.weights - truth.weights).max() < 1e-6
    assert (rig.weights >= 0).all() and np.allclose(rig.weights.sum(axis=1), 1.0)
    # The coefficient form (what eval's LbsModel and the corrective base use) is the same rig.
    assert np.abs(rig.model().predict(q, p) - rig.predict(q, p)).max() < 1e-9


@pytest.mark.parametrize("k_true", [1, 3])
def test_k_is_chosen_by_holding_out_training_motions(k_true):
    rng = np.random.default_rng(k_true)
    q, p, verts, _ = _skinned(rng, k_true=k_true)
    rig = classic_lbs.choose_classic_lbs(q, p, verts, np.repeat(["walk", "run", "jump"], 30))
    assert rig.cv["held_out"] == "sequence" and rig.cv["folds"] == 3
    assert rig.k == k_true, rig.cv
    if k_true > 1:      # too few joints cannot reproduce the held-out motions
        assert rig.cv["rmse_by_k"]["1"] > 1e-3 > rig.cv["rmse_by_k"][str(k_true)]


def test_weights_stay_convex_where_a_free_fit_would_not():
    rng = np.random.default_rng(5)
    q, p, verts, _ = _skinned(rng, k_true=2)
    noisy = verts + rng.normal(size=verts.shape) * 0.02           # cloth-like motion no rig reproduces
    rig = classic_lbs.fit_classic_lbs(q, p, noisy, k=4)
    assert (rig.weights >= 0).all() and np.allclose(rig.weights.sum(axis=1), 1.0, atol=1e-9)
    # The exact optimum: no feasible move along the simplex lowers any vertex's error (random moves tried).
    def sse(w):
        other = classic_lbs.ClassicLbs(w, rig.support, rig.rest, rig.rest_rotations, rig.rest_joints, 0)
        return ((other.predict(q, p) - noisy) ** 2).sum(axis=(0, 2))
    base = sse(rig.weights)
    for _ in range(20):
        other = classic_lbs.project_simplex(rig.weights + rng.normal(size=rig.weights.shape) * 0.01)
        assert (sse(other) >= base - 1e-9 * base).all()


def test_stretch_on_a_hand_made_square():
    # Two triangles: a unit square with one diagonal.  Edges (sorted): 0-1, 0-2, 0-3, 1-2, 2-3.
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)
    edges = surface.mesh_edges(np.array([[0, 1, 2], [0, 2, 3]]))
    assert edges.tolist() == [[0, 1], [0, 2], [0, 3], [1, 2], [2, 3]]
    ref = surface.edge_lengths(square, edges)
    stretched = square * np.array([3.0, 1.0, 1.0])                # x three times as long
    collapsed = square * np.array([1.0, 0.1, 1.0])                # y a tenth: a crushed triangle
    st = surface.stretch(stretched[None], edges, ref)
    assert st["max"] == pytest.approx(math.log(3.0))
    assert st["p99"] == pytest.approx(math.log(3.0), abs=2e-4)
    assert st["over_2x"] == pytest.approx(3 / 5)         # the two horizontal edges and the diagonal (sqrt 5)
    both = surface.stretch(np.stack([square, collapsed]), edges, ref)
    assert both["max"] == pytest.approx(math.log(10.0))            # shrinking counts as much as stretching
    assert both["over_2x"] == pytest.approx(2 / 10)                # the two crushed vertical edges
    assert surface.stretch(square[None], edges, ref) == {"p99": 0.0, "p99_9": 0.0, "max": 0.0, "over_2x": 0.0}
    # The reference is each edge's mean over the frames given.
    assert surface.reference_edge_lengths(np.stack([square, stretched]), edges) == pytest.approx(
        (ref + surface.edge_lengths(stretched, edges)) / 2)


def test_the_pose_gate_of_a_model_of_several_motions_is_shut_where_a_held_out_motion_sits():
    from deep4d_addon.model import shapebase
    # Two motions on a line of poses: a at 0..0.09 m, b at 0.5..0.59 m (one joint, so distance = offset).
    table = np.zeros((20, 1, 3))
    table[:, 0, 0] = np.r_[np.arange(10) * 0.01, 0.5 + np.arange(10) * 0.01]
    labels = np.repeat([0, 1], 10)
    cross = shapebase.held_out_motion_distance(table, labels)
    assert cross[:10] == pytest.approx(0.5 - np.arange(10) * 0.01)       # to b's first pose
    assert cross[10:] == pytest.approx(0.41 + np.arange(10) * 0.01)      # to a's last pose
    loo = shapebase.leave_one_out_distance(table)
    cands, cap = shapebase.held_out_motion_candidates(loo, cross)
    assert cap == pytest.approx(np.quantile(cross, shapebase.HELD_OUT_QUANTILE))
    assert {"scale": 0.0, "width": None} in cands and len(cands) >= 3
    for c in cands:
        assert shapebase.gate(np.array([cap, 10 * cap]), c).max() <= 0.012



def test_textures_of_poses_far_from_the_capture_fall_back_to_the_nearest_captured_latents():
    from deep4d_addon.model.decoding import PoseSpace
    # Two joints; training poses along x, each with its own latent.  The gate falls off from 0.1 m to 0 by 0.4 m.
    poses = np.zeros((5, 6))
    poses[:, 0] = np.arange(5) * 0.05
    latents = np.eye(5, 8, dtype=np.float32)
    space = PoseSpace(poses, latents, k=2, gate={"scale": 1.0, "start": 0.1, "width": 0.1}, latent_dim=8,
                      code_dim=8 + 6, joints=2)
    codes = np.zeros((3, 14))
    codes[:, 8:] = poses[[1, 1, 1]]
    codes[1, 8] += 1.0             # 1 m along x from pose 4 in one joint: RMS distance 0.8 / sqrt(2) from pose 4
    codes[2, 8 + 3] = 0.3          # the second joint 0.3 m from every pose: RMS 0.212 from pose 1
    g, near = space.blend(codes)
    assert g[0] == 1.0 and np.argmax(near[0]) == 1                  # a captured pose: the gate is open
    assert g[1] == 0.0                                              # far away: the texture is the blend only
    assert set(np.flatnonzero(near[1] > 1e-6)) == {3, 4}             # of its two nearest captured frames
    assert near[1][4] > near[1][3] and near[1].sum() == pytest.approx(1.0)
    d = math.sqrt(0.3 ** 2 / 2)
    assert g[2] == pytest.approx(math.exp(-0.5 * ((d - 0.1) / 0.1) ** 2))
