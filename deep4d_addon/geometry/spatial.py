"""Distances between point sets: the RMS vertex error and nearest-point search over a point cloud (numpy only; scipy's k-d tree where it is installed).

:class:`PointIndex`: scipy's ``cKDTree`` where scipy is installed, else a uniform grid in numpy with the same
answers; :func:`neighbour_table` the k nearest vertices of each vertex of a reference mesh.
"""
from __future__ import annotations

import numpy as np

from ..core.errors import Deep4DError

try:                                 # optional: Blender's Python has numpy only, and gets the grid below
    from scipy.spatial import cKDTree as _KDTree
except ImportError:                  # pragma: no cover - depends on the environment
    _KDTree = None

BACKENDS = ("auto", "kdtree", "grid")
_BRUTE_BLOCK = 1 << 20               # distances computed at once by the exhaustive search


def neighbour_table(reference: np.ndarray, k: int = 8, chunk: int = 1024) -> np.ndarray:
    """(V, k) indices of the k nearest vertices of each vertex on a reference shape (itself included).

    Optional for :func:`hausdorff` (a tighter bound per point than its own-index vertex; it costs more than it
    saves on meshes of a few thousand vertices, so ``eval`` does not use it)."""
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


def nearest_distances_bruteforce(points: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """(N,) exact distance of each point to the nearest point of ``cloud`` by exhaustive search (chunked)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
    out = np.empty(len(p))
    rows = max(1, _BRUTE_BLOCK // max(len(c), 1))
    for s in range(0, len(p), rows):
        d = p[s:s + rows, None, :] - c[None, :, :]
        out[s:s + rows] = np.sqrt(np.einsum("ijk,ijk->ij", d, d).min(axis=1))
    return out


class _Grid:
    """One uniform grid over a point set: the points hashed into cubic cells of side ``h``.

    Every point within ``h`` of a query lies in the 3 x 3 x 3 cells around the query's cell, so a nearest
    point found there closer than ``h`` is the nearest of all (:meth:`nearest`: inf where none is)."""

    _OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], dtype=np.int64)
    _CANDIDATES = 1 << 21            # candidate pairs examined at once

    def __init__(self, P: np.ndarray, h: float):
        self.h = float(h)
        self.lo = P.min(axis=0)
        ijk = np.floor((P - self.lo) / self.h).astype(np.int64) + 1     # +1: the cells around stay >= 0
        self.dims = ijk.max(axis=0) + 2
        key = self._key(ijk)
        order = np.argsort(key, kind="stable")
        self.points = P[order]
        self.keys, self.starts, self.counts = np.unique(key[order], return_index=True, return_counts=True)

    def _key(self, ijk: np.ndarray) -> np.ndarray:
        return (ijk[..., 0] * self.dims[1] + ijk[..., 1]) * self.dims[2] + ijk[..., 2]

    def certain(self, d: np.ndarray) -> np.ndarray:
        return d < self.h * (1.0 - 1e-9)         # a margin for the rounding of the cell of a point at h

    def nearest(self, Q: np.ndarray) -> np.ndarray:
        """(N,) distance to the nearest point of the 27 cells around each query (inf where they are empty):
        the nearest of all where it is below ``h`` (:meth:`certain`), an upper bound on it elsewhere."""
        # The cells of each query's neighbourhood: start and count of their points, (N, 27).
        cell = np.clip(np.floor((Q - self.lo) / self.h), -2, self.dims.max() + 2).astype(np.int64) + 1
        nb = cell[:, None, :] + self._OFFSETS[None, :, :]       # a far query (clipped) has no cell at all
        valid = ((nb >= 0) & (nb < self.dims)).all(axis=2)
        key = np.where(valid, self._key(nb), -1)
        pos = np.minimum(np.searchsorted(self.keys, key), len(self.keys) - 1)
        hit = valid & (self.keys[pos] == key)
        counts = np.where(hit, self.counts[pos], 0)
        starts = np.where(hit, self.starts[pos], 0)
        per_query = counts.sum(axis=1)
        best = np.full(len(Q), np.inf)
        # Queries in batches of at most _CANDIDATES candidate pairs (a dense cell never blows the memory).
        edges = np.cumsum(per_query)
        s = 0
        while s < len(Q):
            base = edges[s - 1] if s else 0
            e = max(int(np.searchsorted(edges, base + self._CANDIDATES, side="right")), s + 1)
            cnt = counts[s:e].ravel()
            total = int(cnt.sum())
            if total:
                first = np.cumsum(cnt) - cnt
                pidx = np.repeat(starts[s:e].ravel() - first, cnt) + np.arange(total)
                qidx = np.repeat(np.arange(s, e), per_query[s:e])
                d = Q[qidx] - self.points[pidx]
                d2 = np.einsum("ij,ij->i", d, d)
                has = per_query[s:e] > 0
                seg = (np.cumsum(per_query[s:e]) - per_query[s:e])[has]
                best[s:e][has] = np.minimum.reduceat(d2, seg)
            s = e
        return np.sqrt(best)


class _GridIndex:
    """Exact nearest-neighbour distances with numpy alone: uniform grids (:class:`_Grid`) of growing cells.

    The finest has cells of twice the spacing of points spread over a surface as large as the bounding box (a
    few points per cell on a mesh); a query with no point closer than its cell side goes to a grid of cells 4x
    larger (made when first needed), up to one cell as large as the set; a query further still (far outside
    the set) is searched exhaustively (``nearest_distances_bruteforce``)."""

    def __init__(self, cloud: np.ndarray):
        self.points = np.ascontiguousarray(cloud, dtype=np.float64).reshape(-1, 3)
        if not len(self.points):
            raise ValueError("PointIndex: no points")
        self.extent = max(float((self.points.max(axis=0) - self.points.min(axis=0)).max()), 1e-9)
        self.h0 = max(2.0 * self.extent / np.sqrt(len(self.points)), 1e-9)
        self.grids = []

    def _grid(self, level: int):
        """The grid of ``level`` (cells of h0 * 4**level), or None past one cell four times the set's size."""
        h = self.h0 * 4.0 ** level
        if h > 4.0 * self.extent:
            return None
        if level == len(self.grids):
            self.grids.append(_Grid(self.points, h))
        return self.grids[level]

    def distances(self, points: np.ndarray) -> np.ndarray:
        Q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.full(len(Q), np.inf)
        todo = np.arange(len(Q))
        level = 0
        while len(todo):
            grid = self._grid(level)
            if grid is None:
                out[todo] = nearest_distances_bruteforce(Q[todo], self.points)
                break
            d = grid.nearest(Q[todo])
            sure = grid.certain(d)
            out[todo[sure]] = d[sure]
            todo = todo[~sure]
            level += 1
        return out

    def max_distance(self, points: np.ndarray, floor: float = 0.0) -> float:
        """``max(floor, largest nearest distance of the points)``, exact.  A query whose neighbourhood holds a
        point within the largest distance known is settled there even where that point is not its nearest
        (its nearest is closer still), so only the farthest queries go on to the coarser grids."""
        Q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        best = float(floor)
        level = 0
        while len(Q):
            grid = self._grid(level)
            if grid is None:
                return max(best, float(nearest_distances_bruteforce(Q, self.points).max()))
            d = grid.nearest(Q)
            sure = grid.certain(d)
            if sure.any():
                best = max(best, float(d[sure].max()))
            Q = Q[~sure & (d > best)]
            level += 1
        return best


class PointIndex:
    """Exact distances from query points to the nearest point of a fixed set (metres, float64).

    ``backend``: "kdtree" (scipy's cKDTree), "grid" (:class:`_GridIndex`, numpy only) or "auto" (the k-d tree
    where scipy is installed).  Both give the same distances (each is the Euclidean norm of one difference)."""

    def __init__(self, cloud: np.ndarray, backend: str = "auto"):
        if backend not in BACKENDS:
            raise ValueError(f"PointIndex: backend {backend!r}, expected one of {', '.join(BACKENDS)}")
        if backend == "auto":
            backend = "kdtree" if _KDTree is not None else "grid"
        if backend == "kdtree" and _KDTree is None:
            raise ValueError("PointIndex: scipy is not installed (backend 'grid' needs numpy only)")
        self.backend = backend
        cloud = np.ascontiguousarray(cloud, dtype=np.float64).reshape(-1, 3)
        self._index = _KDTree(cloud, balanced_tree=False, compact_nodes=False) if backend == "kdtree" \
            else _GridIndex(cloud)

    def distances(self, points: np.ndarray) -> np.ndarray:
        if self.backend == "kdtree":
            d, _ = self._index.query(np.asarray(points, dtype=np.float64).reshape(-1, 3), k=1)
            return np.asarray(d, dtype=np.float64)
        return self._index.distances(points)

    def max_distance(self, points: np.ndarray, floor: float = 0.0) -> float:
        """``max(floor, max of distances(points))`` (the grid skips the queries that cannot exceed ``floor``)."""
        if self.backend == "kdtree":
            return max(float(floor), float(self.distances(points).max())) if len(points) else float(floor)
        return self._index.max_distance(points, floor)


_RMSE_CHUNK_VALUES = 1 << 22     # float64 differences made at once (32 MiB): long sequences are summed in chunks


def rmse(a, b) -> float:
    """Root mean square of the per-point Euclidean distance between two (..., 3) arrays (metres): ``sqrt(mean
    over points of |a - b|^2)``, summed in chunks of frames so a long sequence needs no float64 copy of itself.
    """
    a_shape, b_shape = np.shape(a), np.shape(b)
    if a_shape != b_shape or not a_shape or a_shape[-1] != 3:
        raise Deep4DError(f"rmse: shapes {a_shape} and {b_shape} differ or are not (..., 3)")
    if len(a_shape) == 1:
        a, b = np.asarray(a)[None], np.asarray(b)[None]
    per = int(np.prod(a_shape[1:])) if len(a_shape) > 1 else 3
    step = max(1, _RMSE_CHUNK_VALUES // max(per, 1))
    total, count = 0.0, 0
    for s in range(0, np.shape(a)[0], step):
        d = np.asarray(a[s:s + step], dtype=np.float64) - np.asarray(b[s:s + step], dtype=np.float64)
        sq = (d * d).sum(axis=-1)
        total += float(sq.sum())
        count += sq.size
    return float(np.sqrt(total / max(count, 1)))
