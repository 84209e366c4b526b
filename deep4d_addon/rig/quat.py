"""Quaternion maths on numpy arrays.

Quaternions are ``(..., 4)`` float arrays ordered ``w, x, y, z`` (Blender's order), unit length, acting on
column vectors: ``rotate(q, v) = q v q*``.  Everything broadcasts over leading axes so whole sequences of
joint rotations are processed at once.
"""
from __future__ import annotations

import numpy as np

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def identity(shape=()) -> np.ndarray:
    q = np.zeros(tuple(shape) + (4,))
    q[..., 0] = 1.0
    return q


def normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    n = np.sqrt(np.add.reduce(q * q, axis=-1, keepdims=True))      # np.linalg.norm's sum, without its overhead
    return q / np.where(n == 0.0, 1.0, n)


def conjugate(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


# The Hamilton product as a matrix: a * b == _LEFT(a) @ b, _LEFT(a)[i, j] = a[_L_INDEX[i, j]] * _L_SIGN[i, j].
_L_INDEX = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
_L_SIGN = np.array([[1.0, -1.0, -1.0, -1.0], [1.0, 1.0, -1.0, 1.0], [1.0, 1.0, 1.0, -1.0],
                    [1.0, -1.0, 1.0, 1.0]])
_SMALL = 64             # quaternions: at most this many, the matrix form (3 numpy calls instead of ~20)


def multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.size <= 4 * _SMALL and b.size <= 4 * _SMALL:
        # Small arrays (the live mocap drive retargets one frame per scene frame, joint level by level):
        # per-call overhead is the cost, so one gather, one product and one matmul.  The sums are the same
        # four products added in another order (equal to ~1e-16), so large arrays keep the form below.
        return (a[..., _L_INDEX] * _L_SIGN @ b[..., :, None])[..., 0]
    # Written out component by component into one array (np.stack of four new arrays took most of the time).
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(a.shape if a.shape == b.shape else np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


_C1, _C2 = np.array([1, 2, 0]), np.array([2, 0, 1])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of (..., 3) arrays: the same products and differences, as two gathers each side."""
    return a[..., _C1] * b[..., _C2] - a[..., _C2] * b[..., _C1]


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (..., 3) by quaternions ``q`` (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def from_axis_angle(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    angle = np.asarray(angle, dtype=np.float64)
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    axis = axis / np.where(n == 0.0, 1.0, n)
    half = 0.5 * angle[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


_AXES = {"X": np.array([1.0, 0.0, 0.0]), "Y": np.array([0.0, 1.0, 0.0]), "Z": np.array([0.0, 0.0, 1.0])}


def from_euler(angles: np.ndarray, order: str = "XYZ", degrees: bool = False) -> np.ndarray:
    """Intrinsic Euler rotation as used by BVH channel order.

    ``order`` lists the axes in the order the channels appear (e.g. ``"ZYX"`` for ``Zrotation Yrotation
    Xrotation``); the result is ``R = R_order[0] @ R_order[1] @ R_order[2]`` which is what BVH means.
    ``angles[..., i]`` is the angle about ``order[i]``.
    """
    angles = np.asarray(angles, dtype=np.float64)
    if degrees:
        angles = np.radians(angles)
    q = identity(angles.shape[:-1])
    for i, ax in enumerate(order.upper()):
        q = multiply(q, from_axis_angle(_AXES[ax], angles[..., i]))
    return q


def to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions to (..., 3, 3) rotation matrices."""
    q = normalize(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - z * w)
    m[..., 0, 2] = 2 * (x * z + y * w)
    m[..., 1, 0] = 2 * (x * y + z * w)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - x * w)
    m[..., 2, 0] = 2 * (x * z - y * w)
    m[..., 2, 1] = 2 * (y * z + x * w)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def from_matrix(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices to (..., 4) quaternions with w >= 0."""
    m = np.asarray(m, dtype=np.float64)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cand = np.stack([
        np.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
        np.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
        np.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
        np.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1),
    ], axis=-2)
    diag = np.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = normalize(q)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Shortest-arc rotation taking direction ``a`` onto direction ``b`` (both (..., 3))."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    d = np.sum(a * b, axis=-1, keepdims=True)
    c = _cross(a, b)
    q = np.concatenate([1.0 + d, c], axis=-1)
    # Opposite directions: rotate 180 degrees about any axis perpendicular to a.
    opposite = (d[..., 0] < -1.0 + 1e-9)
    if np.any(opposite):
        perp = np.cross(a, np.array([1.0, 0.0, 0.0]))
        small = np.linalg.norm(perp, axis=-1) < 1e-6
        perp = np.where(small[..., None], np.cross(a, np.array([0.0, 1.0, 0.0])), perp)
        q = np.where(opposite[..., None], np.concatenate([np.zeros_like(d), perp], -1), q)
    return normalize(q)


def slerp(a: np.ndarray, b: np.ndarray, t) -> np.ndarray:
    a = normalize(a)
    b = normalize(b)
    t = np.asarray(t, dtype=np.float64)[..., None]
    d = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(d < 0, -b, b)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(theta)
    lin = d > 0.9995
    wa = np.where(lin, 1.0 - t, np.sin((1.0 - t) * theta) / np.where(lin, 1.0, s))
    wb = np.where(lin, t, np.sin(t * theta) / np.where(lin, 1.0, s))
    return normalize(wa * a + wb * b)


# Blender is Z up; BVH and OBJ are conventionally Y up (forward -Z).  This rotation (+90 degrees about X)
# takes a Y-up vector to Z-up: (x, y, z) -> (x, -z, y).
Y_UP_TO_Z_UP = from_axis_angle(np.array([1.0, 0.0, 0.0]), np.pi / 2)


def y_up_to_z_up(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v)
    out = np.empty_like(v)
    out[..., 0] = v[..., 0]
    out[..., 1] = -v[..., 2]
    out[..., 2] = v[..., 1]
    return out
