"""Pose distances (numpy only): the nearest training pose of a frame, and near-duplicate frames, which the
split protocol keeps on one side of a split and eval flags.

The distance between two poses is the RMS over joints of the Euclidean distance between their root-frame
joint positions, ``sqrt(mean_j |a_j - b_j|^2)`` (metres).
"""
from __future__ import annotations

import numpy as np

from ..geometry.spatial import rmse


NEAR_DUPLICATE_M = 1e-3      # a test frame whose nearest training pose is closer than this is a near-duplicate


def nearest_pose_distance(query: np.ndarray, train: np.ndarray, chunk: int | None = None,
                          candidates: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """For each pose of ``query`` (N, J, 3) its distance to the nearest pose of ``train`` (M, J, 3) and that
    pose's index: (distance (N,) metres, index (N,)).

    The distance is the RMS over joints of the Euclidean joint distance, ``sqrt(mean_j |q_j - t_j|^2)``, of
    root-frame joint positions (:func:`deep4d_addon.model.poseinput.to_root_frame`).  Exact: the ``candidates``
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
