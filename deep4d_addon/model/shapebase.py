"""The base of the ``corrective`` Pose2Shape: the mesh a frame's pose gives before anything is learnt, and the
frames the learnt corrective lives in (numpy only: training, export checks, eval and tests share it).

A corrective model decodes a frame from its **code**: the 128-d latent ``mu`` followed by the **pose code**,
what the base needs (see :func:`pose_code`):

``lbs`` (captures with joint rotations)
    The pose code is every joint's rotation (w, x, y, z) and position in the root frame of the frame, 7J
    floats.  The base is the free-weight linear blend skinning of :mod:`deep4d_addon.rig.lbs` fitted on the
    training frames *in the root frame*, with a constant per vertex (a pseudo-joint that never moves):
    ``base_i = sum_j (R_j a_ij + p_j b_ij) + c_i``, each vertex with its own ridge penalty chosen by
    cross-validation over the training motions (:func:`fit_lbs_base`).  In the root frame the base does not depend on where the
    character stands, so it carries over to motions the capture never had.  The learnt corrective is an
    offset per vertex in a frame: ``v_i = base_i + R_k(i) (m_i + d_i(mu))``, by default the root frame
    (``R = I``); with the training setting ``corrective_frames: "joint"`` the frame of the joint the vertex
    moves most rigidly with on the training frames (:func:`rigid_frames`), so that a sleeve's fold follows
    the forearm it hangs from (measured no better on the demo, and slower to decode: training/config.py).
``linear`` (landmark captures: the pose is captured vertices, there are no rotations)
    The pose code is the root-frame landmark positions, 3J floats.  The base is ridge regression from them to
    the coefficients of the training meshes' principal components (penalty by cross-validation on the
    training frames), and the corrective adds to those coefficients.

The corrective is zero at ``mu = 0`` by construction, and the encoder scales ``mu`` by a **gate** that falls
from 1 to 0 with the distance of the pose from the nearest training pose (:func:`gate`), so far from what
was captured a corrective model decodes its base instead of inventing shape.  The gate's parameters are
chosen on the validation frames after training.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..rig import lbs, quat
from ..core.errors import Deep4DError

KINDS = ("lbs", "linear")
_CHUNK = 2_000_000          # float values handled at once


def base_kind(has_rotations: bool) -> str:
    return "lbs" if has_rotations else "linear"


def root_frame_pose(joints, rotations, root_position, root_rotation):
    """World joints (T, J, 3) [and rotations (T, J, 4)] -> root-frame positions (T, J, 3) [and rotations]."""
    joints = np.asarray(joints, dtype=np.float64)
    R = quat.to_matrix(np.asarray(root_rotation, dtype=np.float64))            # (T, 3, 3)
    p = np.einsum("tji,tik->tjk", joints - np.asarray(root_position, dtype=np.float64)[:, None, :], R)
    if rotations is None:
        return p, None
    h = quat.conjugate(np.asarray(root_rotation, dtype=np.float64))[:, None, :]
    q = quat.multiply(np.broadcast_to(h, np.shape(rotations)), np.asarray(rotations, dtype=np.float64))
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)                               # one hemisphere: w >= 0
    return p, q


def pose_code_dim(kind: str, joints: int) -> int:
    if kind not in KINDS:
        raise Deep4DError(f"pose code: unknown base {kind!r} (this Deep4D knows {', '.join(KINDS)})")
    return 7 * joints if kind == "lbs" else 3 * joints


def pose_code(kind: str, joints, rotations, root_position, root_rotation) -> np.ndarray:
    """(T, P) float32: what the base of a ``kind`` model needs of each frame (module docstring)."""
    if kind == "lbs" and rotations is None:
        raise Deep4DError("pose code: this model's base is skinned and needs joint rotations, which the motion "
                          "lacks")
    p, q = root_frame_pose(joints, rotations if kind == "lbs" else None, root_position, root_rotation)
    T = len(p)
    parts = ([q.reshape(T, -1)] if kind == "lbs" else []) + [p.reshape(T, -1)]
    return np.ascontiguousarray(np.concatenate(parts, axis=1), dtype=np.float32)


def split_code(kind: str, code: np.ndarray, joints: int):
    """Pose code (T, P) -> (rotations (T, J, 4) or None, positions (T, J, 3)), float64."""
    code = np.asarray(code, dtype=np.float64)
    T = len(code)
    if kind == "lbs":
        q = code[:, :4 * joints].reshape(T, joints, 4)
        q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
        return q, code[:, 4 * joints:].reshape(T, joints, 3)
    return None, code.reshape(T, joints, 3)


# -- the skinned base -----------------------------------------------------------------------------------

def _augmented(q, p):
    """The pose with the pseudo-joint appended (identity rotation, at the root): its ``a`` is the constant."""
    T = len(p)
    qa = np.concatenate([q, np.broadcast_to(quat.identity((1, 1)), (T, 1, 4))], axis=1)
    pa = np.concatenate([p, np.zeros((T, 1, 3))], axis=1)
    return qa, pa


@dataclass
class LbsBase:
    """``coefficients`` (4J, V) of the real joints, ``constant`` (V, 3), and ``frame`` (V,) int: the joint
    whose frame holds each vertex's corrective (J: the root frame)."""
    coefficients: np.ndarray
    constant: np.ndarray
    frame: np.ndarray
    joints: int
    penalty: np.ndarray | None = None      # (V,) the ridge penalty each vertex was fitted with (relative)
    support: np.ndarray | None = None      # (V, k) the joints a vertex is skinned to (coefficients zero elsewhere)
    rig: dict | None = None                # a classic rig's cross-validation (classic_lbs.ClassicLbs.cv)

    kind = "lbs"

    def predict(self, code) -> np.ndarray:
        q, p = split_code("lbs", code, self.joints)
        qa, pa = _augmented(q, p)
        C = np.concatenate([self.coefficients, np.zeros((4, self.coefficients.shape[1]))], axis=0)
        C[-4:-1] = self.constant.T
        return lbs.LbsModel(C).predict(qa, pa)

    def frame_rotations(self, code) -> np.ndarray:
        """(T, V, 3, 3) the rotation of each vertex's frame."""
        q, _ = split_code("lbs", code, self.joints)
        R = quat.to_matrix(q)
        Ra = np.concatenate([R, np.broadcast_to(np.eye(3), (len(R), 1, 3, 3))], axis=1)
        return Ra[:, self.frame]

    def to_local(self, code, offsets) -> np.ndarray:
        """World-minus-base offsets (T, V, 3) in the root frame -> each vertex's frame."""
        if (self.frame == self.joints).all():          # every vertex in the root frame
            return np.asarray(offsets, dtype=np.float64)
        R = self.frame_rotations(code)
        return np.einsum("tvji,tvj->tvi", R, np.asarray(offsets, dtype=np.float64))

    def from_local(self, code, local) -> np.ndarray:
        if (self.frame == self.joints).all():
            return np.asarray(local, dtype=np.float64)
        R = self.frame_rotations(code)
        return np.einsum("tvij,tvj->tvi", R, np.asarray(local, dtype=np.float64))


RIDGE_GRID = np.logspace(-7, 1, 9)      # penalties tried per vertex, relative to the design's mean eigenvalue


def fit_lbs_base(code: np.ndarray, vertices: np.ndarray, joints: int, folds=None, joint_frames: bool = True,
                 skin_joints: int | None = None) -> LbsBase:
    """Fit the skinned base on training frames: ``code`` (T, 7J) pose codes, ``vertices`` (T, V, 3) root frame.

    Each vertex gets its own ridge penalty, chosen by cross-validation over ``folds`` (T,) (the training
    frames' sequences, or contiguous blocks: held-out motion, not held-out frames), centred so that a strong
    penalty shrinks the vertex towards its mean position rather than to zero.  ``joint_frames``: give every
    vertex the frame of the joint it rides on (:func:`rigid_frames`), else the root frame.  ``skin_joints``
    k: each vertex is then refitted on its k nearest joints (with the penalty chosen for it), as skinning
    usually is: measured on the demo under five unseen mocap clips (the whole model, k = 4 against all
    joints), 18-66 mm per motion against 33-86 mm, hands 0.0-0.8 mm against 11-25 mm.  A vertex that rides on a bone
    keeps a weak penalty and is skinned; loose cloth, which free skinning weights fit on the training poses
    but throw about on others, gets a strong one and stays near its mean shape in the root frame (measured on
    the demo's tunic under unseen mocap: 59-112 mm from the mean against 205-358 mm from the free fit).
    """
    q, p = split_code("lbs", code, joints)
    T = len(q)
    V = np.shape(vertices)[1]
    A = lbs._design(q, p)                                                   # (T, 3, n)
    n = A.shape[-1]
    A_mean = A.mean(axis=0)                                                 # (3, n)
    Ac = (A - A_mean).reshape(3 * T, n)
    G = Ac.T @ Ac
    scale = max(float(np.trace(G)) / n, 1e-12)
    folds = _folds(T) if folds is None else np.asarray(folds)
    labels = np.unique(folds)
    held = []                 # per fold: its rows, the design's eigenvectors without it, and its design in them
    if len(labels) >= 2:
        for f in labels:
            rows = np.repeat(folds == f, 3)
            evals, Q = np.linalg.eigh(G - Ac[rows].T @ Ac[rows])
            held.append((rows, np.maximum(evals, 0.0), Q, Ac[rows] @ Q))
    evals, Q = np.linalg.eigh(G)
    evals = np.maximum(evals, 0.0)
    X = np.empty((n, V))
    constant = np.empty((V, 3))
    choice = np.zeros(V, dtype=np.int64)
    k_skin = min(int(skin_joints), joints) if skin_joints else None
    skin_joints = k_skin
    support = np.zeros((V, k_skin or 1), dtype=np.int64)
    step = max(1, _CHUNK // max(3 * T, 1))
    for s in range(0, V, step):         # vertices a chunk at a time: a paper-scale capture is never copied whole
        Y = np.asarray(vertices[:, s:s + step], dtype=np.float64).transpose(0, 2, 1)     # (T, 3, v)
        Y_mean = Y.mean(axis=0)
        Yc = (Y - Y_mean).reshape(3 * T, -1)
        B = Ac.T @ Yc
        if held:
            err = np.zeros((len(RIDGE_GRID), Yc.shape[1]))
            for rows, ev, Qf, AQ in held:
                QB = Qf.T @ (B - Ac[rows].T @ Yc[rows])
                for k, lam in enumerate(RIDGE_GRID):
                    err[k] += ((Yc[rows] - AQ @ (QB / (ev + lam * scale)[:, None])) ** 2).sum(axis=0)
            choice[s:s + step] = np.argmin(err, axis=0)
        QB = Q.T @ B
        for k in np.unique(choice[s:s + step]):
            cols = np.flatnonzero(choice[s:s + step] == k)
            X[:, s + cols] = Q @ (QB[:, cols] / (evals + RIDGE_GRID[k] * scale)[:, None])
        if skin_joints:
            near = np.linalg.norm(Y_mean.T[:, None, :] - p.mean(axis=0)[None], axis=-1)      # (v, J)
            support[s:s + step] = _refit_sparse(G, B, X[:, s:s + step], RIDGE_GRID[choice[s:s + step]] * scale,
                                                int(skin_joints), near)
        constant[s:s + step] = (Y_mean - A_mean @ X[:, s:s + step]).T
    frames = rigid_frames(q, p, vertices) if joint_frames else np.full(V, joints, dtype=np.int64)
    return LbsBase(np.ascontiguousarray(X), np.ascontiguousarray(constant), frames, joints, RIDGE_GRID[choice],
                   support if skin_joints else None)


def fit_classic_base(code: np.ndarray, vertices: np.ndarray, joints: int, sequences=None,
                     joint_frames: bool = False, faces=None) -> LbsBase:
    """The skinned base as a classic rig (:mod:`deep4d_addon.rig.classic_lbs`: convex weights over each vertex's
    k nearest joints smoothed over the mesh ``faces``, one rest shape, k and the smoothing by cross-validation
    over the training motions ``sequences`` (T,)),
    fitted in the root frame (a convex rig moves with a rigid motion of the whole, so it is the same rig) and
    written as the free base's coefficients with no constant."""
    from ..rig import classic_lbs
    q, p = split_code("lbs", code, joints)
    rig = classic_lbs.choose_classic_lbs(q, p, vertices, sequences, faces=faces, prefer="smooth")
    V = np.shape(vertices)[1]
    frames = rigid_frames(q, p, vertices) if joint_frames else np.full(V, joints, dtype=np.int64)
    return LbsBase(np.ascontiguousarray(rig.coefficients()), np.zeros((V, 3)), frames, joints, None, rig.support,
                   rig.cv)


def _refit_sparse(G, B, X, lam, k: int, near: np.ndarray) -> np.ndarray:
    """Refit the vertices of ``X`` (n, v) (in place) on the k joints nearest to each one's mean position
    (``near`` (v, J) distances), with its penalty ``lam`` (v,); returns those joints (v, k), sorted.

    Not the joints the full fit leans on most: a child joint's position is its parent's plus a turned offset,
    so the full (minimum-norm) fit spreads a vertex over joints that stand in for each other on the training
    poses and not on others (an exactly skinned capture: 11 mm on an unseen motion that way, 0.0 mm this way).
    """
    sup = np.sort(np.argsort(near, axis=1)[:, :k], axis=1)                     # (v, k)
    cols = (sup[:, :, None] * 4 + np.arange(4)).reshape(len(sup), -1)          # (v, 4k)
    Gs = G[cols[:, :, None], cols[:, None, :]] + lam[:, None, None] * np.eye(4 * k)
    Bs = np.take_along_axis(B.T, cols, axis=1)
    Xs = np.linalg.solve(Gs, Bs[..., None])[..., 0]
    X[:] = 0.0
    X[cols, np.arange(len(sup))[:, None]] = Xs
    return sup


def _folds(T: int, k: int = 5) -> np.ndarray:
    """Contiguous blocks of frames, for a capture with one motion."""
    return np.minimum(np.arange(T) * k // max(T, 1), k - 1)


def rigid_frames(q, p, vertices) -> np.ndarray:
    """(V,) for each vertex the joint (or J: the root frame) in whose frame it moves least over the frames:
    the smallest variance of ``R_j^T (v_i - p_j)``.

    That variance is ``sum_t |v_i - p_j|^2 - |sum_t R_j^T (v_i - p_j)|^2 / T`` (a rotation keeps lengths), so
    every vertex and joint comes from a few matrix products over the frames."""
    q = np.asarray(q, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    T, J = q.shape[:2]
    V = np.shape(vertices)[1]
    R = quat.to_matrix(q)                                                    # (T, J, 3, 3)
    Rs = np.ascontiguousarray(R.transpose(0, 2, 1, 3)).reshape(3 * T, 3 * J)  # [(t, k), (j, i)] = R[t, j, k, i]
    Ps = np.ascontiguousarray(p.transpose(0, 2, 1)).reshape(3 * T, J)       # [(t, k), j] = p[t, j, k]
    c = np.einsum("tjki,tjk->ji", R, p)                                      # sum_t R_j^T p_j
    spp = (p * p).sum(axis=(0, 2))                                           # sum_t |p_j|^2
    var = np.empty((J + 1, V))
    step = max(1, _CHUNK // max(3 * T, 1))
    for s in range(0, V, step):
        v = np.asarray(vertices[:, s:s + step], dtype=np.float64)               # (T, n, 3)
        vf = np.ascontiguousarray(v.transpose(1, 0, 2)).reshape(v.shape[1], 3 * T)
        a = (vf @ Rs).reshape(-1, J, 3) - c                                  # sum_t R_j^T (v - p_j)
        dist2 = (vf * vf).sum(axis=1)[:, None] - 2.0 * vf @ Ps + spp          # sum_t |v - p_j|^2
        var[:J, s:s + step] = (dist2 - (a * a).sum(axis=-1) / T).T
        var[J, s:s + step] = v.var(axis=0).sum(axis=-1) * T
    return np.argmin(var, axis=0).astype(np.int64)


# -- the linear base -----------------------------------------------------------------------------------

@dataclass
class LinearBase:
    """Ridge from the root-frame landmark positions (3J) to principal-component coefficients (K, metres):
    ``coefficients = code @ W + b``; the mesh is ``mean + coefficients @ components``."""
    W: np.ndarray
    b: np.ndarray
    mean: np.ndarray
    components: np.ndarray
    ridge_lambda: float

    kind = "linear"

    def coefficients_of(self, code) -> np.ndarray:
        return np.asarray(code, dtype=np.float64) @ self.W + self.b

    def predict(self, code) -> np.ndarray:
        c = self.coefficients_of(code)
        return (self.mean + c @ self.components).reshape(len(c), -1, 3)


def fit_linear_base(code: np.ndarray, mean: np.ndarray, components: np.ndarray, coefficients: np.ndarray) -> LinearBase:
    """``coefficients`` (T, K) of the training meshes on ``components`` (K, 3V, orthonormal) about ``mean``."""
    from .ridge import RIDGE_BIAS, RidgeCV
    r = RidgeCV().fit(np.asarray(code, dtype=np.float64), np.asarray(coefficients, dtype=np.float64))
    return LinearBase(r.W[:-1], r.W[-1] * RIDGE_BIAS, np.asarray(mean, np.float64), np.asarray(components, np.float64),
                      r.lam)


# -- the gate -------------------------------------------------------------------------------------------

def leave_one_out_distance(table) -> np.ndarray:
    """(M,) each training pose's distance to the nearest *other* training pose (the distance of
    ``metrics.nearest_pose_distance``: RMS over joints of root-frame joint positions, metres); 0 for one pose."""
    M = len(table)
    return held_out_motion_distance(table, np.arange(M)) if M > 1 else np.zeros(M)


def held_out_motion_distance(table, labels) -> np.ndarray:
    """(M,) each training pose's distance to the nearest training pose of *another* motion (``labels`` (M,)):
    how far the frames of a motion sit from what a model trained without it saw (every pose its own label:
    :func:`leave_one_out_distance`)."""
    P = np.asarray(table, dtype=np.float64)
    labels = np.asarray(labels)
    M = len(P)
    flat = P.reshape(M, -1)
    pp = (flat * flat).sum(axis=1)
    J = max(P.shape[1], 1)
    out = np.empty(M)
    for s in range(0, M, 1024):
        q = flat[s:s + 1024]
        d2 = pp[s:s + 1024, None] - 2.0 * q @ flat.T + pp[None, :]
        d2[labels[s:s + 1024, None] == labels[None, :]] = np.inf
        out[s:s + 1024] = np.sqrt(np.maximum(d2.min(axis=1), 0.0) / J)
    return out


REACH_WIDTHS = 3.0      # a gate is "shut" (below 1.2 %) this many widths past its start


def gate_reach(params: dict) -> float:
    width = params.get("width")
    if float(params.get("scale", 1.0)) == 0.0:
        return 0.0
    return np.inf if width is None else float(params.get("start", 0.0)) + REACH_WIDTHS * float(width)


HELD_OUT_QUANTILE = 0.1


def held_out_motion_candidates(loo: np.ndarray, cross: np.ndarray, quantile: float = HELD_OUT_QUANTILE
                               ) -> tuple[list, float]:
    """Gates for a skinned model trained on several motions, and the reach they are held to: shut
    (:func:`gate_reach`) by the ``quantile`` of the training frames' distances to the *other* motions
    (:func:`held_out_motion_distance`), where a motion the model never saw sits.  A corrective learnt on the
    training motions has not shown that it carries over to another (measured on the demo: fully open on
    five unseen mocap clips, it took the sleeves from 34-37 mm under the classic rig to 52-72 mm), so the
    validation frames, which lie among the training frames, choose among gates that fall back to the base
    before that distance: fall-offs starting at the median and the 90th percentile of the leave-one-out
    distances ``loo``, widths a half, one and two times the start, full and half strength, the base alone,
    and one reaching exactly the limit."""
    cap = float(np.quantile(cross, quantile))
    cands = [{"scale": 0.0, "width": None}]
    cands += _falloffs(loo, (np.median, lambda d: np.quantile(d, 0.9)), 1e-4, (1.0, 0.5))
    cands.append({"scale": 1.0, "start": 0.5 * cap, "width": 0.5 * cap / REACH_WIDTHS})
    return [c for c in cands if gate_reach(c) <= cap * (1 + 1e-9)], cap


def gate(distance, params: dict) -> np.ndarray:
    """The corrective's weight for poses at ``distance`` (metres) from the nearest training pose:
    ``scale * exp(-0.5 * (max(d - start, 0) / width)^2)`` (``width`` None: no fall-off)."""
    d = np.asarray(distance, dtype=np.float64)
    scale = float(params.get("scale", 1.0))
    width = params.get("width")
    if width is None:
        return np.full(d.shape, scale)
    x = np.maximum(d - float(params.get("start", 0.0)), 0.0) / float(width)
    return scale * np.exp(-0.5 * x * x)


def gate_candidates(loo: np.ndarray) -> list:
    """Gates worth trying on the validation frames, from the training poses' leave-one-out distances: no
    fall-off, and fall-offs starting at the median and the largest of those distances with widths of a half,
    one and two times that start; each at full and half strength, and the base alone (scale 0)."""
    return ([{"scale": 1.0, "width": None}, {"scale": 0.5, "width": None}, {"scale": 0.0, "width": None}]
            + _falloffs(loo, (np.median, np.max), 1e-4, (1.0, 0.5)))


def _falloffs(loo, statistics, floor: float, scales) -> list:
    """Fall-offs starting at each of ``statistics`` of the leave-one-out distances ``loo`` (at least
    ``floor``), with widths of a half, one and two times that start, at each of ``scales``; none where the
    distances are empty or not finite."""
    loo = np.asarray(loo, dtype=np.float64)
    if not len(loo) or not np.isfinite(loo).all():
        return []
    out = []
    for start in sorted({float(f(loo)) for f in statistics}):
        start = max(start, floor)
        for w in (0.5, 1.0, 2.0):
            for scale in scales:
                out.append({"scale": scale, "start": start, "width": w * start})
    return out


def velocity_gate_candidates(loo: np.ndarray) -> list:
    """Fall-offs worth trying for the second gate, on the distance of a frame's velocity features from the
    nearest training frame's: none, and fall-offs starting at the median, the 90th percentile and the largest
    of the training frames' leave-one-out distances, with widths of a half, one and two times that start.
    Measured on the demo's block splits (post hoc, 5 seeds): chosen on validation with
    :func:`conservative_rank`, the held-out jump (velocities no training frame has) falls back towards the
    base and the pooled test RMSE goes from 0.94x to 0.84x the best linear baseline (0.76x where the gate
    acts on the input and falls back to the pose-only prediction, see ``velocity_dropout``)."""
    return [{"scale": 1.0, "width": None}] + _falloffs(loo, (np.median, lambda d: np.quantile(d, 0.9), np.max),
                                                       1e-6, (1.0,))


def conservative_rank(params: dict) -> tuple:
    """Sort key among gates of (about) the same validation error: the one that falls back to the base soonest
    (the base alone first, then the shortest reach, then the weaker corrective)."""
    scale = float(params.get("scale", 1.0))
    width = params.get("width")
    reach = np.inf if width is None else float(params.get("start", 0.0)) + float(width)
    return (scale != 0.0, reach, scale)
