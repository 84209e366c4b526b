"""The unconstrained linear-blend-skinning fit: the best any LBS can do on the frames it is fitted on.

eval reports it as ``baselines.lbs``.  It is fair on training motion and not on motion the capture never
showed: free coefficients on every joint extrapolate (0.1-0.2 m on the demo under unseen mocap).  The rig a
practitioner would build, convex weights over a vertex's nearest joints, is :mod:`deep4d_addon.rig.classic_lbs`
(``baselines.lbs_classic``).

Linear blend skinning puts vertex ``i`` at ``v_i(t) = sum_j w_ij (R_j(t) p_ij + t_j(t))`` with joint world
rotations ``R_j`` and positions ``t_j``.  Letting every weight and every per-bone rest position be free
gives the linear model

    v_i(t) = sum_j ( R_j(t) a_ij + t_j(t) b_ij ),      a_ij in R^3, b_ij in R,

which contains every LBS (any weights, any rest pose) as a special case.  Its design matrix
``[R_j(t) | t_j(t)]_j`` (3 rows per frame, 4 J columns) is the same for all vertices, so a single
least-squares solve with all vertices as right-hand sides fits the whole mesh.  Frames are accumulated
into the 4J x 4J normal equations in chunks, so the vertices may be a memory-mapped (T, V, 3) array of a
paper-scale capture (V = 10k, T = 2k) and are never copied whole.

The normal equations are rank-deficient by construction (a child joint's position is its parent's plus
the parent's rotation times a fixed offset), hence the ridge term; a few steps of iterative refinement
remove the ridge's bias from the directions the data does determine, so exact LBS data is fitted exactly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import quat
from ..core.errors import Deep4DError

__all__ = ["LbsModel", "fit_lbs", "rmse", "per_vertex_rmse"]

_CHUNK_VALUES = 4_000_000       # float64 values of vertex data handled at once


def _design(joint_rotations: np.ndarray, joint_positions: np.ndarray) -> np.ndarray:
    """(T, 3, 4J): row c of frame t holds R_j[c, :] and t_j[c] for every joint j."""
    R = quat.to_matrix(np.asarray(joint_rotations, dtype=np.float64))          # (T, J, 3, 3)
    t = np.asarray(joint_positions, dtype=np.float64)                           # (T, J, 3)
    T, J = R.shape[:2]
    A = np.empty((T, 3, J, 4))
    A[..., :3] = np.transpose(R, (0, 2, 1, 3))                                  # [t, c, j, k] = R[t, j, c, k]
    A[..., 3] = np.transpose(t, (0, 2, 1))
    return A.reshape(T, 3, 4 * J)


def _check(joint_rotations, joint_positions, vertices=None, where="fit_lbs"):
    r = np.shape(joint_rotations)
    p = np.shape(joint_positions)
    if len(r) != 3 or r[2] != 4:
        raise Deep4DError(f"{where}: joint_rotations have shape {r}, expected (T, J, 4)")
    if len(p) != 3 or p[2] != 3 or p[:2] != r[:2]:
        raise Deep4DError(f"{where}: joint_positions have shape {p}, expected {(r[0], r[1], 3)}")
    if vertices is not None:
        v = np.shape(vertices)
        if len(v) != 3 or v[2] != 3 or v[0] != r[0]:
            raise Deep4DError(f"{where}: vertices have shape {v}, expected ({r[0]}, V, 3)")


def _frame_chunk(num_vertices: int) -> int:
    return max(1, _CHUNK_VALUES // max(3 * num_vertices, 1))


@dataclass
class LbsModel:
    """Coefficients (4J, V): for joint j, rows 4j..4j+2 are ``a_ij`` and row 4j+3 is ``b_ij``."""
    coefficients: np.ndarray

    @property
    def num_joints(self) -> int:
        return self.coefficients.shape[0] // 4

    @property
    def num_vertices(self) -> int:
        return self.coefficients.shape[1]

    @property
    def weights(self) -> np.ndarray:
        """(V, J) the fitted per-joint weights b_ij (they need not sum to one)."""
        return self.coefficients[3::4].T

    def predict(self, joint_rotations, joint_positions, dtype=np.float64) -> np.ndarray:
        """Vertices (T, V, 3) for world joint rotations (T, J, 4) and positions (T, J, 3)."""
        _check(joint_rotations, joint_positions, where="LbsModel.predict")
        T, J = np.shape(joint_rotations)[:2]
        if J != self.num_joints:
            raise Deep4DError(f"LbsModel.predict: {J} joints, the model was fitted with {self.num_joints}")
        out = np.empty((T, self.num_vertices, 3), dtype=dtype)
        step = _frame_chunk(self.num_vertices)
        for s in range(0, T, step):
            out[s:s + step] = self._apply(joint_rotations[s:s + step], joint_positions[s:s + step])
        return out

    def _apply(self, joint_rotations, joint_positions) -> np.ndarray:
        A = _design(joint_rotations, joint_positions)                  # (n, 3, 4J)
        n = A.shape[0]
        return (A.reshape(3 * n, -1) @ self.coefficients).reshape(n, 3, -1).transpose(0, 2, 1)

    def residual(self, joint_rotations, joint_positions, vertices) -> np.ndarray:
        """Per-vertex RMSE (V,) in metres of the model against ``vertices`` (T, V, 3), chunked."""
        _check(joint_rotations, joint_positions, vertices, where="LbsModel.residual")
        T = np.shape(vertices)[0]
        sq = np.zeros(self.num_vertices)
        step = _frame_chunk(self.num_vertices)
        for s in range(0, T, step):
            pred = self._apply(joint_rotations[s:s + step], joint_positions[s:s + step])
            d = pred - np.asarray(vertices[s:s + step], dtype=np.float64)
            sq += np.sum(d * d, axis=(0, 2))
        return np.sqrt(sq / max(T, 1))


def fit_lbs(joint_rotations, joint_positions, vertices, ridge: float = 1e-6, refine: int = 3) -> LbsModel:
    """Least-squares fit of the free-weight, free-rest-pose LBS model to a vertex sequence.

    ``joint_rotations`` (T, J, 4) world quaternions (w, x, y, z), ``joint_positions`` (T, J, 3) world
    positions, ``vertices`` (T, V, 3) (any array-like, e.g. a memmap; read in chunks of frames).  ``ridge``
    is relative to the mean diagonal of the normal equations.
    """
    _check(joint_rotations, joint_positions, vertices)
    T, J = np.shape(joint_rotations)[:2]
    V = np.shape(vertices)[1]
    if T == 0 or V == 0:
        raise Deep4DError("fit_lbs: no frames or no vertices to fit")
    n = 4 * J
    G = np.zeros((n, n))
    B = np.zeros((n, V))
    step = _frame_chunk(V)
    for s in range(0, T, step):
        A = _design(joint_rotations[s:s + step], joint_positions[s:s + step])
        Y = np.asarray(vertices[s:s + step], dtype=np.float64)
        if not np.isfinite(Y).all():
            raise Deep4DError(f"fit_lbs: vertices hold NaN or infinite values (frames {s}..{s + len(Y) - 1})")
        A2 = A.reshape(-1, n)                                          # rows: (frame, coordinate)
        G += A2.T @ A2
        B += A2.T @ np.ascontiguousarray(Y.transpose(0, 2, 1)).reshape(-1, V)
    if not (np.isfinite(G).all() and np.isfinite(B).all()):
        raise Deep4DError("fit_lbs: joint rotations or positions hold NaN or infinite values")
    lam = float(ridge) * max(float(np.trace(G)) / n, 1e-12)
    L = np.linalg.cholesky(G + lam * np.eye(n))

    def solve(rhs):
        return np.linalg.solve(L.T, np.linalg.solve(L, rhs))
    X = solve(B)
    for _ in range(int(refine)):
        X = X + solve(B - G @ X)
    return LbsModel(X)


def rmse(a, b) -> float:
    """Root mean square of the per-point Euclidean distance between two (..., 3) arrays (metres)."""
    a_shape, b_shape = np.shape(a), np.shape(b)
    if a_shape != b_shape or not a_shape or a_shape[-1] != 3:
        raise Deep4DError(f"rmse: shapes {a_shape} and {b_shape} differ or are not (..., 3)")
    if len(a_shape) == 1:
        a, b = np.asarray(a)[None], np.asarray(b)[None]
    first = np.shape(a)[0]
    per = int(np.prod(a_shape[1:])) if len(a_shape) > 1 else 3
    step = max(1, _CHUNK_VALUES // max(per, 1))
    total, count = 0.0, 0
    for s in range(0, first, step):
        d = np.asarray(a[s:s + step], dtype=np.float64) - np.asarray(b[s:s + step], dtype=np.float64)
        total += float(np.sum(d * d))
        count += d.size // 3
    return float(np.sqrt(total / max(count, 1)))


def per_vertex_rmse(a, b) -> np.ndarray:
    """(V,) RMSE over frames of each vertex for (T, V, 3) arrays."""
    if np.shape(a) != np.shape(b) or len(np.shape(a)) != 3:
        raise Deep4DError(f"per_vertex_rmse: shapes {np.shape(a)} and {np.shape(b)} differ or are not (T, V, 3)")
    T, V = np.shape(a)[:2]
    sq = np.zeros(V)
    step = _frame_chunk(V)
    for s in range(0, T, step):
        d = np.asarray(a[s:s + step], dtype=np.float64) - np.asarray(b[s:s + step], dtype=np.float64)
        sq += np.sum(d * d, axis=(0, 2))
    return np.sqrt(sq / max(T, 1))
