"""Mesh error figures (numpy only): RMSE, spread and Hausdorff distance between decoded and captured meshes.

Definitions (all in metres), for a set of frames with vertices ``P`` (decoded) and ``Q`` (captured), same
vertex order:

* ``mesh_rmse``: ``sqrt(mean over frames and vertices of |p_v - q_v|^2)``;
* ``mesh_std``: the standard deviation of the per-vertex Euclidean errors ``|p_v - q_v|`` over the same set;
* ``mesh_hausdorff``: per frame the symmetric Hausdorff distance between the two vertex sets
  ``max(max_p min_q |p - q|, max_q min_p |p - q|)`` (no correspondence assumed), averaged over the frames.

The Hausdorff distance is exact.  It is found quickly through an upper bound per point: the distance to the
nearest of a few candidate vertices (the vertices nearest to the point's own index on a reference shape);
only points whose bound exceeds the largest exact distance found so far are searched exhaustively (in
chunks, float64), so most frames cost a few milliseconds at 4k vertices.
"""
from __future__ import annotations

import numpy as np


def neighbour_table(reference: np.ndarray, k: int = 8, chunk: int = 1024) -> np.ndarray:
    """(V, k) indices of the k nearest vertices of each vertex on a reference shape (itself included)."""
    ref = np.asarray(reference, dtype=np.float64)
    V = len(ref)
    k = min(k, V)
    sq = np.einsum("ij,ij->i", ref, ref)
    out = np.empty((V, k), dtype=np.int64)
    for s in range(0, V, chunk):
        d = sq[s:s + chunk, None] + sq[None, :] - 2.0 * ref[s:s + chunk] @ ref.T
        part = np.argpartition(d, k - 1, axis=1)[:, :k]
        out[s:s + chunk] = part
    return out


def _exact_nn(points: np.ndarray, cloud: np.ndarray, cloud_sq: np.ndarray) -> np.ndarray:
    d = np.einsum("ij,ij->i", points, points)[:, None] + cloud_sq[None, :] - 2.0 * points @ cloud.T
    return np.sqrt(np.maximum(d.min(axis=1), 0.0))


def directed_hausdorff(a: np.ndarray, b: np.ndarray, table: np.ndarray, chunk: int = 256) -> float:
    """max over points of ``a`` of the distance to the nearest point of ``b`` (exact)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    # Upper bound per point of a: nearest among b's candidate vertices for that index.
    cand = b[table]                                   # (V, k, 3)
    ub = np.sqrt(((cand - a[:, None, :]) ** 2).sum(axis=2).min(axis=1))
    order = np.argsort(-ub)
    b_sq = np.einsum("ij,ij->i", b, b)
    best = 0.0
    for s in range(0, len(order), chunk):
        idx = order[s:s + chunk]
        idx = idx[ub[idx] > best]
        if len(idx) == 0:
            break
        best = max(best, float(_exact_nn(a[idx], b, b_sq).max()))
    return best


def hausdorff(a: np.ndarray, b: np.ndarray, table: np.ndarray) -> float:
    """Symmetric Hausdorff distance between two vertex sets of the same mesh (V, 3)."""
    return max(directed_hausdorff(a, b, table), directed_hausdorff(b, a, table))


def hausdorff_bruteforce(a: np.ndarray, b: np.ndarray) -> float:
    """Reference implementation (for tests): full distance matrix."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2))
    return float(max(d.min(axis=1).max(), d.min(axis=0).max()))


class ErrorStats:
    """Accumulates the figures above over chunks of frames."""

    def __init__(self, table: np.ndarray | None = None):
        self.table = table
        self.n = 0            # vertex samples
        self.sum = 0.0        # of |e|
        self.sumsq = 0.0      # of |e|^2
        self.frames = 0
        self.haus_sum = 0.0

    def add(self, pred: np.ndarray, target: np.ndarray) -> None:
        pred = np.asarray(pred, dtype=np.float64).reshape(-1, *np.shape(target)[-2:])
        target = np.asarray(target, dtype=np.float64).reshape(pred.shape)
        e = np.sqrt(((pred - target) ** 2).sum(axis=-1))
        self.n += e.size
        self.sum += float(e.sum())
        self.sumsq += float((e ** 2).sum())
        self.frames += pred.shape[0]
        if self.table is not None:
            for p, q in zip(pred, target):
                self.haus_sum += hausdorff(p, q, self.table)

    def merge(self, other: "ErrorStats") -> None:
        self.n += other.n
        self.sum += other.sum
        self.sumsq += other.sumsq
        self.frames += other.frames
        self.haus_sum += other.haus_sum

    def result(self) -> dict:
        if self.n == 0:
            return {"frames": 0, "mesh_rmse": None, "mesh_std": None, "mesh_hausdorff": None}
        mean = self.sum / self.n
        var = max(self.sumsq / self.n - mean * mean, 0.0)
        return {
            "frames": int(self.frames),
            "mesh_rmse": float(np.sqrt(self.sumsq / self.n)),
            "mesh_std": float(np.sqrt(var)),
            "mesh_hausdorff": float(self.haus_sum / self.frames) if self.table is not None else None,
        }


def rmse(pred: np.ndarray, target: np.ndarray) -> float:
    """sqrt of the mean squared Euclidean vertex error."""
    d = np.asarray(pred, dtype=np.float64) - np.asarray(target, dtype=np.float64)
    return float(np.sqrt((d ** 2).sum(axis=-1).mean()))
