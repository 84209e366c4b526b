"""Templates for :mod:`deep4d_addon.rig.skeleton_fit`: the humanoid skeleton placed on a mesh automatically, a
user's BVH skeleton on it, the rest-like frame to place it on, and the checks that refuse a template off the
body and a non-humanoid (numpy only).

The humanoid is the canonical joint set the retarget presets map to (:data:`deep4d_addon.rig.jointmap.
CANONICAL_JOINTS`), placed on an upright person (world Z up, metres) by:

* the body's axes: up is Z; left-right is the main horizontal axis of the torso-and-arms band (45-80 % of the
  height), front the side the feet point to (the lowest vertices lie in front of the shins); left is up x front;
* heights as fractions of the body height H (standard anthropometric proportions, Drillis & Contini: hip
  joint 0.52, knee 0.28, ankle 0.045, shoulder 0.81, neck 0.84, head 0.895);
* centres inside the volume from horizontal cross-sections (each leg's slice, the torso's middle part) and,
  for the arms, the line from the shoulder to the hand's extremity (the vertex farthest from the shoulder
  above 30 % of H), the elbow and wrist at 42 % and 75 % of it, each moved to the centre of the arm's slice
  across that line.

A mesh is taken for a person when its rest frame has two legs (the knee-height slice splits into two
clusters, narrower together than 45 % of H), its torso band is not longer than 1.15 H, and its top is
central; a horse or a cat is not, and is refused with the advice to give a template.
"""
from __future__ import annotations

import numpy as np

from ..core.errors import Deep4DError
from .jointmap import CANONICAL_JOINTS, CANONICAL_PARENTS
from .skeleton_fit import Template

__all__ = ["place_humanoid", "bvh_template", "check_on_body", "detect_rest_frame", "NOT_HUMANOID"]

NOT_HUMANOID = ("does not look like an upright person; fit a non-humanoid (or a person in another pose) from a "
                "skeleton aligned to the mesh on that frame: --template FILE.bvh")
TH = 0.38                    # height of the thigh slice, of H
DETECT_VERTICES = 4000       # vertices the rest-frame detection looks at
OFF_BODY = 0.12              # a template joint farther than this fraction of the mesh's size from every vertex


def _axes(X: np.ndarray):
    """(origin (3,), left (3,), front (3,), H): the body's frame on one frame's vertices (V, 3)."""
    z = X[:, 2]
    z0, H = float(z.min()), float(np.ptp(z))
    band = (z > z0 + 0.45 * H) & (z < z0 + 0.80 * H)
    xy = X[band, :2] if band.sum() >= 3 else X[:, :2]
    c = xy.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov((xy - c).T))
    lat = evecs[:, 1]
    depth = np.array([-lat[1], lat[0]])
    # Front: where the feet point.  Each foot's low vertices (those near the shin slice's cluster above them)
    # lie in front of that shin; a lifted foot has none and says nothing.
    sgn, shin = 0.0, (z > z0 + 0.08 * H) & (z < z0 + 0.12 * H)
    clusters = _two_clusters(X[shin]) if shin.sum() >= 6 else None
    low = X[z < z0 + 0.04 * H]
    if clusters is not None and len(low):
        cen = np.array([c[:, :2].mean(axis=0) for c in clusters])
        near = np.argmin(np.linalg.norm(low[:, None, :2] - cen[None], axis=2), axis=1)
        for k in range(2):
            mine = low[near == k, :2]
            if len(mine):
                sgn += float((mine.mean(axis=0) - cen[k]) @ depth)
    sgn = float(np.sign(sgn)) or 1.0
    front = np.array([*(sgn * depth), 0.0])
    left = np.cross([0.0, 0.0, 1.0], front)
    return np.array([c[0], c[1], z0]), left, front, H


def _coords(X, origin, left, front):
    d = X - origin
    return np.stack([d @ left, d @ front, d[:, 2]], axis=1)


def _slice(L, h, width):
    return np.abs(L[:, 2] - h) < width


def _two_clusters(pts: np.ndarray, iterations: int = 8):
    """Two clusters of slice points (n, 3) in the horizontal plane (split at the widest gap along the main
    axis, then a few k-means steps), or None where the points do not separate."""
    xy = pts[:, :2]
    c = xy.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((xy - c).T))
    proj = (xy - c) @ vecs[:, 1]
    order = np.sort(proj)
    gaps = np.diff(order)
    if not len(gaps):
        return None
    cut = order[np.argmax(gaps)] + 0.5 * gaps.max()
    lab = proj > cut
    for _ in range(iterations):
        if lab.all() or not lab.any():
            return None
        cen = np.stack([xy[~lab].mean(axis=0), xy[lab].mean(axis=0)])
        lab = np.linalg.norm(xy - cen[1], axis=1) < np.linalg.norm(xy - cen[0], axis=1)
    if lab.sum() < 3 or (~lab).sum() < 3:
        return None
    return [pts[~lab], pts[lab]]


def _match(clusters, previous):
    """``clusters`` (two point sets) ordered to follow ``previous`` (two point sets): the pairing whose
    horizontal centroids are nearer."""
    a = [p[:, :2].mean(axis=0) for p in clusters]
    b = [p[:, :2].mean(axis=0) for p in previous]
    same = np.linalg.norm(a[0] - b[0]) + np.linalg.norm(a[1] - b[1])
    swap = np.linalg.norm(a[1] - b[0]) + np.linalg.norm(a[0] - b[1])
    return clusters if same <= swap else clusters[::-1]


def _components(xy: np.ndarray, link: float) -> list:
    """Single-linkage clusters of points (n, 2) closer than ``link``: a list of index arrays."""
    n = len(xy)
    d = np.linalg.norm(xy[:, None] - xy[None], axis=2) < link
    label = np.arange(n)
    while True:
        new = np.min(np.where(d, label[None, :], n), axis=1)
        new = np.minimum(new, label)
        if np.array_equal(new, label):
            break
        label = new[new]
    return [np.flatnonzero(label == k) for k in np.unique(label)]


def _trace_arm(L, H, sgn, start, thigh, chest_f):
    """An arm hanging or held down (to about 60 degrees from the body), traced from the shoulder down through
    horizontal slices: in each, the cluster of points nearest the arm's last position that does not touch the
    body's core (the torso's middle, or the thigh below the hips).  Returns the path of (lateral, front,
    height) centres ending at the hand's lowest point, or None where no arm separates from the body."""
    step, w, link = 0.02 * H, 0.016 * H, 0.035 * H
    pred = np.array([start[0] + sgn * 0.02 * H, start[1]])
    path = [(start[0], start[1], 0.81 * H)]
    last = None
    for h in np.arange(0.77 * H, 0.25 * H, -step):
        sel = (np.abs(L[:, 2] - h) < w) & (sgn * L[:, 0] > 0)
        pts = L[sel]
        core = np.array([0.0, chest_f]) if h > 0.52 * H else thigh
        best, best_d = None, np.inf
        for comp in _components(pts[:, :2], link) if len(pts) >= 2 else ():
            c = pts[comp, :2].mean(axis=0)
            if len(comp) < 3 or np.linalg.norm(c - core) < 0.07 * H:         # the torso's (or thigh's) ring
                continue
            d = float(np.linalg.norm(c - pred))
            if d < best_d and d < 0.12 * H:
                best, best_d = comp, d
        if best is None:
            if last is None and h > 0.66 * H:        # below the armpit the arm may still touch the chest
                continue
            break
        c = pts[best, :2].mean(axis=0)
        path.append((c[0], c[1], h))
        pred = c + (c - np.array(path[-2][:2])) if len(path) > 2 else c
        last = pts[best]
    if last is None or path[0][2] - path[-1][2] < 0.2 * H:
        return None
    low = last[np.argmin(last[:, 2])]
    path.append((low[0], low[1], max(low[2] - 0.02 * H, 0.0)))
    return path


def _elbow(S, W, path, H):
    """The elbow between the shoulder joint ``S`` and the wrist ``W``: on a straight arm (the two at least
    0.29 H apart) the upper arm and forearm in the proportion 0.56 : 0.44 (Drillis & Contini: 0.186 H and
    0.146 H) on the line between them (the traced path's own points lie towards the body where a sleeve
    hangs); on a bent arm, where the traced ``path`` is an upper arm's length from the shoulder."""
    d_vec = W - S
    d = float(np.linalg.norm(d_vec))
    if d < 1e-9:
        return S.copy()
    u = d_vec / d
    if d >= 0.29 * H:                                  # a straight arm: on the line, in proportion
        return S + 0.56 * d_vec
    # A bent arm: where the traced path is an upper arm's length (0.56 x 0.31 H) from the shoulder.
    reach = np.maximum.accumulate(np.linalg.norm(path - S, axis=1))
    at = min(0.56 * 0.31 * H, float(reach[-1]))
    return np.array([np.interp(at, reach + 1e-9 * np.arange(len(reach)), path[:, c]) for c in range(3)])


def _centred(X, guess, axis, w, H):
    """``guess`` moved across ``axis`` to the centre of the mesh's slice there."""
    d = X - guess
    along = d @ axis
    radial = np.linalg.norm(d - along[:, None] * axis, axis=1)
    s = (np.abs(along) < w) & (radial < 0.07 * H)
    if s.sum() >= 3:
        c = X[s].mean(axis=0)
        guess = guess + (c - guess) - ((c - guess) @ axis) * axis
    return guess


def _refuse(where: str, why: str):
    raise Deep4DError(f"{where}: {why}; the mesh {NOT_HUMANOID}")


def _place_arms(X, L, H, at, chest_f, thigh_s, w, where, P, ends) -> float:
    """The shoulders, arms, forearms and hands into ``P`` (and the hands' ends into ``ends``): each arm
    traced down from the shoulder (a hand against the thigh: the wrist an arm's length the way it points),
    or, for an arm held out, along the line to its farthest point; returns how far the traced arms drop
    (over H), the rest-likeness :func:`place_humanoid` scores."""
    arm_drop = 0.0
    for i, side in enumerate(("Left", "Right")):
        sgn = 1.0 if i == 0 else -1.0
        P[side + "Shoulder"] = at(sgn * 0.02 * H, chest_f, 0.81 * H)
        S = at(sgn * 0.105 * H, chest_f, 0.81 * H)
        P[side + "Arm"] = S
        path = _trace_arm(L, H, sgn, (sgn * 0.105 * H, chest_f), thigh_s[i][:, :2].mean(axis=0), chest_f)
        arm_drop += 0.0 if path is None else (path[0][2] - path[-1][2]) / H
        if path is not None:
            pts = np.array([at(*p) for p in path])
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
            P[side + "Hand"] = np.array([np.interp(0.75 * arc[-1], arc, pts[:, c]) for c in range(3)])
            reach = float(np.linalg.norm(pts[-1] - S))
            if reach < 0.32 * H:         # the trace stopped early (a hand against the thigh): the wrist at an
                direction = (pts[-1] - S) / max(reach, 1e-9)     # arm's length (0.31 H) the way it points
                P[side + "Hand"] = S + 0.31 * H * direction
                pts = np.concatenate([pts, (S + 0.42 * H * direction)[None]])
            P[side + "ForeArm"] = _elbow(S, P[side + "Hand"], pts, H)
            F = pts[-1]
        else:               # an arm held out (a T-pose): the line from the shoulder to the farthest point
            cand = (L[:, 2] > 0.60 * H) & (sgn * L[:, 0] > 0.15 * H)
            if cand.sum() < 3:
                _refuse(where, f"no {side.lower()} arm")
            F = X[cand][np.argmax(np.linalg.norm(X[cand] - S, axis=1))]
            for name, frac in (("ForeArm", 0.42), ("Hand", 0.75)):
                P[side + name] = _centred(X, S + frac * (F - S), (F - S) / max(np.linalg.norm(F - S), 1e-9), w, H)
        ends[side + "Hand"] = F
    return arm_drop


def place_humanoid(X: np.ndarray, where: str = "rest frame") -> Template:
    """The canonical humanoid placed on one frame's vertices (V, 3); refuses a mesh that is not a person."""
    X = np.asarray(X, dtype=np.float64)
    origin, left, front, H = _axes(X)
    if not H > 0:
        _refuse(where, "the mesh is flat")
    L = _coords(X, origin, left, front)
    band = (L[:, 2] > 0.45 * H) & (L[:, 2] < 0.80 * H)
    if np.ptp(L[band, 0]) > 1.15 * H:
        _refuse(where, f"its body is {np.ptp(L[band, 0]) / H:.2f} times as long as it is tall")
    top = L[:, 2] > 0.97 * H
    if np.abs(L[top, 0]).max() > 0.12 * H:
        _refuse(where, "its highest point is not above its middle")
    w = 0.02 * H

    def leg_slice(h, half=0.2):
        pts = L[_slice(L, h, w) & (np.abs(L[:, 0]) < half * H)]
        if len(pts) < 6:
            _refuse(where, f"no legs at {h / H:.0%} of its height")
        return pts

    knee_all = leg_slice(0.28 * H)
    if np.ptp(knee_all[:, 0]) > 0.45 * H or np.ptp(knee_all[:, 1]) > 0.45 * H:
        _refuse(where, "what stands on the ground at knee height is not two legs")
    knee = _two_clusters(knee_all)
    if knee is None:
        _refuse(where, "its legs are not apart at knee height")
    knee_s = sorted(knee, key=lambda p: -p[:, 0].mean())                # left (larger lateral) first
    # The thighs below any tunic or skirt hem (38 % of H), else the knees.
    thigh_pts = leg_slice(TH * H, 0.14)
    thigh = _two_clusters(thigh_pts) if np.ptp(thigh_pts[:, 0]) < 1.5 * np.ptp(knee_all[:, 0]) else None
    thigh_s = _match(thigh, knee_s) if thigh is not None else knee_s       # a hem around both legs: the knees
    shin = _two_clusters(leg_slice(0.10 * H))
    shin_s = _match(shin, knee_s) if shin is not None else knee_s
    low = L[L[:, 2] < 0.06 * H]
    shin_c = np.array([p[:, :2].mean(axis=0) for p in shin_s])
    foot_of = np.argmin(np.linalg.norm(low[:, None, :2] - shin_c[None], axis=2), axis=1)
    P = {}

    def at(l, f, h):
        return origin + l * left + f * front + h * np.array([0.0, 0.0, 1.0])

    def torso(h, half=0.06):
        s = _slice(L, h, w) & (np.abs(L[:, 0]) < half * H)
        if s.sum() < 3:
            _refuse(where, f"no torso at {h / H:.0%} of its height")
        f = L[s, 1]
        return 0.5 * (f.min() + f.max())

    ends = {}
    for i, side in enumerate(("Left", "Right")):
        sgn = 1.0 if i == 0 else -1.0
        k, th, sh = knee_s[i].mean(axis=0), thigh_s[i].mean(axis=0), shin_s[i].mean(axis=0)
        P[side + "Leg"] = at(k[0], k[1], 0.28 * H)
        # Up the line from the knee through the thigh's centre, at most 2 % of H past the thigh's centre.
        hip_l = th[0] + float(np.clip((th[0] - k[0]) * (0.52 - TH) / (TH - 0.28), -0.02 * H, 0.02 * H))
        # Hip joints sit about 0.052 H either side of the middle (0.1 H apart): a thigh slice widened by
        # cloth, or legs apart, moves them at most 1 % of H from there.
        hip_l = sgn * 0.052 * H + float(np.clip(hip_l - sgn * 0.052 * H, -0.01 * H, 0.01 * H))
        P[side + "UpLeg"] = at(hip_l, torso(0.52 * H, 0.1), 0.52 * H)
        P[side + "Foot"] = at(sh[0], sh[1], 0.045 * H)
        foot = low[foot_of == i]
        if len(foot) < 3:
            _refuse(where, f"no {side.lower()} foot")
        heel, tip = foot[:, 1].min(), foot[:, 1].max()
        P[side + "ToeBase"] = at(foot[:, 0].mean(), heel + 0.75 * (tip - heel), 0.012 * H)
        ends[side + "ToeBase"] = at(foot[:, 0].mean(), tip, 0.012 * H)
    for name, h in (("Spine", 0.605), ("Spine1", 0.675), ("Spine2", 0.745), ("Neck", 0.84)):
        P[name] = at(0.0, torso(h * H), h * H)
    P["Head"] = at(0.0, torso(0.93 * H, 0.05), 0.895 * H)
    ends["Head"] = at(0.0, torso(0.93 * H, 0.05), H)
    mid_hips = 0.5 * (P["LeftUpLeg"] + P["RightUpLeg"])
    P["Hips"] = mid_hips + np.array([0.0, 0.0, 0.03 * H])
    chest_f = torso(0.80 * H)
    arm_drop = _place_arms(X, L, H, at, chest_f, thigh_s, w, where, P, ends)
    names = list(CANONICAL_JOINTS)
    J = np.array([P[n] for n in names])
    stride = sum(abs(float((P["Left" + n] - P["Right" + n]) @ front)) for n in ("Leg", "Foot")) / H
    # How rest-like the frame is: arms traced down to the hands (about 0.43 H each), legs side by side.
    quality = arm_drop - 2.0 * stride
    return Template(names, list(CANONICAL_PARENTS), J, {names.index(n): e for n, e in ends.items()},
                    kind="humanoid",
                    root_rule=(names.index("LeftUpLeg"), names.index("RightUpLeg"), P["Hips"] - mid_hips),
                    quality=quality, refine=False,
                    pivots=(names.index("LeftUpLeg"), names.index("RightUpLeg")))


def check_on_body(template: Template, X: np.ndarray, where: str) -> None:
    """Refuse a template placed off the mesh: a joint farther than :data:`OFF_BODY` of the mesh's size from
    every vertex, or a skeleton less than half or more than twice the mesh's size."""
    X = np.asarray(X, dtype=np.float64)
    size = float(np.ptp(X, axis=0).max())
    span = float(np.ptp(template.joints, axis=0).max())
    if not 0.3 * size <= span <= 2.0 * size:
        raise Deep4DError(f"{where}: the template's joints span {span:.3g} m, the mesh {size:.3g} m: the template does "
                          "not match the mesh (scale or frame?); its first frame must be aligned to the mesh")
    for j, p in enumerate(template.joints):
        d = float(np.sqrt(np.min(np.sum((X - p) ** 2, axis=1))))
        if d > OFF_BODY * size:
            raise Deep4DError(f"{where}: template joint {template.names[j]!r} lies {d:.3f} m from the mesh (the limit "
                              f"is {OFF_BODY * size:.3f} m): the template is placed off the body; align its first "
                              "frame to the mesh")


def detect_rest_frame(X: np.ndarray, candidates: int = 60) -> int:
    """A rest-like frame: among up to ``candidates`` frames spread over the sequence on which
    :func:`place_humanoid` places the skeleton, those at least 97 % as tall as the tallest of them (upright),
    the one where it finds the most rest-like pose (both
    arms traced from the shoulders down to the hands, the legs side by side: ``Template.quality``).  Refuses
    a mesh on which no such frame is a person."""
    X = np.asarray(X)
    T = len(X)
    idx = np.unique(np.linspace(0, T - 1, min(T, candidates)).round().astype(int))
    # The choice needs no more than a few thousand vertices (evenly spread over the vertex list).
    keep = np.unique(np.linspace(0, X.shape[1] - 1, min(X.shape[1], DETECT_VERTICES)).round().astype(int))
    placed, first_error = [], None
    for t in idx:
        try:
            tpl = place_humanoid(np.asarray(X[t][keep], dtype=np.float64), f"frame {t}")
        except Deep4DError as e:
            first_error = first_error or e
            continue
        placed.append((int(t), float(np.ptp(np.asarray(X[t][:, 2]))), tpl.quality))
    tallest = max((h for _, h, _ in placed), default=0.0)
    best, best_q = None, -np.inf
    for t, h, q in placed:
        if h >= 0.97 * tallest and q > best_q:
            best, best_q = t, q
    if best is None:
        raise first_error or Deep4DError(f"no frame: the mesh {NOT_HUMANOID}")
    return best
