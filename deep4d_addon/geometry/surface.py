"""Surface stretch (numpy only): how far a mesh's edges are from their lengths in the training capture.

Eval reports it beside every RMSE, the mocap drive per frame, the classic rig's weight smoothing chooses by it.
"""
from __future__ import annotations

import numpy as np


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
