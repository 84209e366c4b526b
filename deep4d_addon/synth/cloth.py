"""The cloth simulation (tunic, sleeves, trousers): every cloth vertex is a particle pulled towards its skinned
target by a damped spring whose stiffness falls from the attached edge (collar, sleeve head, waistband) to the
free edge (hem, sleeve ends), under gravity, in sub-steps, with position-based constraints: distance
constraints along the mesh edges (stiff against stretching, softer against compression, so cloth bunches
instead of shrinking), strain limits, long-range attachments to the attached edge, collisions with capsules
around the bones (inelastic, from the side the cloth came from) and layering (the tunic's skirt stays outside
the trousers).  The result lags, overshoots and swings with the body's acceleration: it depends on the
motion's history, not only on the pose.

It is clamped (velocity, distance from the target, strain of every edge) so no input, including a wild
external BVH, can make it explode or NaN.
"""
from __future__ import annotations

import numpy as np

from .body import Mesh
from .capsules import CAPSULE_INDEX, CAPSULES, COLLIDE, COLLIDE_FROM_V, COLLISION_MARGIN, closest, push_out

GRAVITY = np.array([0.0, 0.0, -9.81])


class ClothSim:
    """The cloth vertices' state (positions ``x``, velocities ``vel``, cloth-local ids) and the set-up that does
    not change: stiffness, pins, collision members, rings, attachments, layers, edge colouring.

    ``ci`` are the mesh's cloth vertex ids (in order); :meth:`start` puts the cloth on a target, then
    :meth:`simulate` advances one frame."""

    def __init__(self, mesh: Mesh, cloth: np.ndarray, ci: np.ndarray, fps: float, substeps: int):
        self.mesh = mesh
        self.ci = ci
        self.fps = fps
        self.substeps = substeps
        parts = mesh.parts
        remap = -np.ones(len(mesh.vertices), dtype=np.int64)
        remap[self.ci] = np.arange(len(self.ci))
        e = mesh.edges
        ce = cloth[e[:, 0]] & cloth[e[:, 1]]
        self.c_edges = remap[e[ce]]
        self.c_kind = mesh.edge_kind[ce]
        self.c_rest = np.linalg.norm(mesh.vertices[e[ce, 0]] - mesh.vertices[e[ce, 1]], axis=1)
        ids = self._setup_stiffness(parts)
        self._setup_collisions(ids)
        inv = np.where(self.pinned, 0.0, 1.0)
        self.inv_mass = inv
        deg = np.bincount(self.c_edges.ravel(), minlength=len(self.ci)).astype(np.float64)
        self.inv_deg = 1.0 / np.maximum(deg, 1.0)
        self._colour_groups = self._colour_edges()
        self._setup_rings(parts, ids)
        self._setup_attachments(parts, ids)
        self._setup_layers(ids)
        self.x = None
        self.vel = None

    def start(self, x: np.ndarray) -> None:
        """The cloth at rest at ``x`` (cloth vertices' positions)."""
        self.x = x.copy()
        self.vel = np.zeros_like(self.x)

    # -- set-up ------------------------------------------------------------------------------------------
    def _setup_stiffness(self, parts) -> dict:
        """Each cloth vertex's pull towards its target (``k``), damping, largest distance from it and whether it
        is pinned; returns each cloth part's cloth-local vertex ids."""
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
        return ids

    def _setup_collisions(self, ids) -> None:
        """Collision capsules per cloth vertex (index lists per capsule)."""
        m = self.mesh
        pinned = self.pinned
        cv = {i: [] for i in range(len(CAPSULES))}
        cr = {i: [] for i in range(len(CAPSULES))}
        for name, loc in ids.items():
            # pinned vertices follow their target exactly
            free = loc[~pinned[loc] & (m.vert_v[self.ci[loc]] >= COLLIDE_FROM_V.get(name, 0.0))]
            for cap, extra in COLLIDE[name]:
                cv[CAPSULE_INDEX[cap]].append(free)
                cr[CAPSULE_INDEX[cap]].append(np.full(len(free), extra + COLLISION_MARGIN))
        self.cap_members = {i: (np.concatenate(v), np.concatenate(cr[i])) for i, v in cv.items() if v}

    def _setup_rings(self, parts, ids) -> None:
        """The rings of every cloth part, (rings, segs) cloth-local ids, for the hoop limit."""
        m = self.mesh
        pinned = self.pinned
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

    def _setup_layers(self, ids) -> None:
        """Layering: the tunic's skirt stays outside the trousers (their rings as a tube, every sub-step)."""
        m = self.mesh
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
                x[outer[i]] = push_out(x[outer[i]], p[i, kk], rr[i, kk], tgt[outer[i]], a[kk], b[kk])
        return x

    def _attach(self, x, slack=1.03):
        i, a, g = self._lra
        d = x[i] - x[a]
        L = np.linalg.norm(d, axis=1)
        over = L > slack * g
        if np.any(over):
            x[i[over]] = x[a[over]] + d[over] * (slack * g[over] / L[over])[:, None]
        return x

    # -- simulation --------------------------------------------------------------------------------------
    def simulate(self, t0, t1, caps0, caps1):
        """Advance one frame: the targets move from t0 to t1 and the capsules from caps0 to caps1."""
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
        fi, fj = self._shares(e0, e1)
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

    def _shares(self, e0, e1):
        """The share of an edge's correction each end takes: by inverse mass, none for a pinned end."""
        wi, wj = self.inv_mass[e0], self.inv_mass[e1]
        wsum = wi + wj
        ok = wsum > 0
        return np.where(ok, wi / np.where(ok, wsum, 1.0), 0.0), np.where(ok, wj / np.where(ok, wsum, 1.0), 0.0)

    def _collide(self, x, pts, rad, tgt):
        """Push cloth vertices out of the capsules, on the side where their target lies: cloth that a limb
        got behind (a knee coming up under a skirt) is put back on its own side instead of staying caught."""
        x = x.copy()
        for ci, (members, extra) in self.cap_members.items():
            a, b = pts[ci, 0], pts[ci, 1]
            q = x[members]
            c, t = closest(q, a, b)
            r = rad[ci, 0] + t * (rad[ci, 1] - rad[ci, 0]) + extra
            d = q - c
            dl = np.linalg.norm(d, axis=1)
            inside = dl < r
            if not np.any(inside):
                continue
            idx = members[inside]
            x[idx] = push_out(q[inside], c[inside], r[inside], tgt[idx], a, b)
        return x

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
        fi, fj = self._shares(e[:, 0], e[:, 1])
        groups = []
        for c in range(int(colour.max()) + 1):
            m = colour == c
            groups.append((e[m, 0], e[m, 1], self.c_rest[m], fi[m], fj[m]))
        return groups

