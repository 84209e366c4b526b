"""Plain-float quaternions (deep4d_addon.rig.quatf) against their numpy twins (deep4d_addon.rig.quat), and the
one-frame forward kinematics built on them."""
import numpy as np
import pytest

from deep4d_addon.rig import quat, quatf
from deep4d_addon.rig.retarget import _frame
from deep4d_addon.rig.skeleton import FrameKinematics, Motion, Skeleton, forward_kinematics

RNG = np.random.default_rng(7)


def _q(n):
    return quat.normalize(RNG.normal(size=(n, 4)))


def test_products_rotations_and_conjugates():
    for a, b, v in zip(_q(200), _q(200), RNG.normal(size=(200, 3))):
        np.testing.assert_allclose(quatf.mul(a, b), quat.multiply(a, b), atol=1e-15)
        np.testing.assert_allclose(quatf.rotate(a, v), quat.rotate(a, v), atol=1e-15)
        np.testing.assert_allclose(quatf.conj(a), quat.conjugate(a), atol=0)
        np.testing.assert_allclose(quatf.normalize(3.0 * a), quat.normalize(3.0 * a), atol=1e-15)
        np.testing.assert_allclose(quatf.cross(v, a[1:]), np.cross(v, a[1:]), atol=1e-15)
    assert quatf.normalize((0.0, 0.0, 0.0, 0.0)) == (0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("kind", ["general", "opposite", "opposite along x", "same", "zero"])
def test_between(kind):
    a = RNG.normal(size=(50, 3))
    b = {"general": RNG.normal(size=(50, 3)), "opposite": -2.0 * a, "same": 0.5 * a, "zero": 0.0 * a,
         "opposite along x": None}[kind]
    if b is None:
        a = np.tile([[3.0, 0.0, 0.0]], (50, 1)) * RNG.uniform(0.5, 2.0, size=(50, 1))
        b = -a
    for x, y in zip(a, b):
        q = quatf.between(x, y)
        np.testing.assert_allclose(q, quat.between(x, y), atol=1e-12)
        if kind != "zero":
            np.testing.assert_allclose(quatf.rotate(q, x / np.linalg.norm(x)), y / np.linalg.norm(y), atol=1e-9)


def test_from_matrix_takes_every_branch_as_numpy_does():
    mats = quat.to_matrix(_q(400))
    branches = set()
    for m in mats:
        tr = np.trace(m)
        branches.add(int(np.argmax([tr, m[0, 0], m[1, 1], m[2, 2]])))
        q = quatf.from_matrix(m.tolist())
        np.testing.assert_allclose(q, quat.from_matrix(m), atol=1e-12)
        assert q[0] >= 0
    assert branches == {0, 1, 2, 3}
    for angle, axis in ((np.pi, [1, 0, 0]), (np.pi, [0, 1, 0]), (np.pi, [0, 0, 1]), (0.0, [1, 0, 0])):
        m = quat.to_matrix(quat.from_axis_angle(np.array(axis, float), angle))
        np.testing.assert_allclose(quatf.from_matrix(m.tolist()), quat.from_matrix(m), atol=1e-12)


def test_frames_and_their_product():
    for p, a, p2, a2 in zip(*(RNG.normal(size=(4, 100, 3)))):
        f, n = quatf.frame(p, a)
        want, wn = _frame(p, a)
        np.testing.assert_allclose(np.array(f).T, want, atol=1e-14)
        assert n == pytest.approx(float(wn), abs=1e-14)
        g, _ = quatf.frame(p2, a2)
        np.testing.assert_allclose(quatf.columns_product(f, g), want @ _frame(p2, a2)[0].T, atol=1e-14)
    f, n = quatf.frame((0.0, 0.0, 1.0), (0.0, 0.0, 2.0))          # across along primary: no frame
    assert n == 0.0


def _chain(J=9):
    parents = [-1, 0, 1, 2, 1, 4, 0, 6, 7][:J]
    return Skeleton([f"j{i}" for i in range(J)], parents, RNG.normal(size=(J, 3)))


def test_one_frame_forward_kinematics():
    sk = _chain()
    T = 12
    mo = Motion(RNG.normal(size=(T, 3)), quat.normalize(RNG.normal(size=(T, sk.num_joints, 4))), 30.0)
    P, W = forward_kinematics(sk, mo)
    fk = FrameKinematics(sk)
    for t in range(T):
        pos, rot = fk(mo.root_positions[t], mo.local_rotations[t])
        np.testing.assert_allclose(pos, P[t], atol=1e-13)
        np.testing.assert_allclose(rot, W[t], atol=1e-13)
    # Only the joints asked for and their ancestors: 3 -> 2 -> 1 -> 0 and 7 -> 6 -> 0.
    pos, rot = FrameKinematics(sk, [3, 7])(mo.root_positions[0], mo.local_rotations[0])
    assert [j for j, p in enumerate(pos) if p is not None] == [0, 1, 2, 3, 6, 7]
    assert rot[4] is None and rot[8] is None
    np.testing.assert_allclose(pos[7], P[0, 7], atol=1e-13)
