"""Quaternions and 3-vectors one at a time, as tuples of Python floats.

The same formulas as :mod:`.quat` (``w, x, y, z``, ``rotate(q, v) = q v q*``), for paths that handle a single
frame: the live mocap drive retargets one pose at each scene frame, where a numpy call's fixed cost (a few
microseconds) is larger than the 16 products of a quaternion product, and a skeleton's hierarchy is walked
one joint at a time anyway.  ``tests/test_quatf.py`` holds each function to its numpy twin within 1e-12.
"""
from __future__ import annotations

import math

IDENTITY = (1.0, 0.0, 0.0, 0.0)


def mul(a, b):
    """Hamilton product ``a * b`` (apply ``b`` first)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def conj(q):
    return (q[0], -q[1], -q[2], -q[3])


def normalize(q):
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if n == 0.0:
        return tuple(q)
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def norm(v):
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def scale(s, v):
    return (s * v[0], s * v[1], s * v[2])


def rotate(q, v):
    w, ux, uy, uz = q
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (uy * vz - uz * vy), 2.0 * (uz * vx - ux * vz), 2.0 * (ux * vy - uy * vx)
    return (vx + w * tx + (uy * tz - uz * ty),
            vy + w * ty + (uz * tx - ux * tz),
            vz + w * tz + (ux * ty - uy * tx))


def _unit(v):
    n = max(norm(v), 1e-12)
    return (v[0] / n, v[1] / n, v[2] / n)


def between(a, b):
    """Shortest-arc rotation taking direction ``a`` onto direction ``b``."""
    a, b = _unit(a), _unit(b)
    d = dot(a, b)
    if d < -1.0 + 1e-9:                     # opposite: 180 degrees about an axis perpendicular to a
        perp = cross(a, (1.0, 0.0, 0.0))
        if norm(perp) < 1e-6:
            perp = cross(a, (0.0, 1.0, 0.0))
        return normalize((0.0,) + perp)
    c = cross(a, b)
    return normalize((1.0 + d, c[0], c[1], c[2]))


def frame(primary, across):
    """Columns (e1, e2, e3) of the orthonormal frame :func:`..retarget._frame` builds, and the length of
    ``across`` made orthogonal to ``primary`` (before it was normalised)."""
    e1 = _unit(primary)
    k = dot(across, e1)
    a = (across[0] - k * e1[0], across[1] - k * e1[1], across[2] - k * e1[2])
    n = norm(a)
    m = max(n, 1e-12)
    e2 = (a[0] / m, a[1] / m, a[2] / m)
    return (e1, e2, cross(e1, e2)), n


def from_matrix(m):
    """A rotation matrix (rows) to a quaternion with w >= 0, choosing the candidate as :func:`.quat.from_matrix`."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m
    tr = m00 + m11 + m22
    diag = (tr, m00, m11, m22)
    best = 0
    for i in (1, 2, 3):
        if diag[i] > diag[best]:
            best = i
    if best == 0:
        q = (1 + tr, m21 - m12, m02 - m20, m10 - m01)
    elif best == 1:
        q = (m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20)
    elif best == 2:
        q = (m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21)
    else:
        q = (m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22)
    q = normalize(q)
    return q if q[0] >= 0 else (-q[0], -q[1], -q[2], -q[3])


def columns_product(f, g):
    """``F @ G^T`` of two frames given as their columns: rows of the matrix, for :func:`from_matrix`."""
    return tuple(tuple(f[0][i] * g[0][j] + f[1][i] * g[1][j] + f[2][i] * g[2][j] for j in range(3))
                 for i in range(3))
