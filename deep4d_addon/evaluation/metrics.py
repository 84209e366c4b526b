"""Mesh error figures (numpy only): RMSE, spread and Hausdorff distance between decoded and captured meshes.

Definitions (all in metres), for a set of frames with vertices ``P`` (decoded) and ``Q`` (captured), same
vertex order:

* ``mesh_rmse``: ``sqrt(mean over frames and vertices of |p_v - q_v|^2)``;
* ``mesh_std``: the standard deviation of the per-vertex Euclidean errors ``|p_v - q_v|`` over the same set;
* ``mesh_hausdorff``: per frame the symmetric Hausdorff distance between the two vertex sets
  ``max(max_p min_q |p - q|, max_q min_p |p - q|)`` (no correspondence assumed), averaged over the frames;
* per part (``ErrorStats(parts=...)``, :meth:`ErrorStats.part_results`): ``mesh_rmse`` over the part's
  vertices only.

The Hausdorff distance is exact (float64, distances computed as differences, never through the Gram form).
Each point's distance to its own-index vertex of the other set bounds its nearest-neighbour distance from
above; the points are taken in decreasing order of that bound, in growing chunks, and only those whose bound
exceeds the largest exact distance found so far are looked up in a spatial index of the other set
(:class:`PointIndex`: scipy's ``cKDTree`` where scipy is installed, else a uniform grid in numpy with the same
answers).  A frame of the demo (3,731 vertices, a model or a baseline against the capture) costs 1-2 ms with
the k-d tree, 2-7 ms with the grid (2 loaded cores), against 8-23 ms for the exhaustive search.

Poses (:func:`nearest_pose_distance`): the distance between two poses is the RMS over joints of the Euclidean
distance between their root-frame joint positions, ``sqrt(mean_j |a_j - b_j|^2)`` (metres).
"""
from __future__ import annotations

import numpy as np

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


def directed_hausdorff(a: np.ndarray, b: np.ndarray, table: np.ndarray | None = None, *,
                       backend: str = "auto", first: int = 64) -> float:
    """max over points of ``a`` of the distance to the nearest point of ``b`` (exact).

    Points of ``a`` are looked up in a :class:`PointIndex` of ``b`` in decreasing order of an upper bound on
    their distance (to ``b``'s vertex of the same index when ``a`` and ``b`` have as many points; with
    ``table`` (:func:`neighbour_table`), to the nearest of ``b``'s vertices listed for that index): the
    ``first`` largest bounds, then the points whose bound exceeds the largest distance found, in chunks of 4,
    16, ... ``first``, skipping those whose bound no longer exceeds it."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    if not len(a):
        return 0.0
    if len(a) != len(b):
        return float(PointIndex(b, backend).distances(a).max())
    d = a - b
    ub = np.sqrt(np.einsum("ij,ij->i", d, d))
    if table is not None:
        cand = b[table] - a[:, None, :]
        ub = np.minimum(ub, np.sqrt(np.einsum("ijk,ijk->ij", cand, cand).min(axis=1)))
    index = PointIndex(b, backend)
    k = min(first, len(a))
    top = np.argpartition(-ub, k - 1)[:k] if k < len(a) else np.arange(len(a))
    best = index.max_distance(a[top], 0.0)
    ub[top] = -1.0                                   # done
    rest = np.flatnonzero(ub > best)
    rest = rest[np.argsort(-ub[rest], kind="stable")]
    s, size = 0, 4 * first
    while s < len(rest):
        idx = rest[s:s + size]
        idx = idx[ub[idx] > best]
        if not len(idx):
            break
        best = index.max_distance(a[idx], best)
        s, size = s + size, size * 4
    return best


def hausdorff(a: np.ndarray, b: np.ndarray, table: np.ndarray | None = None, *, backend: str = "auto") -> float:
    """Symmetric Hausdorff distance between two vertex sets (V, 3) (exact; ``table``: see
    :func:`directed_hausdorff`)."""
    return max(directed_hausdorff(a, b, table, backend=backend), directed_hausdorff(b, a, table, backend=backend))


def hausdorff_bruteforce(a: np.ndarray, b: np.ndarray) -> float:
    """Reference implementation (for tests): full distance matrix."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2))
    return float(max(d.min(axis=1).max(), d.min(axis=0).max()))


class ErrorStats:
    """Accumulates the figures above over chunks of frames.

    ``hausdorff``: False or None (no Hausdorff distance), True, or a :func:`neighbour_table` (the distance
    with that table's bound).  ``parts``: {name: (first vertex, end vertex)} whose RMSE is accumulated too
    (:meth:`part_results`).  ``stretch``: (edges (E, 2), reference lengths (E,)) to accumulate
    :data:`STRETCH` of the predicted frames too (``result()["stretch"]``)."""

    def __init__(self, hausdorff=None, parts: dict | None = None, backend: str = "auto", stretch=None):
        self.with_hausdorff = hausdorff is not None and hausdorff is not False
        self.table = hausdorff if isinstance(hausdorff, np.ndarray) else None
        self.backend = backend
        self.parts = {k: (int(a), int(b)) for k, (a, b) in (parts or {}).items()}
        self.n = 0            # vertex samples
        self.sum = 0.0        # of |e|
        self.sumsq = 0.0      # of |e|^2
        self.frames = 0
        self.haus_sum = 0.0
        self.frame_ms = []    # per frame: mean over vertices of |e|^2 (the spread of the per-frame error)
        self.part_sumsq = dict.fromkeys(self.parts, 0.0)
        self.stretch = StretchStats(*stretch) if stretch is not None else None

    def add(self, pred: np.ndarray, target: np.ndarray) -> None:
        pred = np.asarray(pred, dtype=np.float64).reshape(-1, *np.shape(target)[-2:])
        target = np.asarray(target, dtype=np.float64).reshape(pred.shape)
        d = pred - target
        e2 = np.einsum("...k,...k->...", d, d)
        self.n += e2.size
        self.sum += float(np.sqrt(e2).sum())
        self.sumsq += float(e2.sum())
        self.frames += pred.shape[0]
        self.frame_ms.extend(float(v) for v in e2.reshape(pred.shape[0], -1).mean(axis=1))
        for name, (a, b) in self.parts.items():
            self.part_sumsq[name] += float(e2[..., a:b].sum())
        if self.with_hausdorff:
            for p, q in zip(pred, target):
                self.haus_sum += hausdorff(p, q, self.table, backend=self.backend)
        if self.stretch is not None:
            self.stretch.add(pred)

    def merge(self, other: "ErrorStats") -> None:
        self.n += other.n
        self.sum += other.sum
        self.sumsq += other.sumsq
        self.frames += other.frames
        self.haus_sum += other.haus_sum
        self.frame_ms.extend(other.frame_ms)
        for name in self.part_sumsq:
            self.part_sumsq[name] += other.part_sumsq.get(name, 0.0)
        if self.stretch is not None and other.stretch is not None:
            self.stretch.merge(other.stretch)

    def result(self) -> dict:
        if self.n == 0:
            return {"frames": 0, "mesh_rmse": None, "mesh_std": None, "mesh_hausdorff": None}
        mean = self.sum / self.n
        var = max(self.sumsq / self.n - mean * mean, 0.0)
        extra = {} if self.stretch is None else {"stretch": self.stretch.result()}
        return {**extra,
            "frames": int(self.frames),
            "mesh_rmse": float(np.sqrt(self.sumsq / self.n)),
            "mesh_std": float(np.sqrt(var)),
            "mesh_hausdorff": float(self.haus_sum / self.frames) if self.with_hausdorff else None,
            "frame_rmse": frame_spread(self.frame_ms),
        }

    def part_results(self) -> dict:
        """{part: {"frames", "mesh_rmse"}}: the RMSE over each part's vertices (None for an empty part)."""
        out = {}
        for name, (a, b) in self.parts.items():
            n = self.frames * (b - a)
            out[name] = {"frames": int(self.frames),
                         "mesh_rmse": float(np.sqrt(self.part_sumsq[name] / n)) if n else None}
        return out


def frame_spread(frame_ms, resamples: int = 400, seed: int = 0) -> dict:
    """The spread of the per-frame error: per-frame RMSE percentiles and their standard deviation, and a
    bootstrap 95 % interval of the group's ``mesh_rmse`` (frames resampled with replacement, seeded).  Frames
    of one sequence are correlated, so the interval is narrower than a fresh capture's spread would be."""
    ms = np.asarray(frame_ms, dtype=np.float64)
    r = np.sqrt(ms)
    out = {"std": float(r.std()), "p10": float(np.percentile(r, 10)), "p50": float(np.percentile(r, 50)),
           "p90": float(np.percentile(r, 90)), "max": float(r.max())}
    if len(ms) > 1:
        idx = np.random.default_rng(seed).integers(0, len(ms), size=(resamples, len(ms)))
        boot = np.sqrt(ms[idx].mean(axis=1))
        out["rmse_ci95"] = [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))]
    return out


NEAR_DUPLICATE_M = 1e-3      # a test frame whose nearest training pose is closer than this is a near-duplicate


def nearest_pose_distance(query: np.ndarray, train: np.ndarray, chunk: int | None = None,
                          candidates: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """For each pose of ``query`` (N, J, 3) its distance to the nearest pose of ``train`` (M, J, 3) and that
    pose's index: (distance (N,) metres, index (N,)).

    The distance is the RMS over joints of the Euclidean joint distance, ``sqrt(mean_j |q_j - t_j|^2)``, of
    root-frame joint positions (:func:`deep4d_addon.model.modelfile.to_root_frame`).  Exact: the ``candidates``
    nearest by the Gram form (fast, float64) are compared by their differences, so a query equal to a
    training pose is at distance 0.  Chunked: at most about 4 M distances in memory at once."""
    q = np.asarray(query, dtype=np.float64).reshape(len(query), -1)
    p = np.asarray(train, dtype=np.float64).reshape(len(train), -1)
    if q.shape[1] != p.shape[1]:
        raise ValueError(f"nearest_pose_distance: poses of {q.shape[1] // 3} and {p.shape[1] // 3} joints")
    if not len(p):
        raise ValueError("nearest_pose_distance: no training pose")
    J = max(q.shape[1] // 3, 1)
    k = min(int(candidates), len(p))
    rows = chunk or max(1, (1 << 22) // len(p))
    psq = np.einsum("ij,ij->i", p, p)
    idx = np.empty(len(q), dtype=np.int64)
    dist = np.empty(len(q))
    for s in range(0, len(q), rows):
        qs = q[s:s + rows]
        g = np.einsum("ij,ij->i", qs, qs)[:, None] + psq[None, :] - 2.0 * qs @ p.T
        cand = np.argpartition(g, k - 1, axis=1)[:, :k] if k < len(p) else np.broadcast_to(np.arange(len(p)),
                                                                                              g.shape)
        d = qs[:, None, :] - p[cand]                       # (n, k, 3J): exact among the candidates
        d2 = np.einsum("ijk,ijk->ij", d, d)
        j = np.argmin(d2, axis=1)
        idx[s:s + rows] = cand[np.arange(len(qs)), j]
        dist[s:s + rows] = np.sqrt(d2[np.arange(len(qs)), j] / J)
    return dist, idx


def nearest_poses(query: np.ndarray, pool: np.ndarray, chunk: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`nearest_pose_distance` in the other order: (indices (N,), distances (N,))."""
    dist, idx = nearest_pose_distance(query, pool, chunk)
    return idx, dist


def near_duplicates(query_poses, pool_poses, query_meshes=None, pool_meshes=None,
                    threshold: float = NEAR_DUPLICATE_M) -> dict:
    """How close held-out frames are to training frames: for each query frame the nearest pool frame by pose
    (root-frame joint positions, :func:`nearest_poses`), its pose distance and (meshes given: (N, V, 3)
    root-frame vertices) the mesh RMSE between the two frames.  ``near_duplicates``: the query frames within
    ``threshold`` (a replayed loop, or a capture sampled faster than its motion changes)."""
    if len(query_poses) == 0 or len(pool_poses) == 0:
        return {"frames": int(len(query_poses)), "near_duplicates": 0, "threshold_m": threshold}
    dist, idx = nearest_pose_distance(query_poses, pool_poses)
    out = {"frames": int(len(dist)), "near_duplicates": int((dist < threshold).sum()), "threshold_m": threshold,
           "nearest_pose_distance_m": {"min": float(dist.min()), "p50": float(np.median(dist)),
                                       "max": float(dist.max())}}
    if query_meshes is not None and pool_meshes is not None:
        m = np.array([rmse(np.asarray(pool_meshes[j]).reshape(-1, 3), np.asarray(query_meshes[i]).reshape(-1, 3))
                      for i, j in enumerate(idx)])
        out["nearest_mesh_rmse_m"] = {"min": float(m.min()), "p50": float(np.median(m)), "max": float(m.max())}
    return out


def duplicate_groups(poses, threshold: float = NEAR_DUPLICATE_M, chunk: int | None = None) -> list:
    """Groups of near-duplicate frames: ``poses`` (N, J, 3) root-frame joint (or landmark) positions; two frames
    whose pose distance (as :func:`nearest_pose_distance` measures it) is below ``threshold`` are in one group,
    and groups are closed under that relation (connected components).  Returns the groups of two or more
    frames, each a sorted list of indices into ``poses``, ordered by their first frame (singletons are left
    out: a capture without repeats gives ``[]``).  All pairs by the Gram form in float64 (chunked), each
    candidate pair confirmed by its difference, so equal poses are at distance 0."""
    p = np.asarray(poses, dtype=np.float64).reshape(len(poses), -1)
    N = len(p)
    if N < 2:
        return []
    J = max(p.shape[1] // 3, 1)
    parent = np.arange(N)

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    psq = np.einsum("ij,ij->i", p, p)
    loose = (2.0 * threshold) ** 2 * J + 1e-12 * (1.0 + psq.max())      # the Gram form's rounding, and some
    rows = chunk or max(1, (1 << 22) // N)
    for s in range(0, N, rows):
        qs = p[s:s + rows]
        g = psq[s:s + rows, None] + psq[None, :] - 2.0 * qs @ p.T
        ii, jj = np.nonzero(g < loose)
        ii = ii + s
        keep = jj > ii
        ii, jj = ii[keep], jj[keep]
        if not len(ii):
            continue
        d = p[ii] - p[jj]
        close = np.sqrt(np.einsum("ij,ij->i", d, d) / J) < threshold
        for a, b in zip(ii[close], jj[close]):
            ra, rb = find(int(a)), find(int(b))
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([find(i) for i in range(N)])
    _, inverse, counts = np.unique(roots, return_inverse=True, return_counts=True)
    groups = [np.flatnonzero(inverse == g) for g in np.flatnonzero(counts > 1)]
    return sorted(([int(i) for i in grp] for grp in groups), key=lambda grp: grp[0])


def duplicate_warning(report: dict, what: str = "test") -> str | None:
    """One sentence when ``report`` (:func:`near_duplicates`) found near-duplicates, else None."""
    n = int(report.get("near_duplicates", 0))
    if not n:
        return None
    return (f"{n} of {report['frames']} {what} frames have a training frame within "
            f"{1000 * report['threshold_m']:g} mm (RMS joint distance): the capture repeats its motion (a "
            "replayed loop?), so the figures on those frames measure recall, not generalisation; hold out a "
            "whole sequence or a whole cycle (--split sequence, or a capture without the repeat)")


def rmse(pred: np.ndarray, target: np.ndarray) -> float:
    """sqrt of the mean squared Euclidean vertex error."""
    d = np.asarray(pred, dtype=np.float64) - np.asarray(target, dtype=np.float64)
    return float(np.sqrt((d ** 2).sum(axis=-1).mean()))


# -- texture figures ------------------------------------------------------------------------------------------
#
# Computed on 8-bit RGB textures as values in [0, 1] (value / 255), at the full texture size:
#
# * ``tex_mse``: mean over frames, texels and the three channels of the squared difference;
# * ``tex_psnr``: ``10 log10(1 / tex_mse)`` dB, from the MSE of the whole group of frames (not a mean of
#   per-frame PSNRs);
# * ``tex_ssim``: the standard SSIM of Wang et al. (2004): Gaussian window sigma = 1.5, 11 x 11 (normalised),
#   K1 = 0.01, K2 = 0.03, dynamic range 1, population (not sample) statistics, over the positions where the
#   window fits inside the image ("valid"); computed on each of R, G and B and averaged over the channels,
#   then over the frames.  Equal to ``skimage.metrics.structural_similarity(a, b, channel_axis=2,
#   data_range=1, gaussian_weights=True, sigma=1.5, use_sample_covariance=False)``.

SSIM_SIGMA = 1.5
SSIM_RADIUS = 5
SSIM_K1, SSIM_K2 = 0.01, 0.03


def gaussian_window(sigma: float = SSIM_SIGMA, radius: int = SSIM_RADIUS) -> np.ndarray:
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def _filter_valid(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Separable 'valid' correlation of (..., H, W, C) arrays with the 1-D window ``w`` along H and W."""
    n = len(w)
    H, W = x.shape[-3], x.shape[-2]
    rows = w[0] * x[..., 0:H - n + 1, :, :]
    for i in range(1, n):
        rows = rows + w[i] * x[..., i:H - n + 1 + i, :, :]
    out = w[0] * rows[..., :, 0:W - n + 1, :]
    for i in range(1, n):
        out = out + w[i] * rows[..., :, i:W - n + 1 + i, :]
    return out


def to_unit(rgb8: np.ndarray) -> np.ndarray:
    return np.asarray(rgb8, dtype=np.float32) * np.float32(1.0 / 255.0)


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """SSIM of two (H, W, C) images with values in [0, 1] (mean over the valid window positions and channels)."""
    return float(ssim_map(a, b).mean())


def ssim_map(a: np.ndarray, b: np.ndarray, stats_a=None) -> np.ndarray:
    """The SSIM map (H-10, W-10, C).  ``stats_a``: :func:`ssim_stats` of ``a`` when reused across calls."""
    w = gaussian_window().astype(np.float32)
    a = np.asarray(a, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    if a.shape != b.shape or a.ndim != 3:
        raise ValueError(f"ssim: images of shapes {a.shape} and {b.shape}; expected the same (H, W, C)")
    if min(a.shape[0], a.shape[1]) < 2 * SSIM_RADIUS + 1:
        raise ValueError(f"ssim: images of {a.shape[1]}x{a.shape[0]} are smaller than the 11x11 window")
    mu_a, s_aa = stats_a if stats_a is not None else ssim_stats(a)
    mu_b, s_bb = ssim_stats(b)
    s_ab = _filter_valid(a * b, w) - mu_a * mu_b
    c1, c2 = SSIM_K1 ** 2, SSIM_K2 ** 2
    return ((2 * mu_a * mu_b + c1) * (2 * s_ab + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (s_aa + s_bb + c2))


def ssim_stats(a: np.ndarray):
    """Local means and variances of an image under the SSIM window (to reuse a reference's)."""
    w = gaussian_window().astype(np.float32)
    a = np.asarray(a, dtype=np.float32)
    mu = _filter_valid(a, w)
    return mu, _filter_valid(a * a, w) - mu * mu


def psnr(mse: float) -> float | None:
    if mse is None:
        return None
    return float(10.0 * np.log10(1.0 / max(float(mse), 1e-12)))


class TextureStats:
    """Accumulates tex_mse / tex_psnr / tex_ssim over frames (see the definitions above)."""

    def __init__(self):
        self.frames = 0
        self.sq = 0.0
        self.n = 0
        self.ssim_sum = 0.0

    def add(self, pred: np.ndarray, truth: np.ndarray, truth_stats=None) -> None:
        """One frame: ``pred`` and ``truth`` (H, W, 3) in [0, 1] (float) or uint8."""
        p = to_unit(pred) if np.asarray(pred).dtype == np.uint8 else np.asarray(pred, np.float32)
        t = to_unit(truth) if np.asarray(truth).dtype == np.uint8 else np.asarray(truth, np.float32)
        d = p.astype(np.float64) - t
        self.sq += float((d * d).sum())
        self.n += d.size
        self.ssim_sum += float(ssim_map(t, p, stats_a=truth_stats).mean())
        self.frames += 1

    def merge(self, other: "TextureStats") -> None:
        self.frames += other.frames
        self.sq += other.sq
        self.n += other.n
        self.ssim_sum += other.ssim_sum

    def result(self) -> dict:
        if self.frames == 0:
            return {"tex_mse": None, "tex_psnr": None, "tex_ssim": None}
        mse = self.sq / self.n
        return {"tex_mse": mse, "tex_psnr": psnr(mse), "tex_ssim": self.ssim_sum / self.frames}


# -- surface stretch ------------------------------------------------------------------------------------

STRETCH = ("|log(edge length / that edge's mean length over the training frames)| over every edge of every frame "
           "of the group: p99, p99.9 and max; over_2x: the share of edges longer than twice, or shorter than half, "
           "their reference (RMSE can hide a spike or a shredded hem; this cannot)")
_STRETCH_BIN = 1e-4           # histogram resolution of |log ratio|: the percentiles are exact to this
_STRETCH_BINS = 50_000        # up to |log ratio| = 5 (x148); beyond, the exact maximum is still kept


def mesh_edges(faces) -> np.ndarray:
    """(E, 2) the unique undirected edges of triangles (F, 3), sorted."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def edge_lengths(vertices, edges) -> np.ndarray:
    """(..., E) edge lengths of vertices (..., V, 3)."""
    v = np.asarray(vertices, dtype=np.float64)
    return np.linalg.norm(v[..., edges[:, 0], :] - v[..., edges[:, 1], :], axis=-1)


def reference_edge_lengths(frames, edges, chunk: int = 64) -> np.ndarray:
    """(E,) each edge's mean length over frames (T, V, 3) (any array-like, read in chunks)."""
    return reference_from([(frames, np.arange(len(frames)))], edges, chunk)


def log_reference(reference) -> np.ndarray:
    """The log of reference edge lengths, as :func:`edge_stretch` takes them."""
    return np.log(np.maximum(np.asarray(reference, dtype=np.float64), 1e-12))


def edge_stretch(vertices, edges, log_ref) -> np.ndarray:
    """(..., E) :data:`STRETCH`'s per-edge value, |log(edge length / reference)|, of vertices (..., V, 3)."""
    return np.abs(np.log(np.maximum(edge_lengths(vertices, edges), 1e-12)) - log_ref)


def reference_from(sources, edges, chunk: int = 64) -> np.ndarray:
    """(E,) each edge's mean length over the frames ``idx`` of every (vertices array-like, idx) of
    ``sources`` (e.g. a model's training frames, sequence by sequence)."""
    total, n = np.zeros(len(edges)), 0
    for verts, idx in sources:
        idx = np.asarray(idx, dtype=np.int64)
        for c in range(0, len(idx), chunk):
            total += edge_lengths(np.asarray(verts[idx[c:c + chunk]]), edges).sum(axis=0)
        n += len(idx)
    return total / max(n, 1)


def frame_stretch(vertices, edges, reference, quantile: float = 0.999) -> np.ndarray:
    """(T,) each frame's ``quantile`` of :data:`STRETCH` over its edges (p99.9 by default)."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, *np.shape(vertices)[-2:])
    return np.quantile(edge_stretch(v, edges, log_reference(reference)), quantile, axis=1)


class StretchStats:
    """Accumulates :data:`STRETCH` over chunks of frames against ``reference`` (E,) lengths of ``edges``."""

    def __init__(self, edges: np.ndarray, reference: np.ndarray):
        self.edges = edges
        self.log_ref = log_reference(reference)
        self.hist = np.zeros(_STRETCH_BINS + 1, dtype=np.int64)
        self.max = 0.0
        self.count = 0
        self.over_2x = 0

    def add(self, vertices) -> None:
        v = np.asarray(vertices, dtype=np.float64).reshape(-1, *np.shape(vertices)[-2:])
        s = edge_stretch(v, self.edges, self.log_ref).ravel()
        self.add_values(s)

    def add_values(self, s: np.ndarray) -> None:
        if not s.size:
            return
        self.hist += np.bincount(np.minimum((s / _STRETCH_BIN).astype(np.int64), _STRETCH_BINS),
                                 minlength=_STRETCH_BINS + 1)
        self.max = max(self.max, float(s.max()))
        self.count += s.size
        self.over_2x += int(np.count_nonzero(s > np.log(2.0)))

    def merge(self, other: "StretchStats") -> None:
        self.hist += other.hist
        self.max = max(self.max, other.max)
        self.count += other.count
        self.over_2x += other.over_2x

    def _quantile(self, q: float) -> float:
        c = np.cumsum(self.hist)
        i = int(np.searchsorted(c, q * self.count, side="left"))
        return min((i + 1) * _STRETCH_BIN, self.max) if i < _STRETCH_BINS else self.max

    def result(self) -> dict | None:
        if not self.count:
            return None
        return {"p99": self._quantile(0.99), "p99_9": self._quantile(0.999), "max": self.max,
                "over_2x": self.over_2x / self.count}


def stretch(vertices, edges, reference) -> dict | None:
    """:data:`STRETCH` of frames (T, V, 3) against ``reference`` (E,) edge lengths."""
    st = StretchStats(edges, reference)
    st.add(vertices)
    return st.result()
