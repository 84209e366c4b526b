"""Classic linear blend skinning, fitted to a capture: the rig a practitioner would build (numpy only).

Vertex ``i`` of a frame is ``v_i(t) = sum_j w_ij (R_j(t) R_j(0)^T (v_i(0) - p_j(0)) + p_j(t))``: one rest
shape ``v(0)`` (the first training frame, as a rigger would take the capture's first frame), world joint
rotations ``R_j`` and positions ``p_j``, and
per vertex **convex** weights (``w_ij >= 0``, ``sum_j w_ij = 1``) over its ``k`` joints nearest in the rest
frame.  Unlike the free fit of :mod:`deep4d_addon.rig.lbs`, whose coefficients are unconstrained and extrapolate
wildly on poses the training frames never had, a convex rig cannot leave the span of rigid motions of its
rest shape: on motion the capture never showed it degrades the way a rig does, not by exploding.

The weights are the least-squares fit on the training frames under the simplex constraint, per vertex a
``k x k`` quadratic program solved for all vertices at once (accelerated projected gradient, then an exact
polish on the support found).  ``k`` is chosen by cross-validation over the training *motions* (leave one
sequence out; contiguous blocks when there is one): :func:`choose_classic_lbs`.

The fitted rig is returned in the coefficient form of :class:`deep4d_addon.rig.lbs.LbsModel`
(``a_ij = w_ij R_j(0)^T (v_i(0) - p_j(0))``, ``b_ij = w_ij``), so it predicts, and exports, like the free fit.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import lbs, quat
from ..core.errors import Deep4DError

__all__ = ["ClassicLbs", "fit_classic_lbs", "choose_classic_lbs", "smooth_weights", "K_CANDIDATES"]

K_CANDIDATES = (1, 2, 3, 4, 6, 8)
FISTA_ITERATIONS = 60       # the start the exact active-set finish takes from (it converges from any feasible one)
_CHUNK_VALUES = 3_000_000


@dataclass
class ClassicLbs:
    """A fitted convex rig: ``weights`` (V, k) over ``support`` (V, k) joints, ``rest`` (V, 3) the rest shape
    (world, the frame ``rest_index`` of the fitting frames), ``rest_rotations`` (J, 4), ``rest_joints`` (J, 3)."""
    weights: np.ndarray
    support: np.ndarray
    rest: np.ndarray
    rest_rotations: np.ndarray
    rest_joints: np.ndarray
    rest_index: int
    cv: dict | None = None          # {"k": chosen, "folds": n, "rmse_by_k": {k: metres}}

    @property
    def k(self) -> int:
        return int(self.support.shape[1])

    @property
    def num_joints(self) -> int:
        return int(len(self.rest_joints))

    def local(self) -> np.ndarray:
        """(V, k, 3) each vertex's rest position in the rest frame of each of its joints."""
        R0 = quat.to_matrix(self.rest_rotations)                                    # (J, 3, 3)
        d = self.rest[:, None, :] - self.rest_joints[self.support]                  # (V, k, 3)
        return np.einsum("vkji,vkj->vki", R0[self.support], d)                      # R0^T d

    def coefficients(self) -> np.ndarray:
        """(4J, V) the rig as :class:`deep4d_addon.rig.lbs.LbsModel` coefficients."""
        V, J = len(self.rest), self.num_joints
        C = np.zeros((J, 4, V))
        r = self.local() * self.weights[..., None]
        cols = np.broadcast_to(np.arange(V)[:, None], self.support.shape)
        np.add.at(C, (self.support, slice(0, 3), cols), r)
        np.add.at(C, (self.support, 3, cols), self.weights)
        return C.reshape(4 * J, V)

    def model(self) -> lbs.LbsModel:
        """The rig as a :class:`deep4d_addon.rig.lbs.LbsModel` (made once: a rig's fields are not changed after)."""
        if getattr(self, "_model", None) is None:
            self._model = lbs.LbsModel(self.coefficients())
        return self._model

    def predict(self, rotations, joints, dtype=np.float64) -> np.ndarray:
        """Vertices (T, V, 3) for world joint rotations (T, J, 4) and positions (T, J, 3)."""
        return self.model().predict(rotations, joints, dtype=dtype)


def _frames_per_chunk(values_per_frame: int) -> int:
    return max(1, _CHUNK_VALUES // max(3 * values_per_frame, 1))


def nearest_order(rest_vertices, rest_joints, k: int) -> np.ndarray:
    """(V, k) each vertex's ``k`` joints nearest in the rest frame, nearest first."""
    d = np.linalg.norm(np.asarray(rest_vertices)[:, None, :] - np.asarray(rest_joints)[None], axis=-1)
    return np.argsort(d, axis=1, kind="stable")[:, :min(int(k), d.shape[1])]


def nearest_joints(rest_vertices, rest_joints, k: int) -> np.ndarray:
    """(V, k) each vertex's ``k`` joints nearest in the rest frame, sorted by index."""
    return np.sort(nearest_order(rest_vertices, rest_joints, k), axis=1)


class _Stats:
    """Sums over a set of frames from which the normal equations of any vertex's weights follow, for any k of
    its ``order`` (V, K) joints (nearest first): with ``u_ia(t) = R_a(t) r_ia + p_a(t)`` (``r_ia`` the vertex's
    rest position in joint a's rest frame), ``sum_t u_ia . u_ib = r_ia^T A_ab r_ib + r_ia^T C_ab + r_ib^T C_ba +
    s_ab`` and ``sum_t u_ia . y_i = r_ia . Y_ia + z_ia``, where ``A_ab = sum_t R_a^T R_b``, ``C_ab = sum_t
    R_a^T p_b``, ``s_ab = sum_t p_a . p_b`` (per joint pair) and ``Y_ia = sum_t R_a^T y_i``, ``z_ia = sum_t
    p_a . y_i`` (per vertex and joint).  One pass over the frames serves every k, and sums of folds add."""

    def __init__(self, R, p, vertices, order, frames=None):
        J, (V, K) = R.shape[1], order.shape
        self.A, self.C, self.s = np.zeros((J, J, 3, 3)), np.zeros((J, J, 3)), np.zeros((J, J))
        self.Y, self.z = np.zeros((V, K, 3)), np.zeros((V, K))
        idx = np.arange(len(p)) if frames is None else np.asarray(frames, dtype=np.int64)
        if not len(idx):
            return
        Rs, ps = R[idx], p[idx]
        self.A = np.einsum("tjki,tlkm->jlim", Rs, Rs)
        self.C = np.einsum("tjki,tlk->jli", Rs, ps)
        self.s = np.einsum("tjk,tlk->jl", ps, ps)
        step = _frames_per_chunk(V * K * 3)
        for c in range(0, len(idx), step):
            sel = idx[c:c + step]
            y = np.asarray(vertices[sel] if frames is not None else vertices[c:c + step], dtype=np.float64)
            if not np.isfinite(y).all():
                raise Deep4DError("classic LBS: the vertices hold NaN or infinite values")
            self.Y += np.einsum("nvaki,nvk->vai", R[sel][:, order], y)
            self.z += np.einsum("nvak,nvk->va", p[sel][:, order], y)

    def _combine(self, other: "_Stats", sign: float) -> "_Stats":
        out = _Stats.__new__(_Stats)
        for name in ("A", "C", "s", "Y", "z"):
            setattr(out, name, getattr(self, name) + sign * getattr(other, name))
        return out

    def __add__(self, other: "_Stats") -> "_Stats":
        return self._combine(other, 1.0)

    def __sub__(self, other: "_Stats") -> "_Stats":
        return self._combine(other, -1.0)

    def equations(self, order, local, k: int):
        """(G (V, k, k), b (V, k)) for each vertex's first ``k`` joints of ``order`` with rest positions
        ``local`` (V, K, 3) in their frames."""
        cols, r = order[:, :k], local[:, :k]
        A = self.A[cols[:, :, None], cols[:, None, :]]                        # (V, k, k, 3, 3)
        C = self.C[cols[:, :, None], cols[:, None, :]]                        # (V, k, k, 3): C_ab
        rC = np.einsum("vai,vabi->vab", r, C)
        G = np.einsum("vai,vabij,vbj->vab", r, A, r) + rC + rC.transpose(0, 2, 1) \
            + self.s[cols[:, :, None], cols[:, None, :]]
        b = np.einsum("vai,vai->va", r, self.Y[:, :k]) + self.z[:, :k]
        return G, b


def project_simplex(x: np.ndarray) -> np.ndarray:
    """Each row of ``x`` (n, k) projected onto the probability simplex (Euclidean)."""
    k = x.shape[1]
    u = -np.sort(-x, axis=1)
    css = np.cumsum(u, axis=1) - 1.0
    ind = np.arange(1, k + 1)
    rho = np.count_nonzero(u - css / ind > 0, axis=1)
    theta = css[np.arange(len(x)), rho - 1] / rho
    return np.maximum(x - theta[:, None], 0.0)


def simplex_least_squares(G: np.ndarray, b: np.ndarray, iterations: int = 200) -> np.ndarray:
    """argmin_w w^T G w - 2 b^T w over the simplex, for every row: (V, k, k), (V, k) -> (V, k).

    Accelerated projected gradient (step 1 / the largest eigenvalue) gives a feasible start near the answer;
    a primal active-set method, run on all rows at once (rows grouped by their support), then finds the exact
    minimum: the equality-constrained least squares on the support, a step back to the simplex where it leaves
    it, and the joint with the most negative multiplier added where the optimality conditions fail."""
    V, k = b.shape
    if k == 1:
        return np.ones((V, 1))
    scale = np.maximum(np.einsum("vaa->v", G) / k, 1e-30)
    G = G / scale[:, None, None]
    b = b / scale[:, None]
    L = np.maximum(np.linalg.eigvalsh(G)[:, -1], 1e-30)
    w = np.full((V, k), 1.0 / k)
    z, t = w.copy(), 1.0
    for _ in range(int(iterations)):
        grad = np.einsum("vab,vb->va", G, z) - b
        w_new = project_simplex(z - grad / L[:, None])
        t_new = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * t * t))
        z = w_new + ((t - 1.0) / t_new) * (w_new - w)
        w, t = w_new, t_new
    return _active_set(G, b, w)


def _support_solve(G, b, free):
    """The equality-constrained (sum one) least squares restricted to each row's ``free`` joints (zeros
    elsewhere), rows grouped by their pattern."""
    V, k = b.shape
    out = np.zeros((V, k))
    patterns, inverse = np.unique(free, axis=0, return_inverse=True)
    for p_i, pattern in enumerate(patterns):
        rows = np.flatnonzero(inverse.ravel() == p_i)
        idx = np.flatnonzero(pattern)
        m = len(idx)
        # KKT of min w^T G w - 2 b^T w s.t. 1^T w = 1: [G 1; 1^T 0] [w; nu / 2] = [b; 1].
        K = np.zeros((len(rows), m + 1, m + 1))
        K[:, :m, :m] = G[rows][:, idx][:, :, idx] + 1e-12 * np.eye(m)
        K[:, :m, m] = 1.0
        K[:, m, :m] = 1.0
        rhs = np.concatenate([b[rows][:, idx], np.ones((len(rows), 1))], axis=1)
        sol = np.linalg.solve(K, rhs[..., None])[..., 0]
        out[np.ix_(rows, idx)] = sol[:, :m]
    return out


def _active_set(G, b, w, max_iterations: int = 64, tol: float = 1e-12):
    V, k = b.shape
    free = w > 1e-9
    w = np.where(free, w, 0.0)
    w /= w.sum(axis=1, keepdims=True)
    todo = np.ones(V, dtype=bool)
    for _ in range(max_iterations):
        rows = np.flatnonzero(todo)
        if not len(rows):
            break
        cand = _support_solve(G[rows], b[rows], free[rows])
        neg = (cand < -tol) & free[rows]
        bad = neg.any(axis=1)
        if bad.any():                        # step back along the segment to the first bound, drop it
            wb, cb, nb = w[rows[bad]], cand[bad], neg[bad]
            ratio = np.where(nb, wb / np.maximum(wb - cb, 1e-300), np.inf)
            alpha = np.clip(ratio.min(axis=1), 0.0, 1.0)
            new = wb + alpha[:, None] * (cb - wb)
            drop = nb & (ratio <= alpha[:, None] + 1e-15)
            new[drop] = 0.0
            new = np.maximum(new, 0.0)
            w[rows[bad]] = new / new.sum(axis=1, keepdims=True)
            free[rows[bad]] &= ~drop
        good = rows[~bad]
        w[good] = np.maximum(cand[~bad], 0.0)
        g = np.einsum("vab,vb->va", G[good], w[good]) - b[good]          # half the gradient
        fg = free[good]
        nu = -(np.where(fg, g, 0.0).sum(axis=1) / np.maximum(fg.sum(axis=1), 1))
        lam = np.where(fg, np.inf, g + nu[:, None])                      # multipliers of the bound joints
        j = np.argmin(lam, axis=1)
        add = lam[np.arange(len(good)), j] < -1e-10
        free[good[add], j[add]] = True
        todo[good[~add]] = False
    return w


def _check(rotations, joints, vertices):
    r, p, v = np.shape(rotations), np.shape(joints), np.shape(vertices)
    if len(r) != 3 or r[2] != 4 or len(p) != 3 or p[2] != 3 or p[:2] != r[:2]:
        raise Deep4DError(f"classic LBS: joint rotations {r} and positions {p} are not (T, J, 4) and (T, J, 3)")
    if len(v) != 3 or v[2] != 3 or v[0] != r[0]:
        raise Deep4DError(f"classic LBS: vertices have shape {v}, expected ({r[0]}, V, 3)")
    if r[0] == 0 or v[1] == 0:
        raise Deep4DError("classic LBS: no frames or no vertices to fit")


class _Problem:
    """A capture's frames prepared for fitting rigs: unit rotations as matrices, the rest shape, each vertex's
    ``K`` nearest joints in it (nearest first) and its rest position in each of their frames."""

    def __init__(self, rotations, joints, vertices, rest_pose, K: int):
        _check(rotations, joints, vertices)
        q = np.asarray(rotations, dtype=np.float64)
        q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
        self.p = np.asarray(joints, dtype=np.float64)
        if not (np.isfinite(q).all() and np.isfinite(self.p).all()):
            raise Deep4DError("classic LBS: joint rotations or positions hold NaN or infinite values")
        self.R = quat.to_matrix(q)
        self.vertices = vertices
        v0, q0, p0 = (np.asarray(a, dtype=np.float64) for a in rest_pose)
        if not np.isfinite(v0).all():
            raise Deep4DError("classic LBS: the rest frame holds NaN or infinite vertices")
        self.rest = (v0, q0 / np.maximum(np.linalg.norm(q0, axis=-1, keepdims=True), 1e-12), p0)
        self.order = nearest_order(v0, p0, K)
        R0 = quat.to_matrix(self.rest[1])
        self.local = np.einsum("vkji,vkj->vki", R0[self.order], v0[:, None, :] - p0[self.order])

    def stats(self, frames=None) -> _Stats:
        return _Stats(self.R, self.p, self.vertices, self.order, frames)

    def rig(self, stats: _Stats, k: int, iterations: int = FISTA_ITERATIONS) -> ClassicLbs:
        """The rig with each vertex on its ``k`` nearest joints, fitted to the frames of ``stats``."""
        G, b = stats.equations(self.order, self.local, k)
        if not (np.isfinite(G).all() and np.isfinite(b).all()):
            raise Deep4DError("classic LBS: the vertices hold NaN or infinite values")
        w = simplex_least_squares(G, b, iterations)
        cols = self.order[:, :k]
        by_index = np.argsort(cols, axis=1)
        v0, q0, p0 = self.rest
        return ClassicLbs(np.take_along_axis(w, by_index, axis=1), np.take_along_axis(cols, by_index, axis=1),
                          v0, q0, p0, 0)


def fit_classic_lbs(rotations, joints, vertices, k: int = 4, rest: int = 0,
                    iterations: int = FISTA_ITERATIONS, rest_pose=None) -> ClassicLbs:
    """Fit the convex rig with ``k`` joints per vertex on frames (T, J, 4), (T, J, 3), (T, V, 3) (any
    array-like for the vertices: read in chunks of frames).  ``rest``: the index of the rest frame, or
    ``rest_pose`` (vertices (V, 3), rotations (J, 4), joints (J, 3)) a rest shape from elsewhere.

    Measured on the demo capture (4 motions) under five unseen mocap clips, k = 6: the first frame as the rest
    shape gives 35.3 / 16.7 / 24.4 / 14.2 / 27.3 mm, the frame nearest the mean pose 35.6 / 17.8 / 24.2 / 14.6 /
    28.0 mm."""
    _check(rotations, joints, vertices)
    t0 = int(rest)
    if rest_pose is None:
        rest_pose = (np.asarray(vertices[t0]), np.asarray(rotations)[t0], np.asarray(joints)[t0])
    problem = _Problem(rotations, joints, vertices, rest_pose, k)
    rig = problem.rig(problem.stats(), problem.order.shape[1], iterations)
    rig.rest_index = t0
    return rig


def _fold_labels(sequences, T: int, blocks: int = 5) -> np.ndarray:
    if sequences is not None:
        names = np.asarray(sequences)
        if len(np.unique(names)) >= 2:
            return np.unique(names, return_inverse=True)[1]
    return np.minimum(np.arange(T) * blocks // max(T, 1), blocks - 1)


def _dense(rig: ClassicLbs) -> np.ndarray:
    W = np.zeros((len(rig.rest), rig.num_joints))
    np.add.at(W, (np.arange(len(rig.rest))[:, None], rig.support), rig.weights)
    return W


class _Neighbours:
    """Sums over each vertex's mesh neighbours, as one gather and one ``reduceat`` (``edges`` (E, 2))."""

    def __init__(self, edges: np.ndarray, num_vertices: int):
        src = np.concatenate([edges[:, 0], edges[:, 1]])
        dst = np.concatenate([edges[:, 1], edges[:, 0]])
        order = np.argsort(src, kind="stable")
        self.src, self.dst = src[order], dst[order]
        self.count = np.bincount(self.src, minlength=num_vertices).astype(np.float64)
        self.has = np.flatnonzero(self.count > 0)
        self.starts = np.searchsorted(self.src, self.has)

    def step(self, W: np.ndarray) -> np.ndarray:
        """One iteration: half a vertex's own weights and half its neighbours' mean (isolated vertices keep
        theirs)."""
        out = W.copy()
        if len(self.has):
            sums = np.add.reduceat(W[self.dst], self.starts, axis=0)
            out[self.has] = 0.5 * W[self.has] + 0.5 * sums / self.count[self.has, None]
        return out


def _smoothed_levels(W: np.ndarray, neighbours: _Neighbours, levels) -> dict:
    """{n: W after n iterations} for every n of ``levels``, each continuing from the last."""
    out, done, cur = {}, 0, W
    for n in sorted(set(int(v) for v in levels)):
        for _ in range(n - done):
            cur = neighbours.step(cur)
        done = n
        out[n] = cur
    return out


def _from_dense(rig: ClassicLbs, W: np.ndarray) -> ClassicLbs:
    W = np.where(W < 1e-4, 0.0, W)
    W /= W.sum(axis=1, keepdims=True)
    k = int(max(1, np.count_nonzero(W, axis=1).max()))
    support = np.sort(np.argsort(-W, axis=1, kind="stable")[:, :k], axis=1)
    return ClassicLbs(np.take_along_axis(W, support, axis=1), support, rig.rest, rig.rest_rotations,
                      rig.rest_joints, rig.rest_index, rig.cv)


def smooth_weights(rig: ClassicLbs, edges: np.ndarray, iterations) -> ClassicLbs:
    """The rig with its weights smoothed over the mesh: ``iterations`` times (an int, or one per vertex: each
    connected piece of the mesh takes its own) each vertex's weights become half its own and half the mean of
    its neighbours' (``edges`` (E, 2)).  Averages of convex weights stay convex; each vertex keeps the joints
    whose smoothed weight is at least 1e-4 of the total (renormalised), so the support may widen.  Within a
    piece of cloth neighbouring vertices then follow their joints alike and its edges are not stretched
    between joints that move apart (measured on the demo's sleeves under five unseen mocap clips: stretch
    p99.9 0.62-1.38 unsmoothed, 0.34-1.01 after 20 iterations, and RMSE 1-12 % lower), while a rigid limb is
    best left as fitted."""
    levels = np.broadcast_to(np.asarray(iterations, dtype=np.int64), (len(rig.rest),))
    if not len(edges) or not levels.any():
        return rig
    return _from_dense(rig, _select(_smoothed_levels(_dense(rig), _Neighbours(edges, len(rig.rest)),
                                                     np.unique(levels)), levels))


def _select(smoothed: dict, levels: np.ndarray) -> np.ndarray:
    """Each vertex's row from the smoothing level it takes."""
    out = np.empty_like(next(iter(smoothed.values())))
    for n, W in smoothed.items():
        rows = levels == n
        out[rows] = W[rows]
    return out


def _rigs_by_level(rig: ClassicLbs, neighbours, levels) -> dict:
    """{n: the rig smoothed n iterations} for every level (0: the rig itself)."""
    if neighbours is None:
        return {0: rig}
    return {n: (rig if n == 0 else _from_dense(rig, W))
            for n, W in _smoothed_levels(_dense(rig), neighbours, levels).items()}


def mesh_pieces(edges: np.ndarray, num_vertices: int) -> np.ndarray:
    """(V,) the connected piece of the mesh each vertex is in (the smallest vertex index of its piece)."""
    label = np.arange(num_vertices)
    if not len(edges):
        return label
    while True:
        low = np.minimum(label[edges[:, 0]], label[edges[:, 1]])
        new = label.copy()
        np.minimum.at(new, edges[:, 0], low)
        np.minimum.at(new, edges[:, 1], low)
        new = new[new]                        # jump along chains
        if np.array_equal(new, label):
            return label
        label = new


SMOOTHING_CANDIDATES = (0, 5, 10, 20, 40, 80)
SMOOTH_TOLERANCE = 1.02        # "smooth": the least held-out stretch among levels within 2 % of the lowest error


def _piece_stretch(pred, edges, log_ref, edge_piece, pieces) -> list:
    """Per piece, the stretch of its edges over the frames ``pred`` (float32, flat)."""
    from ..evaluation.metrics import edge_stretch
    st = edge_stretch(pred, edges, log_ref).astype(np.float32)
    return [st[:, edge_piece == c].ravel() for c in range(pieces)]


def choose_classic_lbs(rotations, joints, vertices, sequences=None, candidates=K_CANDIDATES,
                       progress=None, faces=None, smoothing=SMOOTHING_CANDIDATES, prefer: str = "accurate"
                       ) -> ClassicLbs:
    """The rig with ``k`` (and, given the mesh's ``faces``, the weight smoothing of :func:`smooth_weights`,
    per connected piece of the mesh) chosen by cross-validation over the training motions: each sequence of
    ``sequences`` (T,) (a name per frame) held out in turn (5 contiguous blocks when there is one sequence), the
    rig fitted on the others (from sums over each fold's frames, :class:`_Stats`: one pass over the frames
    for every fold and k), the held-out frames' squared errors summed; ``k`` is the one with the lowest
    total (unsmoothed; the fewest joints within 0.1 %), then each piece takes its smoothing.  ``prefer``:
    ``"accurate"`` (a baseline: the least smoothing within 0.1 % of the piece's lowest error) or ``"smooth"``
    (a base to build on: among the levels within 2 % of it, the one whose held-out frames' edges stretch
    least, p99.9 of :data:`deep4d_addon.evaluation.metrics.STRETCH`; its surface then stretches like the capture's on
    motion never seen, at about the same held-out error).  ``cv`` on the result records the RMSE of each
    choice."""
    _check(rotations, joints, vertices)
    J = np.shape(joints)[1]
    ks = sorted({min(int(k), J) for k in candidates if int(k) >= 1})
    edges = None
    if faces is not None and len(faces):
        from ..evaluation.metrics import mesh_edges
        edges = mesh_edges(faces)
    levels = sorted({int(n) for n in smoothing} | {0}) if edges is not None else [0]
    neighbours = _Neighbours(edges, np.shape(vertices)[1]) if edges is not None else None
    T, NV = np.shape(joints)[0], np.shape(vertices)[1]
    folds = _fold_labels(sequences, T)
    labels = np.unique(folds)
    V = np.asarray(vertices)          # the folds index frames in any order: one array, read once
    rot, pos = np.asarray(rotations), np.asarray(joints)
    # One rest shape for every fold, the first frame's, as a rigger builds the rig once (the held-out fold
    # that holds it still has its other frames predicted from it, never fitted on).
    problem = _Problem(rot, pos, V, (V[0], rot[0], pos[0]), max(ks))
    held = {f: np.flatnonzero(folds == f) for f in labels}
    fold_stats = {f: problem.stats(held[f]) for f in labels}
    total = fold_stats[labels[0]]
    for f in labels[1:]:
        total = total + fold_stats[f]
    steps, step = len(labels) * (len(ks) + 1), 0
    err_k, rigs, count = np.zeros(len(ks)), {}, 0
    for f in labels:
        keep = total - fold_stats[f]
        truth = np.asarray(V[held[f]], dtype=np.float64)
        count += truth.shape[0]
        for i, k in enumerate(ks):
            rigs[(f, k)] = problem.rig(keep, k)
            d = rigs[(f, k)].predict(rot[held[f]], pos[held[f]]) - truth
            err_k[i] += float(np.einsum("tvc,tvc->", d, d))
            step += 1
            if progress is not None:
                progress("classic LBS", step, steps)
    i_k = min(i for i in range(len(ks)) if err_k[i] <= err_k.min() * (1 + 1e-3) + 1e-18)
    k = ks[i_k]
    pieces = mesh_pieces(edges, NV) if edges is not None else np.zeros(NV, dtype=np.int64)
    ids, piece_of = np.unique(pieces, return_inverse=True)
    err = np.zeros((len(levels), NV))
    want_stretch = prefer == "smooth" and edges is not None
    if want_stretch:
        from ..evaluation.metrics import log_reference, reference_from
        log_ref = log_reference(reference_from([(V, np.arange(0, T, 4))], edges))     # every 4th frame
        edge_piece = piece_of[edges[:, 0]]
        values = [[[] for _ in range(len(ids))] for _ in levels]
    for f in labels:
        truth = np.asarray(V[held[f]], dtype=np.float64)
        by_level = _rigs_by_level(rigs[(f, k)], neighbours, levels)
        for j, n in enumerate(levels):
            pred = by_level[n].predict(rot[held[f]], pos[held[f]])
            d = pred - truth
            err[j] += np.einsum("tvc,tvc->v", d, d)
            if want_stretch:
                for c, v in enumerate(_piece_stretch(pred, edges, log_ref, edge_piece, len(ids))):
                    values[j][c].append(v)
        step += 1
        if progress is not None:
            progress("classic LBS", step, steps)
    pe = np.zeros((len(levels), len(ids)))
    np.add.at(pe, (slice(None), piece_of), err)
    best = pe.min(axis=0)
    if want_stretch:
        stretch = np.array([[float(np.quantile(np.concatenate(values[j][c]), 0.999)) if sum(v.size for v in
                             values[j][c]) else 0.0 for c in range(len(ids))] for j in range(len(levels))])
        ok = pe <= best * SMOOTH_TOLERANCE + 1e-18
        choice = np.argmin(np.where(ok, stretch, np.inf), axis=0)
    else:
        ok = pe <= best * (1 + 1e-3) + 1e-18
        choice = np.argmax(ok, axis=0)                                              # the least
    per_vertex = np.asarray(levels)[choice][piece_of]
    rig = problem.rig(total, k)
    rig = smooth_weights(rig, edges, per_vertex) if edges is not None else rig
    n_values = max(count * NV, 1)
    used, used_count = np.unique(np.asarray(levels)[choice], return_counts=True)
    rig.cv = {"k": int(k), "folds": int(len(labels)), "prefer": prefer,
              "smoothing": {"pieces": int(len(ids)),
                            "iterations": {str(int(n)): int(c) for n, c in zip(used, used_count)},
                            "meaning": "how many connected pieces of the mesh took each number of iterations"},
              "rmse_by_k": {str(kk): float(np.sqrt(e / n_values)) for kk, e in zip(ks, err_k)},
              "rmse_by_smoothing": {str(n): float(np.sqrt(err[j].sum() / n_values)) for j, n in enumerate(levels)},
              "rmse": float(np.sqrt(pe[choice, np.arange(len(ids))].sum() / n_values)),
              "held_out": "sequence" if len(labels) >= 2 and sequences is not None
              and len(np.unique(np.asarray(sequences))) >= 2 else "contiguous blocks"}
    return rig
