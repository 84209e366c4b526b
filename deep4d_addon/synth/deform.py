"""Frame-by-frame deformation of the performer: what makes it a capture rather than skinned geometry.

* Skin parts are linear-blend skinned, plus muscle bulges (biceps, forearm, calf) whose size is a
  non-linear function of the joint angle (elbow flexion, ankle plantarflexion).
* Cloth parts (tunic, sleeves, trousers) are *simulated* (:mod:`.cloth`, against the body's capsules in
  :mod:`.capsules`): the result depends on the motion's history, not only on the pose.
* Where cloth is compressed (inside of elbows and knees, the waist when bending) fold ridges appear: a
  displacement along the normal whose amplitude follows the measured compression of the edges, with a
  little hysteresis, in a fixed fold pattern.

The simulation is started from rest with a settling warm-up.
"""
from __future__ import annotations

import numpy as np

from ..rig import quat
from . import rig
from .body import Mesh, Part
from .capsules import CAPSULE_INDEX, OCCLUDERS, capsules, closest
from .cloth import ClothSim


def _smooth(a, b, x):
    s = np.clip((np.asarray(x, dtype=np.float64) - a) / (b - a), 0.0, 1.0)
    return s * s * (3 - 2 * s)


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
        self.sim = ClothSim(mesh, cloth, self.ci, self.fps, self.substeps)
        self._setup_bulges(parts)
        self._setup_folds(parts)
        self._setup_occlusion(parts)
        self._setup_skirt(parts)
        self.prev_target = None
        self.fold_amp = np.zeros(V)

    # -- set-up ------------------------------------------------------------------------------------------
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
            for cap in OCCLUDERS.get(p.name, ()):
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
        self.sim.start(tgt[self.ci])
        self.prev_target = tgt[self.ci].copy()
        caps = capsules(world_pos, world_rot)
        for _ in range(frames):
            self.sim.simulate(self.prev_target, self.prev_target, caps, caps)

    # -- one frame -----------------------------------------------------------------------------------------
    def step(self, world_pos: np.ndarray, world_rot: np.ndarray):
        """Advance to this frame.  Returns (vertices (V, 3), per-vertex shading values: "fold" 0..1,
        "occlusion" 0..1, "light" 0..1)."""
        tgt, _n = self.target(world_pos, world_rot)
        caps1 = capsules(world_pos, world_rot)
        if self.sim.x is None:
            self.settle(world_pos, world_rot)
            self._caps = caps1
        caps0 = getattr(self, "_caps", caps1)
        self.sim.simulate(self.prev_target, tgt[self.ci], caps0, caps1)
        self.prev_target = tgt[self.ci].copy()
        self._caps = caps1
        out = tgt.copy()
        out[self.ci] = self.sim.x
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
            c, t = closest(x[ids], pts[ci, 0], pts[ci, 1])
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
