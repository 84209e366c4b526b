"""Frame-by-frame deformation of the performer: what makes it a capture rather than skinned geometry.

* Skin parts are linear-blend skinned, plus muscle bulges (biceps, forearm, calf) whose size is a
  non-linear function of the joint angle (elbow flexion, ankle plantarflexion).
* Cloth parts (tunic, sleeves, trousers) are *simulated*: every cloth vertex is a particle pulled towards
  its skinned target by a damped spring whose stiffness falls from the attached edge (collar, sleeve head,
  waistband) to the free edge (hem, sleeve ends), under gravity, in sub-steps, with position-based
  constraints: distance constraints along the mesh edges (stiff against stretching, softer against
  compression, so cloth bunches instead of shrinking), strain limits, long-range attachments to the
  attached edge, collisions with capsules around the bones (inelastic, from the side the cloth came
  from) and layering (the tunic's skirt stays outside the trousers).  The result lags, overshoots and
  swings with the body's acceleration: it depends on the motion's history, not only on the pose.
* Where cloth is compressed (inside of elbows and knees, the waist when bending) fold ridges appear: a
  displacement along the normal whose amplitude follows the measured compression of the edges, with a
  little hysteresis, in a fixed fold pattern.

The simulation is started from rest with a settling warm-up and is clamped (velocity, distance from the
target, strain of every edge) so no input, including a wild external BVH, can make it explode or NaN.
"""
from __future__ import annotations

import numpy as np

from ..rig import quat
from . import rig
from .body import Mesh, Part

GRAVITY = np.array([0.0, 0.0, -9.81])


def _smooth(a, b, x):
    s = np.clip((np.asarray(x, dtype=np.float64) - a) / (b - a), 0.0, 1.0)
    return s * s * (3 - 2 * s)


# Collision capsules: (name, joint a, local offset a, joint b or None for the bone end, local offset b,
# radius a, radius b).  Offsets are in the joint's local frame (= world axes in the rest pose); a pair of
# joints stands for their midpoint (offset in the first one's frame).
CAPSULES = [
    ("torso_L", "Hips", (0.05, 0.0, 0.0), "Spine1", (0.05, 0.0, 0.0), 0.105, 0.105),
    ("torso_R", "Hips", (-0.05, 0.0, 0.0), "Spine1", (-0.05, 0.0, 0.0), 0.105, 0.105),
    ("chest_L", "Spine1", (0.055, 0.0, 0.0), "Spine2", (0.06, 0.0, 0.02), 0.105, 0.10),
    ("chest_R", "Spine1", (-0.055, 0.0, 0.0), "Spine2", (-0.06, 0.0, 0.02), 0.105, 0.10),
    ("pelvis", "LeftUpLeg", (0.0, 0.0, 0.02), "RightUpLeg", (0.0, 0.0, 0.02), 0.095, 0.095),
    # between the thighs: keeps the skirt from being caught between the legs
    ("crotch", ("LeftUpLeg", "RightUpLeg"), (0.0, 0.0, -0.09), ("LeftLeg", "RightLeg"), (0.0, 0.0, 0.0), 0.05, 0.05),
]
for _s in ("Left", "Right"):
    CAPSULES += [
        (f"upperarm_{_s}", f"{_s}Arm", (0.0, 0.0, 0.0), f"{_s}ForeArm", (0.0, 0.0, 0.0), 0.048, 0.040),
        (f"forearm_{_s}", f"{_s}ForeArm", (0.0, 0.0, 0.0), f"{_s}Hand", (0.0, 0.0, 0.0), 0.040, 0.028),
        (f"thigh_{_s}", f"{_s}UpLeg", (0.0, 0.0, 0.0), f"{_s}Leg", (0.0, 0.0, 0.0), 0.085, 0.058),
        (f"shin_{_s}", f"{_s}Leg", (0.0, 0.0, 0.0), f"{_s}Foot", (0.0, 0.0, 0.0), 0.056, 0.036),
    ]
CAPSULE_INDEX = {c[0]: i for i, c in enumerate(CAPSULES)}

# Which capsules each cloth part collides with, and how much thicker than the body each is for it.
_COLLIDE = {
    "tunic": [("torso_L", 0.0), ("torso_R", 0.0), ("chest_L", 0.0), ("chest_R", 0.0), ("pelvis", 0.0),
              ("thigh_Left", 0.0), ("thigh_Right", 0.0), ("crotch", 0.0)],
    "sleeve_L": [("upperarm_Left", 0.0), ("forearm_Left", 0.0)],
    "sleeve_R": [("upperarm_Right", 0.0), ("forearm_Right", 0.0)],
    "trousers_L": [("thigh_Left", 0.0), ("shin_Left", 0.012)],
    "trousers_R": [("thigh_Right", 0.0), ("shin_Right", 0.012)],
}
# The sleeve head sits inside the shoulder by design: it is kept out of the collisions.
_COLLIDE_FROM_V = {"sleeve_L": 0.2, "sleeve_R": 0.2}
# Capsules that shadow (ambient occlusion) each part: the *other* body parts near it.
_OCCLUDERS = {
    "tunic": ["upperarm_Left", "upperarm_Right", "forearm_Left", "forearm_Right"],
    "sleeve_L": ["torso_L", "chest_L"], "sleeve_R": ["torso_R", "chest_R"],
    "arm_L": ["torso_L", "chest_L", "thigh_Left"], "arm_R": ["torso_R", "chest_R", "thigh_Right"],
    "hand_L": ["thigh_Left", "torso_L"], "hand_R": ["thigh_Right", "torso_R"],
    "trousers_L": ["thigh_Right", "shin_Right"], "trousers_R": ["thigh_Left", "shin_Left"],
    "calf_L": ["shin_Right"], "calf_R": ["shin_Left"],
    "head": ["chest_L", "chest_R"],
}
COLLISION_MARGIN = 0.008


def capsules(world_pos: np.ndarray, world_rot: np.ndarray):
    """Capsule end points (C, 2, 3) and radii (C, 2) for one posed frame."""
    ends = rig.bone_ends(world_pos[None], world_rot[None])[0]
    pts = np.zeros((len(CAPSULES), 2, 3))
    rad = np.zeros((len(CAPSULES), 2))
    def at(j, off):
        names = (j,) if isinstance(j, str) else j
        ids = [rig.J[n] for n in names]
        return np.mean(world_pos[ids], axis=0) + quat.rotate(world_rot[ids[0]], np.array(off))

    for i, (_n, ja, oa, jb, ob, ra, rb) in enumerate(CAPSULES):
        pts[i, 0] = at(ja, oa)
        pts[i, 1] = ends[rig.J[ja]] if jb is None else at(jb, ob)
        rad[i] = (ra, rb)
    return pts, rad


def _closest(x, a, b):
    """Closest points on segment(s) a-b (one segment, or one per point) to points x, and their parameter."""
    ab = b - a
    t = np.clip(np.sum((x - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0.0, 1.0)
    return a + t[..., None] * ab, t


class Deformer:
    """Turns posed skeleton frames into mesh vertices (and per-vertex shading values), one frame at a time.

    One instance per sequence: it holds the cloth simulation's state.  Call :meth:`settle` with the first
    frame, then :meth:`step` for every frame in order.
    """

    SUBSTEPS = 4

    def __init__(self, mesh: Mesh, weights: tuple[np.ndarray, np.ndarray], bind_pos: np.ndarray,
                 bind_rot: np.ndarray, fps: float = 30.0, substeps: int | None = None):
        self.mesh = mesh
        self.idx, self.w = weights
        self.bind_pos = bind_pos
        self.bind_rot_m = quat.to_matrix(bind_rot)
        self.fps = float(fps)
        self.substeps = int(substeps or self.SUBSTEPS)
        V = len(mesh.vertices)
        self.V = V
        parts = mesh.parts
        cloth = np.zeros(V, dtype=bool)
        for p in parts:
            if p.kind == "cloth":
                cloth[p.first:p.first + p.count] = True
        self.cloth = cloth
        self.ci = np.nonzero(cloth)[0]                    # cloth vertex ids
        remap = -np.ones(V, dtype=np.int64)
        remap[self.ci] = np.arange(len(self.ci))
        e = mesh.edges
        ce = cloth[e[:, 0]] & cloth[e[:, 1]]
        self.c_edges = remap[e[ce]]
        self.c_kind = mesh.edge_kind[ce]
        self.c_rest = np.linalg.norm(mesh.vertices[e[ce, 0]] - mesh.vertices[e[ce, 1]], axis=1)
        self._setup_cloth_params(parts)
        self._setup_bulges(parts)
        self._setup_folds(parts)
        self._setup_occlusion(parts)
        self._setup_skirt(parts)
        self.x = None
        self.vel = None
        self.prev_target = None
        self.fold_amp = np.zeros(V)

    # -- set-up ------------------------------------------------------------------------------------------
    def _setup_cloth_params(self, parts):
        m = self.mesh
        Vc = len(self.ci)
        k = np.zeros(Vc)
        pinned = np.zeros(Vc, dtype=bool)
        ids = {}
        for p in parts:
            if p.kind != "cloth":
                continue
            sl = np.arange(p.first, p.first + p.count)
            loc = np.searchsorted(self.ci, sl)
            ids[p.name] = loc
            z = m.vertices[sl, 2]
            v = m.vert_v[sl]
            # Only the attached edge (collar, sleeve head, waistband) is pinned to the body; the pull
            # towards the skinned shape weakens from there to the free edge.
            pinned[loc] = m.vert_ring[sl] == 0
            if p.name == "tunic":
                kk = np.interp(-z, [-1.40, -1.30, -1.15, -0.95, -0.78, -0.62], [6000, 2500, 700, 180, 60, 25])
            elif p.name.startswith("sleeve"):
                kk = np.interp(v, [0.0, 0.12, 0.35, 0.7, 1.0], [6000, 1500, 300, 80, 35])
            else:  # trousers
                kk = np.interp(-z, [-1.0, -0.9, -0.75, -0.5, -0.34], [6000, 2000, 600, 160, 60])
            k[loc] = kk
        self.k = k
        self.pinned = pinned
        self.damp = 2.0 * 0.12 * np.sqrt(k)                # damping ratio 0.12 relative to the target
        self.max_dev = np.clip(3.0 / np.sqrt(np.maximum(k, 1.0)), 0.02, 0.25)
        self.c_ids = ids
        # Collision capsules per cloth vertex (index lists per capsule).
        cv = {i: [] for i in range(len(CAPSULES))}
        cr = {i: [] for i in range(len(CAPSULES))}
        for name, loc in ids.items():
            # pinned vertices follow their target exactly
            free = loc[~pinned[loc] & (m.vert_v[self.ci[loc]] >= _COLLIDE_FROM_V.get(name, 0.0))]
            for cap, extra in _COLLIDE[name]:
                cv[CAPSULE_INDEX[cap]].append(free)
                cr[CAPSULE_INDEX[cap]].append(np.full(len(free), extra + COLLISION_MARGIN))
        self.cap_members = {i: (np.concatenate(v), np.concatenate(cr[i])) for i, v in cv.items() if v}
        inv = np.where(pinned, 0.0, 1.0)
        self.inv_mass = inv
        deg = np.bincount(self.c_edges.ravel(), minlength=Vc).astype(np.float64)
        self.inv_deg = 1.0 / np.maximum(deg, 1.0)
        self._colour_groups = self._colour_edges()
        # The rings of every cloth part, (rings, segs) cloth-local ids, for the hoop limit.
        self._rings = []
        for name, loc in ids.items():
            part = next(p for p in parts if p.name == name)
            glob = self.ci[loc]
            ring, seg = m.vert_ring[glob], m.vert_seg[glob]
            keep = (seg >= 0) & ~pinned[loc]
            rr = np.unique(ring[keep])
            grid = np.full((len(rr), part.segs), -1, dtype=np.int64)
            for k, r in enumerate(rr):
                sel = keep & (ring == r)
                grid[k, seg[sel]] = loc[sel]
            grid = grid[(grid >= 0).all(axis=1)]
            xb = m.vertices[self.ci[grid]]
            rest = np.linalg.norm(np.roll(xb, -1, axis=1) - xb, axis=2).sum(axis=1)
            self._rings.append((grid, rest))
        self._setup_attachments(parts, ids)
        # Layering: the tunic's skirt stays outside the trousers (their rings as a tube, every sub-step).
        self._layers = []
        tunic = ids.get("tunic")
        if tunic is not None:
            outer = tunic[m.vertices[self.ci[tunic], 2] < 1.0]
            for (grid, _rest), name in zip(self._rings, ids):
                if name.startswith("trousers"):
                    self._layers.append((outer, grid))

    def _setup_attachments(self, parts, ids):
        """Long-range attachments: every cloth vertex stays within a little more than its rest distance
        along the cloth from the attached edge (the collar, the sleeve head, the waistband).  Edge
        constraints alone pass a pull along a tube only a few rings per step; this bounds it at once."""
        m = self.mesh
        anchor = np.arange(len(self.ci))
        reach = np.zeros(len(self.ci))
        for name, loc in ids.items():
            glob = self.ci[loc]
            ring, seg = m.vert_ring[glob], m.vert_seg[glob]
            x = m.vertices[glob]
            R = int(ring.max()) + 1
            pole = seg < 0
            for s_ in np.unique(seg[~pole]):
                col = [None] * R
                for k in np.nonzero((seg == s_) | pole)[0]:
                    col[ring[k]] = k
                if col[0] is None:
                    continue
                dist = 0.0
                for r in range(1, R):
                    if col[r] is None or col[r - 1] is None:
                        break
                    dist += float(np.linalg.norm(x[col[r]] - x[col[r - 1]]))
                    if seg[col[r]] < 0:
                        continue
                    anchor[loc[col[r]]] = loc[col[0]]
                    reach[loc[col[r]]] = dist
        free = (anchor != np.arange(len(self.ci))) & ~self.pinned
        self._lra = (np.nonzero(free)[0], anchor[free], reach[free])

    def _layer(self, x, tgt, margin=0.012):
        """Push the outer layer's vertices out of the inner layer's tube (ring centres and radii now), on
        their target's side."""
        for outer, grid in self._layers:
            r = x[grid]                                                  # (R, S, 3)
            c = r.mean(axis=1)
            rad = np.linalg.norm(r - c[:, None], axis=2).mean(axis=1) + margin
            a, b = c[:-1], c[1:]                                         # (R-1, 3) tube segments
            q = x[outer][:, None, :]                                     # (N, 1, 3)
            ab = b - a
            t = np.clip(np.sum((q - a) * ab, axis=2) / np.maximum(np.sum(ab * ab, axis=1), 1e-12), 0.0, 1.0)
            p = a + t[..., None] * ab
            d = q - p
            dl = np.linalg.norm(d, axis=2)
            rr = rad[:-1] + t * (rad[1:] - rad[:-1])
            depth = rr - dl                                              # > 0: inside that segment
            k = np.argmax(depth, axis=1)
            idx = np.arange(len(outer))
            inside = depth[idx, k] > 0
            if np.any(inside):
                i = idx[inside]
                kk = k[inside]
                x[outer[i]] = self._push_out(x[outer[i]], p[i, kk], rr[i, kk], tgt[outer[i]], a[kk], b[kk])
        return x

    def _attach(self, x, slack=1.03):
        i, a, g = self._lra
        d = x[i] - x[a]
        L = np.linalg.norm(d, axis=1)
        over = L > slack * g
        if np.any(over):
            x[i[over]] = x[a[over]] + d[over] * (slack * g[over] / L[over])[:, None]
        return x

    def _setup_bulges(self, parts):
        """Static per-vertex profiles of the muscles, and the joints whose angle drives each."""
        m = self.mesh
        self.bulges = []
        for p in parts:
            sl = slice(p.first, p.first + p.count)
            v = m.vert_v[sl]
            n = m.normals[sl]
            prof = np.zeros(m.vertices.shape[0])
            if p.name.startswith("arm_"):
                full = "Left" if p.name.endswith("L") else "Right"
                # The arm part starts at 30 % of the upper arm; the elbow is near v = 0.43.
                front = np.maximum(0.0, -n[:, 1]) ** 1.5            # biceps: the front of the upper arm
                bic = np.exp(-0.5 * ((v - 0.2) / 0.1) ** 2) * front
                prof[sl] = bic
                self.bulges.append(("elbow", full, prof.copy(), 0.011))
                # forearm (brachioradialis): just below the elbow, front-outer side
                outer = np.maximum(0.0, n[:, 0] * (1 if full == "Left" else -1) - 0.3 * n[:, 1]) ** 1.2
                fa = np.exp(-0.5 * ((v - 0.6) / 0.09) ** 2) * outer
                prof[:] = 0.0
                prof[sl] = fa
                self.bulges.append(("elbow", full, prof.copy(), 0.005))
            elif p.name.startswith("calf_"):
                full = "Left" if p.name.endswith("L") else "Right"
                back = np.maximum(0.0, n[:, 1]) ** 1.3
                calf = np.exp(-0.5 * ((v - 0.22) / 0.12) ** 2) * back
                prof[sl] = calf
                self.bulges.append(("ankle", full, prof.copy(), 0.010))
        self.bulge_ids = [np.nonzero(b[2])[0] for b in self.bulges]

    def _setup_folds(self, parts):
        m = self.mesh
        V = self.V
        self.fold_max = np.zeros(V)
        self.fold_phase = np.zeros(V)
        for p in parts:
            if p.kind != "cloth":
                continue
            sl = slice(p.first, p.first + p.count)
            self.fold_phase[sl] = fold_phase(p, m.vert_u[sl], m.vert_v[sl])
            self.fold_max[sl] = 0.014 if p.name == "tunic" else 0.011
            if p.name.startswith("trousers"):
                # no folds where the tunic covers the trousers: they would only push through it
                self.fold_max[sl] *= _smooth(-0.72, -0.6, -m.vertices[sl, 2])
        # A fold is never deeper than a quarter of the mesh's local edge length (small rings near a pole).
        e = m.edges
        L = np.linalg.norm(m.vertices[e[:, 0]] - m.vertices[e[:, 1]], axis=1)
        shortest = np.full(V, np.inf)
        np.minimum.at(shortest, e[:, 0], L)
        np.minimum.at(shortest, e[:, 1], L)
        self.fold_max = np.minimum(self.fold_max, 0.25 * shortest)
        e = m.edges
        self.ax_edges = e[m.edge_kind == 0]
        self.ring_edges = e[m.edge_kind == 1]
        self.ax_rest = np.linalg.norm(m.vertices[self.ax_edges[:, 0]] - m.vertices[self.ax_edges[:, 1]], axis=1)
        self.ring_rest = np.linalg.norm(m.vertices[self.ring_edges[:, 0]] - m.vertices[self.ring_edges[:, 1]], axis=1)
        self.all_edges = e

    def _setup_skirt(self, parts):
        """The front of the skirt is lifted by the knees: a pose-space rotation of its target about the
        hips by a share of the *mean* thigh swing (both knees up in a crouch lift it; legs swinging in
        opposite phases while walking leave it hanging)."""
        m = self.mesh
        self.skirt_w = np.zeros(self.V)
        for p in parts:
            if p.name == "tunic":
                sl = slice(p.first, p.first + p.count)
                z, ny = m.vertices[sl, 2], m.normals[sl, 1]
                self.skirt_w[sl] = 1.05 * _smooth(-0.98, -0.70, -z) * np.maximum(0.0, -ny) ** 1.2
        self.skirt_ids = np.nonzero(self.skirt_w > 1e-4)[0]

    def _skirt(self, p, world_pos, world_rot):
        if not len(self.skirt_ids):
            return p
        J = rig.J
        hl, hr = world_pos[J["LeftUpLeg"]], world_pos[J["RightUpLeg"]]
        d = (world_pos[J["LeftLeg"]] - hl) / max(np.linalg.norm(world_pos[J["LeftLeg"]] - hl), 1e-9) + \
            (world_pos[J["RightLeg"]] - hr) / max(np.linalg.norm(world_pos[J["RightLeg"]] - hr), 1e-9)
        d0 = quat.rotate(world_rot[J["Hips"]], np.array([0.0, 0.0, -1.0]))
        nd = np.linalg.norm(d)
        if nd < 1e-6:
            return p
        d = d / nd
        axis = np.cross(d0, d)
        s = np.linalg.norm(axis)
        if s < 1e-6:
            return p
        angle = np.arctan2(s, float(np.dot(d0, d)))
        ids = self.skirt_ids
        q = quat.from_axis_angle(np.broadcast_to(axis / s, (len(ids), 3)), self.skirt_w[ids] * angle)
        h = 0.5 * (hl + hr)
        p[ids] = h + quat.rotate(q, p[ids] - h)
        return p

    def _setup_occlusion(self, parts):
        self.occluders = []
        for p in parts:
            for cap in _OCCLUDERS.get(p.name, ()):
                self.occluders.append((CAPSULE_INDEX[cap], np.arange(p.first, p.first + p.count)))

    # -- skinning ----------------------------------------------------------------------------------------
    def skin(self, world_pos: np.ndarray, world_rot: np.ndarray):
        """Linear blend skinning of every vertex and normal from the bind pose."""
        R = quat.to_matrix(world_rot)                                  # (J, 3, 3)
        A = R @ np.swapaxes(self.bind_rot_m, -1, -2)                  # bind -> posed
        b = world_pos - np.einsum("jab,jb->ja", A, self.bind_pos)
        Ai = A[self.idx]                                               # (V, k, 3, 3)
        bi = b[self.idx]
        vb = self.mesh.vertices
        p = np.einsum("vk,vkab,vb->va", self.w, Ai, vb) + np.einsum("vk,vka->va", self.w, bi)
        n = np.einsum("vk,vkab,vb->va", self.w, Ai, self.mesh.normals)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        return p, n

    def _bulge(self, p, n, world_rot):
        for (kind, side, prof, amp), ids in zip(self.bulges, self.bulge_ids):
            if kind == "elbow":
                a, b = rig.J[side + "Arm"], rig.J[side + "ForeArm"]
                rel = quat.multiply(quat.conjugate(world_rot[a]), world_rot[b])
                ang = np.degrees(2 * np.arccos(np.clip(abs(rel[0]), 0.0, 1.0)))
                s = _smooth(15.0, 115.0, ang) ** 1.5
            else:
                a, b = rig.J[side + "Leg"], rig.J[side + "Foot"]
                rel = quat.multiply(quat.conjugate(world_rot[a]), world_rot[b])
                rel = rel * (1.0 if rel[0] >= 0 else -1.0)
                pf = np.degrees(2 * np.arctan2(rel[1], rel[0]))   # + = toes down
                s = _smooth(-8.0, 32.0, pf) ** 1.3
            if s > 0:
                p[ids] += (amp * s * prof[ids])[:, None] * n[ids]
        return p

    def target(self, world_pos, world_rot):
        """Where every vertex would be without the cloth's dynamics: skinning, muscle bulges, skirt lift."""
        p, n = self.skin(world_pos, world_rot)
        p = self._skirt(p, world_pos, world_rot)
        return self._bulge(p, n, world_rot), n

    # -- simulation --------------------------------------------------------------------------------------
    def settle(self, world_pos, world_rot, frames: int = 20) -> None:
        """Start the cloth at rest on the first pose and let it settle (gravity, collisions) for ``frames``."""
        tgt, _n = self.target(world_pos, world_rot)
        self.x = tgt[self.ci].copy()
        self.vel = np.zeros_like(self.x)
        self.prev_target = tgt[self.ci].copy()
        caps = capsules(world_pos, world_rot)
        for _ in range(frames):
            self._simulate(self.prev_target, self.prev_target, caps, caps)

    def _simulate(self, t0, t1, caps0, caps1):
        n = self.substeps
        dt = 1.0 / (self.fps * n)
        vt = (t1 - t0) * self.fps                                   # target velocity
        x, v = self.x, self.vel
        k, c = self.k[:, None], self.damp[:, None]
        pin = self.pinned
        for s in range(1, n + 1):
            a = s / n
            tgt = (1 - a) * t0 + a * t1
            cap_pts = (1 - a) * caps0[0] + a * caps1[0]
            rel = v - vt
            rel *= np.exp(-c * dt)
            rel -= rel * min(0.4 * dt, 1.0)                         # a little air drag
            v = vt + rel + dt * (k * (tgt - x) + GRAVITY)
            # Clamp the velocity relative to the body.
            rv = v - vt
            sp = np.linalg.norm(rv, axis=1, keepdims=True)
            v = vt + rv * np.minimum(1.0, 6.0 / np.maximum(sp, 1e-12))
            xp = x + v * dt
            xp[pin] = tgt[pin]
            xp = self._constraints(xp, iterations=2)
            free = xp.copy()
            xp = self._collide(xp, cap_pts, caps1[1], tgt)
            xp = self._limit_strain(xp, 1.1, sweeps=2)
            xp = self._attach(xp)
            xp = self._collide(xp, cap_pts, caps1[1], tgt)
            xp = self._layer(xp, tgt)
            # Never wander far from the target.
            d = xp - tgt
            dl = np.linalg.norm(d, axis=1, keepdims=True)
            lim = self.max_dev[:, None]
            xp = np.where(dl > lim, tgt + d * (lim / np.maximum(dl, 1e-12)), xp)
            v = (xp - x) / dt
            # Contact is inelastic: what a collision pushed keeps little of its velocity relative to the
            # body (otherwise a limb would fling the cloth it touches).
            hit = np.sum((xp - free) ** 2, axis=1) > 1e-10
            if np.any(hit):
                v[hit] = vt[hit] + 0.25 * (v[hit] - vt[hit])
            x = xp
        x = self._limit_strain(x, 1.15)
        bad = ~np.isfinite(x).all(axis=1) | ~np.isfinite(v).all(axis=1)
        if np.any(bad):
            x[bad] = t1[bad]
            v[bad] = vt[bad]
        self.x, self.vel = x, v

    def _constraints(self, x, iterations=2, stretch=1.0, compress=0.5):
        e0, e1 = self.c_edges[:, 0], self.c_edges[:, 1]
        rest = self.c_rest
        wi, wj = self.inv_mass[e0], self.inv_mass[e1]
        wsum = wi + wj
        ok = wsum > 0
        fi = np.where(ok, wi / np.where(ok, wsum, 1.0), 0.0)
        fj = np.where(ok, wj / np.where(ok, wsum, 1.0), 0.0)
        Vc = len(x)
        for _ in range(iterations):
            d = x[e1] - x[e0]
            L = np.linalg.norm(d, axis=1)
            C = L - rest
            kk = np.where(C > 0, stretch, compress)
            corr = (kk * C / np.maximum(L, 1e-12))[:, None] * d
            dx = np.zeros_like(x)
            for ax in range(3):
                dx[:, ax] = (np.bincount(e0, weights=fi * corr[:, ax], minlength=Vc)
                             - np.bincount(e1, weights=fj * corr[:, ax], minlength=Vc))
            x = x + 1.5 * dx * self.inv_deg[:, None]
        return x

    def _collide(self, x, pts, rad, tgt):
        """Push cloth vertices out of the capsules, on the side where their target lies: cloth that a limb
        got behind (a knee coming up under a skirt) is put back on its own side instead of staying caught."""
        x = x.copy()
        for ci, (members, extra) in self.cap_members.items():
            a, b = pts[ci, 0], pts[ci, 1]
            q = x[members]
            c, t = _closest(q, a, b)
            r = rad[ci, 0] + t * (rad[ci, 1] - rad[ci, 0]) + extra
            d = q - c
            dl = np.linalg.norm(d, axis=1)
            inside = dl < r
            if not np.any(inside):
                continue
            idx = members[inside]
            x[idx] = self._push_out(q[inside], c[inside], r[inside], tgt[idx], a, b)
        return x

    @staticmethod
    def _push_out(q, c, r, target, a, b):
        """Points ``q`` inside a capsule (closest axis points ``c``, radii ``r``) moved onto its surface:
        towards their target's side of the axis when the target is clear of the capsule, else radially."""
        d = q - c
        dl = np.linalg.norm(d, axis=1)
        dd = d / np.maximum(dl, 1e-9)[:, None]
        ct, _ = _closest(target, a, b)
        dt = target - ct
        dtl = np.linalg.norm(dt, axis=1)
        clear = dtl > r
        if np.any(clear):
            dd[clear] = dt[clear] / dtl[clear][:, None]
        return c + dd * r[:, None]

    def _limit_strain(self, x, max_ratio, min_ratio=0.3, sweeps=12):
        """Hard limits on edge length (at most ``max_ratio``, at least ``min_ratio`` times the rest length):
        first every ring of a tube is shrunk towards its centre if its perimeter is too long (local edge
        projections are slow to undo a uniform hoop stretch), then Gauss-Seidel sweeps over groups of edges
        that share no vertex, pinned vertices fixed."""
        x = self._attach(x)
        for grid, rest in self._rings:
            r = x[grid]                                                  # (R, S, 3)
            per = np.linalg.norm(np.roll(r, -1, axis=1) - r, axis=2).sum(axis=1)
            over = per > 0.95 * max_ratio * rest
            if np.any(over):
                c = r[over].mean(axis=1, keepdims=True)
                f = (0.95 * max_ratio * rest[over] / per[over])[:, None, None]
                x[grid[over]] = c + (r[over] - c) * f
        for _ in range(sweeps):
            worst = 0.0
            for e0, e1, rest, fi, fj in self._colour_groups:
                d = x[e1] - x[e0]
                L = np.linalg.norm(d, axis=1)
                hi, lo = rest * max_ratio, rest * min_ratio
                C = np.where(L > hi, L - hi, np.where(L < lo, L - lo, 0.0))
                if not np.any(C):
                    continue
                worst = max(worst, float(np.max(np.abs(C) / rest)))
                corr = (C / np.maximum(L, 1e-12))[:, None] * d
                x[e0] += fi[:, None] * corr
                x[e1] -= fj[:, None] * corr
            if worst < 0.01:
                break
        return x

    def _colour_edges(self):
        """Split the cloth edges into groups in which no two edges share a vertex (greedy colouring)."""
        e = self.c_edges
        Vc = len(self.ci)
        used = [set() for _ in range(Vc)]
        colour = np.zeros(len(e), dtype=np.int64)
        pinned = self.pinned
        for k, (a, b) in enumerate(e):
            # a pinned vertex never moves, so edges may share it (the spokes of a pinned pole)
            taken = (set() if pinned[a] else used[a]) | (set() if pinned[b] else used[b])
            c = 0
            while c in taken:
                c += 1
            colour[k] = c
            used[a].add(c)
            used[b].add(c)
        wi, wj = self.inv_mass[e[:, 0]], self.inv_mass[e[:, 1]]
        wsum = wi + wj
        ok = wsum > 0
        fi = np.where(ok, wi / np.where(ok, wsum, 1.0), 0.0)
        fj = np.where(ok, wj / np.where(ok, wsum, 1.0), 0.0)
        groups = []
        for c in range(int(colour.max()) + 1):
            m = colour == c
            groups.append((e[m, 0], e[m, 1], self.c_rest[m], fi[m], fj[m]))
        return groups

    # -- one frame -----------------------------------------------------------------------------------------
    def step(self, world_pos: np.ndarray, world_rot: np.ndarray):
        """Advance to this frame.  Returns (vertices (V, 3), per-vertex shading values: "fold" 0..1,
        "occlusion" 0..1, "light" 0..1)."""
        tgt, _n = self.target(world_pos, world_rot)
        caps1 = capsules(world_pos, world_rot)
        if self.x is None:
            self.settle(world_pos, world_rot)
            self._caps = caps1
        caps0 = getattr(self, "_caps", caps1)
        self._simulate(self.prev_target, tgt[self.ci], caps0, caps1)
        self.prev_target = tgt[self.ci].copy()
        self._caps = caps1
        out = tgt.copy()
        out[self.ci] = self.x
        normals = vertex_normals(out, self.mesh.faces)
        comp = self.compression(out)
        # Folds: amplitude from the compression, with a little memory (folds linger as cloth relaxes).
        want = self.fold_max * _smooth(0.02, 0.22, comp)
        self.fold_amp = np.maximum(want, self.fold_amp * 0.82)
        out = out + (self.fold_amp * np.sin(self.fold_phase))[:, None] * normals
        fold = np.where(self.fold_max > 0, self.fold_amp / np.maximum(self.fold_max, 1e-12), 0.0)
        occ = self.occlusion(out, caps1)
        light = 0.5 + 0.5 * normals[:, 2]
        return out, {"fold": fold, "occlusion": occ, "light": light}

    def compression(self, x):
        """Per-vertex compression 0..1 of the cloth: how much its edges along and around the part shrank."""
        V = self.V
        out = np.zeros(V)
        for edges, rest, wgt in ((self.ax_edges, self.ax_rest, 1.0), (self.ring_edges, self.ring_rest, 0.7)):
            L = np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1)
            c = np.maximum(0.0, 1.0 - L / np.maximum(rest, 1e-9)) * wgt
            s = np.bincount(edges[:, 0], weights=c, minlength=V) + np.bincount(edges[:, 1], weights=c, minlength=V)
            cnt = np.bincount(edges[:, 0], minlength=V) + np.bincount(edges[:, 1], minlength=V)
            out = np.maximum(out, s / np.maximum(cnt, 1))
        out[~self.cloth] = 0.0
        # one smoothing pass over the mesh edges
        e = self.all_edges
        s = np.bincount(e[:, 0], weights=out[e[:, 1]], minlength=V) + np.bincount(e[:, 1], weights=out[e[:, 0]], minlength=V)
        cnt = np.bincount(e[:, 0], minlength=V) + np.bincount(e[:, 1], minlength=V)
        return 0.5 * out + 0.5 * s / np.maximum(cnt, 1)

    def occlusion(self, x, caps):
        pts, rad = caps
        occ = np.zeros(self.V)
        for ci, ids in self.occluders:
            c, t = _closest(x[ids], pts[ci, 0], pts[ci, 1])
            r = rad[ci, 0] + t * (rad[ci, 1] - rad[ci, 0])
            d = np.linalg.norm(x[ids] - c, axis=1) - r
            occ[ids] += np.clip(1.0 - d / 0.09, 0.0, 1.0) ** 2
        return np.clip(occ, 0.0, 1.0)


def fold_wavelength(part: Part) -> float:
    """Spacing of the fold ridges on a cloth part: a few rings, so the mesh can carry them."""
    return max(0.045, 3.1 * part.length / max(part.rings - 1, 1))


def fold_phase(part: Part, u, v) -> np.ndarray:
    """Phase of the fold pattern at chart coordinates (u, v): ridges around the part, wavy and slanted."""
    theta = 2 * np.pi * np.asarray(u, dtype=np.float64)
    s = np.asarray(v, dtype=np.float64) * part.length
    seed = (sum(map(ord, part.name)) % 17) * 0.37
    return 2 * np.pi * s / fold_wavelength(part) + 0.9 * np.sin(2 * theta + seed) + 0.3 * np.sin(3 * theta)


def vertex_normals(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = x[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    V = len(x)
    n = np.zeros((V, 3))
    for k in range(3):
        for ax in range(3):
            n[:, ax] += np.bincount(faces[:, k], weights=fn[:, ax], minlength=V)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
