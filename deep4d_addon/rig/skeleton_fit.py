"""Fit an articulated skeleton and its skinning to a mesh sequence (issue 25, the solve; numpy only).

Given frames (T, V, 3) of one mesh, a joint hierarchy placed on one *rest* frame (a :class:`Template`: names,
parents, rest joint positions; :mod:`.skeleton_fit_template` places the humanoid one or reads a BVH), it
estimates constant bone lengths, per-frame world joint positions and rotations, and convex sparse weights
such that classic linear blend skinning of the rest frame (:mod:`.classic_lbs`) reproduces the sequence:

    v_i(t) = sum_j w_ij (R_j(t) (v_i(r) - c_j) + p_j(t)),   p_j(t) = p_parent(t) + R_parent(t) (c_j - c_parent)

(``r`` the rest frame, ``c_j`` the rest joints, ``R_j(r) ~ I``: the rest frame is the rest pose).  A bone's
transform is ``x -> R_j x + d_j``; joint ``j`` is where its parent's transform carries ``c_j``, so the
hierarchy and the bone lengths hold exactly on every frame.

The solve alternates, as skinning decompositions do (SSDR, Le & Deng 2012; with a skeleton, 2014):

1. **bone transforms**, bone by bone, parents first, per frame by weighted Procrustes (Kabsch): the targets
   are what the other bones leave of each vertex (``(v_i - sum_{k != j} w_ik T_k v_i(r)) / w_ij``), weighted
   ``w_ij^2`` times the vertex's robustness; the root is a free rigid fit, every other bone a rotation about
   its joint, where its parent put it.  Temporal smoothness: each frame's cross-covariance is blended with its
   neighbours' in the same sequence (a Gaussian of :data:`SMOOTH_FRAMES` frames) before the SVD (on the exact
   LBS test rig, 0.7 frames doubled the joints' error: it is kept light);
2. **joint centres** (user templates, :attr:`Template.refine`): free rigid fits of every bone, then the rest
   joints (and each frame's root translation) that best explain the frames given those rotations and the
   weights, a linear least squares (:meth:`_Solver.solve_centres`), pulled towards the template by
   :data:`CENTRE_PRIOR` and at most :data:`MAX_SHIFT` from it;
   **pivots** (:attr:`Template.pivots`: the humanoid's hip joints), after the alternation: free rigid fits of
   every bone, each named joint moved to the point its parent's and its own transform carry alike over all
   frames (:meth:`_Solver.solve_pivots`), then two pivoted sweeps and the weights again, :data:`PIVOT_ROUNDS`
   times.  On the synthetic demo (seed 1) this moves the hip joints from 18-20 mm to 7-13 mm of the truth
   and the retargeted feet from ~20 to ~13 mm; applied to every joint it also moved the elbows and
   shoulders (under sleeves) away from theirs, so the humanoid names only the hips;
3. **weights**: :func:`deep4d_addon.rig.classic_lbs.fit_classic_lbs` on the training frames, then each vertex's
   robustness ``1 / (1 + (e_i / (2 median e))^2)`` from its RMS error ``e_i``: loose cloth, which no rig
   follows, gets little say in where the bones go.

The final rig is :func:`deep4d_addon.rig.classic_lbs.choose_classic_lbs` on the training frames (k and weight
smoothing by cross-validation); its RMSE on the held-out frames (contiguous blocks of every sequence, the
transforms there solved from those frames' meshes with the training weights) is the fit's check.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import classic_lbs, quat
from ..core.errors import Deep4DError
from .skeleton import check_hierarchy

__all__ = ["Template", "SkeletonFit", "fit_skeleton", "held_out_frames", "MIN_FRAMES"]

MIN_FRAMES = 10             # fewer frames cannot show every joint bending
SMOOTH_FRAMES = 0.3         # sigma, frames, of the temporal blend of the Procrustes cross-covariances
CENTRE_PRIOR = 1e-3         # a joint's pull towards its template position, of the joints' mean curvature
ROBUST_QUANTILE = 0.5       # robustness scale: twice this quantile of the vertices' RMS errors
MIN_WEIGHT = 0.02           # a vertex takes part in a bone's Procrustes from this weight up
MAX_SHIFT = 0.05           # of the template's size (a person: ~9 cm): the farthest the motion moves a joint
ITERATIONS = 8              # with joint refinement (a user template); 5 without (the humanoid)
CENTRE_ITERATIONS = 8       # On the synthetic demo (seed 1) the refinement pulls the humanoid's joints from
                            # 17.7 to 57.3 mm mean error over all frames (the LBS-best joints of a body in loose
                            # clothes are not its skeleton's), while it recovers an exact LBS rig from a
                            # template 2 cm off to within 2 mm: it is for user templates.
WEIGHT_K = 4
PIVOT_ROUNDS = 2            # rounds of the pivot refinement (the humanoid): free fits, pivots, hierarchical sweeps
PIVOT_MIN = 0.3             # rad: a joint whose two bones turn less than this relative to each other (RMS over
                            # frames, about their best-seen axis) is not moved: on the synthetic demo the spine,
                            # neck, clavicles, ankles and toes (0.09-0.26), whose free fits are noise under cloth
PIVOT_FLOOR = 0.1           # rad: a direction seen turning less than this is held near the placed position
PIVOT_PRIOR = 0.05          # and every direction is pulled towards it by this fraction of the best-seen one


@dataclass
class Template:
    """A skeleton placed on the rest frame: ``joints`` (J, 3) world positions there, parents before children,
    ``ends`` {leaf index: (3,) where its bone ends} (optional), ``kind`` "humanoid" or "user".
    ``root_rule``: for a humanoid, (left thigh, right thigh, offset): the root is put back at the thighs' midpoint
    plus that offset after every joint refinement (no motion can place the root: it pivots nothing).
    ``refine``: whether the motion moves the joints (a user template: yes; the humanoid, placed inside the
    volume by the mesh's own cross-sections: no, see :data:`CENTRE_ITERATIONS`).
    ``pivots``: joints whose placement the template is least sure of, moved after the solve to the point their
    parent's and their own bone turn about (:meth:`_Solver.solve_pivots`); the humanoid's hip joints, which
    its thigh cross-sections put 1-2 cm lateral of where the legs pivot (the femoral heads sit medial of the
    thighs' centres)."""
    names: list
    parents: list
    joints: np.ndarray
    ends: dict = field(default_factory=dict)
    kind: str = "user"
    root_rule: tuple | None = None
    quality: float = 0.0
    refine: bool = True             # move the joints to where the motion puts them (see the module docstring)
    pivots: tuple = ()              # joints moved to their two bones' rotation centre (:meth:`_Solver.solve_pivots`)

    def __post_init__(self):
        self.joints = np.asarray(self.joints, dtype=np.float64).reshape(-1, 3)
        check_hierarchy(self.names, self.parents, len(self.joints), "skeleton fit",
                        "the template's names, parents and joints", item="template joint")


@dataclass
class SkeletonFit:
    names: list
    parents: list
    rest_joints: np.ndarray         # (J, 3) on the rest frame
    joints: np.ndarray              # (T, J, 3) world
    rotations: np.ndarray           # (T, J, 4) world (w, x, y, z), about identity on the rest frame
    rig: classic_lbs.ClassicLbs     # weights over the rest frame (its vertices, identity rotations, rest_joints)
    rest_index: int
    train: np.ndarray               # (T,) bool: the frames the weights were fitted on
    report: dict

    @property
    def offsets(self) -> np.ndarray:
        """(J, 3) each joint's rest offset from its parent (the root's: its rest position)."""
        off = self.rest_joints.copy()
        for j, p in enumerate(self.parents):
            if p >= 0:
                off[j] = self.rest_joints[j] - self.rest_joints[p]
        return off


def held_out_frames(sequence_ids: np.ndarray, every: int = 5) -> np.ndarray:
    """(T,) bool: the held-out frames, every ``every``-th contiguous block of each sequence (blocks of a tenth
    of the sequence, 2 to 10 frames), the last block of each group of ``every``."""
    seq = np.asarray(sequence_ids)
    out = np.zeros(len(seq), dtype=bool)
    for s in np.unique(seq):
        idx = np.flatnonzero(seq == s)
        block = int(np.clip(len(idx) // 10, 2, 10))
        out[idx] = (np.arange(len(idx)) // block) % every == every - 1
    return out


# -- Procrustes ------------------------------------------------------------------------------------------

def _rotation_from(H: np.ndarray) -> np.ndarray:
    """(..., 3, 3) the rotations R maximising tr(R H) (H = sum a u y^T, so R u ~ y)."""
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
    d = np.where(d == 0, 1.0, d)
    V = V.copy()
    V[..., :, 2] *= d[..., None]
    return V @ np.swapaxes(U, -1, -2)


class _TimeBlend:
    """Blends per-frame arrays with their neighbours in the same sequence (Gaussian, ``sigma`` frames)."""

    def __init__(self, sequence_ids: np.ndarray, sigma: float):
        seq = np.asarray(sequence_ids)
        T = len(seq)
        self.terms = []
        if sigma <= 0:
            return
        for k in range(1, int(np.ceil(2.5 * sigma)) + 1):
            g = float(np.exp(-0.5 * (k / sigma) ** 2))
            for s in (k, -k):
                src = np.arange(T) + s
                ok = (src >= 0) & (src < T)
                ok[ok] &= seq[src[ok]] == seq[ok]
                self.terms.append((g, np.flatnonzero(ok), src[ok]))

    def __call__(self, A: np.ndarray) -> np.ndarray:
        if not self.terms:
            return A
        out = A.copy()
        norm = np.ones(len(A))
        for g, dst, src in self.terms:
            out[dst] += g * A[src]
            norm[dst] += g
        return out / norm.reshape((-1,) + (1,) * (A.ndim - 1))


class _Solver:
    """The state of one fit: frames X (T, V, 3), rest vertices U (V, 3), dense weights W (V, J), transforms
    R (T, J, 3, 3), D (T, J, 3) and their prediction P (T, V, 3)."""

    def __init__(self, X, rest_index, template: Template, sequence_ids, train, progress):
        self.X = X
        self.T, self.V = X.shape[:2]
        self.U = X[rest_index].copy()
        self.parents = list(template.parents)
        self.J = len(self.parents)
        self.C = template.joints.copy()
        self.C0 = template.joints.copy()
        self.template = template
        self.max_shift = MAX_SHIFT * float(np.ptp(self.C0, axis=0).max())
        self.blend = _TimeBlend(sequence_ids, SMOOTH_FRAMES)
        self.train = train
        self.progress = progress
        self.R = np.broadcast_to(np.eye(3), (self.T, self.J, 3, 3)).copy()
        self.D = np.zeros((self.T, self.J, 3))
        self.W = self._initial_weights()
        self.rho = np.ones(self.V)
        self.P = self.predict()

    # -- distances to the bones (segments from each joint to its children, or to its end) ------------------
    def bone_distances(self) -> np.ndarray:
        """(V, J) each rest vertex's distance to each bone."""
        segs = [[] for _ in range(self.J)]
        for j, p in enumerate(self.parents):
            if p >= 0:
                segs[p].append((self.C[p], self.C[j]))
        for j in range(self.J):
            if not segs[j]:
                end = self.template.ends.get(j)
                if end is None:
                    p = self.parents[j]
                    end = self.C[j] + (0.5 * (self.C[j] - self.C[p]) if p >= 0 else 0.0)
                segs[j].append((self.C[j], np.asarray(end, dtype=np.float64)))
        dist = np.full((self.V, self.J), np.inf)
        for j, ss in enumerate(segs):
            for a, b in ss:
                ab = b - a
                t = np.clip((self.U - a) @ ab / max(float(ab @ ab), 1e-18), 0.0, 1.0)
                dist[:, j] = np.minimum(dist[:, j], np.linalg.norm(self.U - a - t[:, None] * ab, axis=1))
        return dist

    def order(self, K: int = 8) -> np.ndarray:
        """(V, K) each vertex's bones, nearest first: the weights' candidates."""
        return np.argsort(self.bone_distances(), axis=1, kind="stable")[:, :min(K, self.J)]

    def _initial_weights(self) -> np.ndarray:
        """Each vertex wholly on its nearest bone."""
        W = np.zeros((self.V, self.J))
        W[np.arange(self.V), np.argmin(self.bone_distances(), axis=1)] = 1.0
        return W

    def predict(self, frames=None) -> np.ndarray:
        R, D = (self.R, self.D) if frames is None else (self.R[frames], self.D[frames])
        P = np.zeros((len(R), self.V, 3))
        for j in range(self.J):
            idx = np.flatnonzero(self.W[:, j] > 0)
            if len(idx):
                P[:, idx] += self.W[idx, j, None] * (np.einsum("tab,nb->tna", R[:, j], self.U[idx]) + D[:, j, None])
        return P

    def joint_positions(self) -> np.ndarray:
        """(T, J, 3): where each joint's parent carries it (the root: its own transform)."""
        out = np.empty((self.T, self.J, 3))
        for j, p in enumerate(self.parents):
            q = j if p < 0 else p
            out[:, j] = self.R[:, q] @ self.C[j] + self.D[:, q]
        return out

    # -- one sweep of bone transforms ------------------------------------------------------------------
    def sweep(self, pivoted: bool, label: str) -> None:
        for j, p in enumerate(self.parents):
            idx = np.flatnonzero(self.W[:, j] >= MIN_WEIGHT)
            w = self.W[idx, j]
            a = self.rho[idx] * w * w
            if pivoted and p >= 0:
                pivot = self.R[:, p] @ self.C[j] + self.D[:, p]                       # (T, 3)
            else:
                pivot = None
            if len(idx) < 3 or a.sum() <= 1e-12:
                R = self.R[:, p] if p >= 0 else self.R[:, j]
                D = (pivot - R @ self.C[j]) if pivot is not None else (self.D[:, p] if p >= 0 else self.D[:, j])
            else:
                u = self.U[idx]
                own = w[:, None] * (np.einsum("tab,nb->tna", self.R[:, j], u) + self.D[:, j, None])
                y = (self.X[:, idx] - self.P[:, idx] + own) / w[:, None]
                if pivot is None:
                    m0 = a @ u / a.sum()
                    mt = self.blend(np.einsum("n,tnc->tc", a, y) / a.sum())
                    H = np.einsum("n,ni,tnk->tik", a, u - m0, y - mt[:, None])
                    R = _rotation_from(self.blend(H))
                    D = mt - R @ m0
                else:
                    H = np.einsum("n,ni,tnk->tik", a, u - self.C[j], y - pivot[:, None])
                    R = _rotation_from(self.blend(H))
                    D = pivot - R @ self.C[j]
                new = w[:, None] * (np.einsum("tab,nb->tna", R, u) + D[:, None])
                self.P[:, idx] += new - own
            self.R[:, j], self.D[:, j] = R, D
            if self.progress is not None:
                self.progress(label, j + 1, self.J)

    # -- pivots: each joint where its two bones' free rigid motions agree ------------------------------------
    def solve_pivots(self) -> None:
        """Each joint of :attr:`Template.pivots` moved to the point its parent's and its own free rigid transforms (a :meth:`sweep` with
        ``pivoted=False`` before) carry alike over all frames, the rotation centre of the two bones:
        ``min_c sum_t |(R_p(t) - R_j(t)) c + d_p(t) - d_j(t)|^2``, one 3x3 least squares per joint, independent of
        the weights' blending (unlike :meth:`solve_centres`).  A hinge fixes no position along its axis, and a
        joint that barely bends none at all: every direction is pulled towards the placed joint by
        ``T`` :data:`PIVOT_FLOOR`^2 plus :data:`PIVOT_PRIOR` of the best-determined direction, a joint whose bones
        turn less than :data:`PIVOT_MIN` is left where it is, and no joint moves farther than :data:`MAX_SHIFT`.  The root (which pivots nothing) follows :attr:`Template.root_rule`."""
        T = self.T
        for j in self.template.pivots:
            p = self.parents[j]
            if p < 0:
                continue
            M = self.R[:, p] - self.R[:, j]                                   # (T, 3, 3)
            b = self.D[:, j] - self.D[:, p]
            A = np.einsum("tki,tkl->il", M, M)
            y = np.einsum("tki,tk->i", M, b)
            top = float(np.linalg.eigvalsh(A)[-1])
            if top < T * PIVOT_MIN ** 2:
                continue
            lam = PIVOT_PRIOR * top + T * PIVOT_FLOOR ** 2
            self._move_joint(j, np.linalg.solve(A + lam * np.eye(3), y + lam * self.C[j]))
        self._place_root()

    def _move_joint(self, j: int, c: np.ndarray) -> None:
        """Joint ``j`` to ``c``, at most :attr:`max_shift` from where the template placed it."""
        shift = c - self.C0[j]
        n = float(np.linalg.norm(shift))
        self.C[j] = self.C0[j] + (shift if n <= self.max_shift else shift * (self.max_shift / n))

    def _place_root(self) -> None:
        """The root joint by the template's rule (between two joints, plus an offset), where it has one."""
        rule = self.template.root_rule
        if rule is not None:
            left, right, offset = rule
            self.C[self.parents.index(-1)] = 0.5 * (self.C[left] + self.C[right]) + offset

    # -- joint centres: linear least squares given the rotations and the weights -------------------------------
    def solve_centres(self) -> None:
        """The rest joints (and every frame's root translation) that best explain the frames given the
        rotations and weights.  With ``M_a = R_parent(a) - R_a`` and ``s_ia`` vertex i's weight on a's subtree,
        ``v_i - sum_j w_ij R_j u_i = d_root + sum_a s_ia M_a c_a``: linear in the joints once the root's
        translation is eliminated frame by frame (robustness-weighted, pulled towards the template by
        :data:`CENTRE_PRIOR` of the mean curvature); the root joint itself is fixed by no motion."""
        J, rho = self.J, self.rho
        sub = np.zeros((J, J))
        for j in range(J):
            a = j
            while a >= 0:
                sub[j, a] = 1.0
                a = self.parents[a]
        S = self.W @ sub                                                   # (V, J)
        wsum = rho.sum()
        sbar = rho @ S / wsum
        Sc = S - sbar
        G = Sc.T @ (rho[:, None] * Sc)
        Rp = self.R[:, [max(p, 0) for p in self.parents]]
        M = Rp - self.R
        M[:, [j for j, p in enumerate(self.parents) if p < 0]] = 0.0
        y = self.X - self._rotated()
        ybar = np.einsum("v,tvc->tc", rho, y) / wsum
        Z = np.einsum("v,va,tvc->tac", rho, Sc, y - ybar[:, None])
        MM = np.einsum("taki,tbkl->abil", M, M)
        A = (G[:, :, None, None] * MM).transpose(0, 2, 1, 3).reshape(3 * J, 3 * J)
        b = np.einsum("taki,tak->ai", M, Z).reshape(-1)
        lam = max(CENTRE_PRIOR * float(np.trace(A)) / (3 * J), 1e-12)
        c = np.linalg.solve(A + lam * np.eye(3 * J), b + lam * self.C0.reshape(-1)).reshape(J, 3)
        for j, p in enumerate(self.parents):
            if p >= 0:
                self._move_joint(j, c[j])
        self._place_root()
        # The translations that go with them, root first.
        for j, p in enumerate(self.parents):
            if p < 0:
                self.D[:, j] = ybar - np.einsum("a,taik,ak->ti", sbar, M, self.C)
            else:
                self.D[:, j] = self.D[:, p] + M[:, j] @ self.C[j]
        self.P = self.predict()

    def _rotated(self) -> np.ndarray:
        """(T, V, 3) sum_j w_ij R_j u_i."""
        P = np.zeros((self.T, self.V, 3))
        for j in range(self.J):
            idx = np.flatnonzero(self.W[:, j] > 0)
            if len(idx):
                P[:, idx] += self.W[idx, j, None] * np.einsum("tab,nb->tna", self.R[:, j], self.U[idx])
        return P

    # -- weights ----------------------------------------------------------------------------------------
    def rotations_quat(self, frames=None) -> np.ndarray:
        R = self.R if frames is None else self.R[frames]
        return quat.from_matrix(R)

    def fit_weights(self, k: int = WEIGHT_K) -> None:
        tr = np.flatnonzero(self.train)
        rig = classic_lbs.fit_classic_lbs(self.rotations_quat(tr), self.joint_positions()[tr], self.X[tr], k=k,
                                          rest_pose=(self.U, quat.identity((self.J,)), self.C),
                                          order=self.order(k))
        W = np.zeros((self.V, self.J))
        np.add.at(W, (np.arange(self.V)[:, None], rig.support), rig.weights)
        self.W = np.where(W < 1e-6, 0.0, W)
        self.W /= self.W.sum(axis=1, keepdims=True)
        self.P = self.predict()
        e = np.sqrt(np.mean(np.sum((self.P[tr] - self.X[tr]) ** 2, axis=-1), axis=0))
        scale = 2.0 * max(float(np.quantile(e, ROBUST_QUANTILE)), 1e-9)
        self.rho = 1.0 / (1.0 + (e / scale) ** 2)


def _check_frames(X, rest_index, sequence_ids) -> None:
    if X.ndim != 3 or X.shape[2] != 3:
        raise Deep4DError(f"skeleton fit: frames have shape {X.shape}, expected (T, V, 3)")
    if X.shape[0] < MIN_FRAMES:
        raise Deep4DError(f"skeleton fit: the capture has {X.shape[0]} frames; fitting a skeleton needs at least "
                          f"{MIN_FRAMES} (frames in which the joints bend)")
    if not np.isfinite(X).all():
        raise Deep4DError("skeleton fit: the frames hold NaN or infinite vertices")
    if not 0 <= rest_index < X.shape[0]:
        raise Deep4DError(f"skeleton fit: rest frame {rest_index} is outside 0..{X.shape[0] - 1}")
    if len(sequence_ids) != X.shape[0]:
        raise Deep4DError("skeleton fit: one sequence id a frame is needed")


def fit_skeleton(frames, template: Template, rest_index: int, sequence_ids=None, *, faces=None,
                 iterations: int | None = None, held_out=None, progress=None) -> SkeletonFit:
    """Fit ``template`` (placed on frame ``rest_index``) to ``frames`` (T, V, 3); see the module docstring.

    ``sequence_ids`` (T,): which sequence each frame is in (temporal smoothing stops at their boundaries, the
    held-out blocks are per sequence, the weights' cross-validation leaves one out); ``faces`` (F, 3) lets the
    final rig smooth its weights over the mesh where cross-validation says so; ``held_out`` (T,) bool
    replaces :func:`held_out_frames`.  ``progress(stage, done, total)`` is called often (a cancel point)."""
    X = np.asarray(frames, dtype=np.float64)
    seq = np.zeros(len(X), dtype=np.int64) if sequence_ids is None else np.asarray(sequence_ids)
    _check_frames(X, int(rest_index), seq)
    r = int(rest_index)
    held = held_out_frames(seq) if held_out is None else np.asarray(held_out, dtype=bool).copy()
    held[r] = False
    train = ~held
    s = _Solver(X, r, template, seq, train, progress)
    if iterations is None:
        iterations = ITERATIONS if template.refine else 5
    for it in range(int(iterations)):
        if template.refine and it < CENTRE_ITERATIONS:
            s.sweep(False, f"fit skeleton {it + 1}/{iterations}: joints")
            s.solve_centres()
        s.sweep(True, f"fit skeleton {it + 1}/{iterations}: bones")
        s.sweep(True, f"fit skeleton {it + 1}/{iterations}: bones")
        s.fit_weights()
        if progress is not None:
            progress("fit skeleton", it + 1, iterations)
    if template.pivots and not template.refine:
        for k in range(PIVOT_ROUNDS):
            s.sweep(False, f"fit skeleton: pivots {k + 1}/{PIVOT_ROUNDS}")
            s.solve_pivots()
            s.sweep(True, f"fit skeleton: pivots {k + 1}/{PIVOT_ROUNDS}, bones")
            s.sweep(True, f"fit skeleton: pivots {k + 1}/{PIVOT_ROUNDS}, bones")
            s.fit_weights()
    joints = s.joint_positions()
    rot = s.rotations_quat()
    # The final rig: k and weight smoothing chosen by cross-validation on the training frames, the rest frame
    # first (choose_classic_lbs takes the first frame it is given as the rest shape).
    tr = np.concatenate([[r], np.flatnonzero(train & (np.arange(len(X)) != r))])
    rig = classic_lbs.choose_classic_lbs(rot[tr], joints[tr], X[tr], sequences=seq[tr], faces=faces,
                                         candidates=(1, 2, 3, 4, 6), smoothing=(0,), progress=progress,
                                         order=s.order(6))
    rig.rest_index = r
    report = _report(X, rig, rot, joints, held, s.rho)
    return SkeletonFit(list(template.names), list(template.parents), s.C.copy(), joints, rot, rig, r, train,
                       report)


def _report(X, rig, rot, joints, held, rho) -> dict:
    """Held-out RMSE, per region (the vertices weighted most to each joint), and the robust weights' summary."""
    ho = np.flatnonzero(held)
    out = {"held_out_frames": int(len(ho)), "training_frames": int(len(X) - len(ho))}
    if not len(ho):
        out["held_out_rmse"] = None
        return out
    pred = rig.predict(rot[ho], joints[ho])
    sq = np.sum((pred - X[ho]) ** 2, axis=-1)                        # (H, V)
    out["held_out_rmse"] = float(np.sqrt(sq.mean()))
    dense = np.zeros((rig.rest.shape[0], rig.num_joints))
    np.add.at(dense, (np.arange(len(dense))[:, None], rig.support), rig.weights)
    owner = np.argmax(dense, axis=1)
    per = {}
    for j in np.unique(owner):
        per[int(j)] = float(np.sqrt(sq[:, owner == j].mean()))
    out["held_out_rmse_by_joint"] = per
    out["down_weighted_vertices"] = int(np.count_nonzero(rho < 0.2))
    out["k"] = rig.cv.get("k") if rig.cv else rig.k
    return out
