"""bench/bench_local_corrective.py on made-up frames: a group reads only its vertices' nearest joints, a joint
outside them moves none of its vertices, and the held-out-motion choice keeps a corrective that carries over
from one motion to another and drops one that does not."""
import numpy as np

import bench_local_corrective as bl  # bench/ is on sys.path (conftest), as when the bench runs itself


def _joints():
    return np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]])


def test_groups_read_their_vertices_nearest_joints():
    verts = np.array([[0.1, 0.0, 0.0], [0.6, 0.0, 0.0], [2.9, 0.0, 0.0]])
    group, reads = bl.vertex_groups(verts, _joints(), 2)
    assert list(group) == [0, 1, 3]
    assert list(reads[0]) == [0, 1] and list(reads[1]) == [0, 1] and list(reads[3]) == [2, 3]
    _, every = bl.vertex_groups(verts, _joints(), 0)
    assert all(list(j) == [0, 1, 2, 3] for j in every.values())


def _motion(rng, T, J, V, W):
    p = rng.normal(size=(T, J, 3))
    res = np.einsum("tjk,jkv->tv", p, W).reshape(T, V, 3)
    return bl.Frames(p.reshape(T, -1), np.tile([1.0, 0, 0, 0], (T, J)), res)


def test_a_far_joint_moves_no_vertex_of_a_local_group():
    rng = np.random.default_rng(0)
    J, V = 4, 3
    W = rng.normal(size=(J, 3, 3 * V)) * 0.1
    train = {m: _motion(rng, 60, J, V, W) for m in ("a", "b", "c")}
    verts = np.array([[0.1, 0.0, 0.0], [0.6, 0.0, 0.0], [2.9, 0.0, 0.0]])
    groups = bl.vertex_groups(verts, _joints(), 2)
    novel = {"n": _motion(rng, 10, J, V, W)}
    left, choices = bl.probe(train, novel, J, "pos", "ridge", groups)
    assert choices[0] != "base"
    moved = bl.Frames(novel["n"].features.copy(), novel["n"].code, novel["n"].residual)
    moved.features[:, 3 * 3:3 * 4] += 5.0                 # joint 3: outside what vertices 0 and 1 read
    left2, _ = bl.probe(train, {"n": moved}, J, "pos", "ridge", groups)
    np.testing.assert_array_equal(left2["n"][:, :2], left["n"][:, :2])
    assert not np.allclose(left2["n"][:, 2], left["n"][:, 2])


def test_held_out_motions_choose_the_base_when_nothing_carries_over():
    rng = np.random.default_rng(1)
    X = {m: rng.normal(size=(50, 6)) for m in "abc"}
    linear = {m: x[:, :2] for m, x in X.items()}
    # a different answer in every motion: what two motions show is wrong for the third
    noise = {m: c + 0.1 * rng.normal(size=(50, 2)) for m, c in zip("abc", (1.0, -1.0, 0.0))}
    choice, predict = bl.fit("ridge", X, linear)
    assert choice is not None and np.abs(predict(X["a"]) - linear["a"]).max() < 0.05
    assert bl.fit("ridge", X, noise) == (None, None)
    assert bl.fit("knn", X, noise) == (None, None)
