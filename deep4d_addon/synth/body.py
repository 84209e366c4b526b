"""The performer's mesh: parametric surfaces along the bones, one vertex set, one triangle list, one UV atlas.

Every part is a generalized cylinder (a closed ellipse swept along a smoothed path through the bind-pose
joints, with the radii and centre offsets of a profile, plus static bumps such as the nose and ears);
closed ends are poles.  Parts overlap where they meet (the head's neck goes down inside the collar, the
arms start inside the sleeves, the calves end inside the shoes) so the figure reads as one person.  Only
the outer surface exists, as in a real volumetric capture: there is no body under the clothes.

The mesh is modelled in an A-pose (see :func:`rig.bind_pose`) and skinned to the 22 joints; the cloth
parts (tunic, sleeves, trousers) are later simulated rather than skinned (:mod:`.deform`).

Each part has a rectangular chart in the UV atlas (u around the part, v along it), sized by the part's
circumference and length so texel density is about even, packed on shelves with a margin between charts.
Because a part's surface is a function of (u, v), the texture painter can find the bind-pose 3D point and
normal of any texel analytically (:meth:`Part.surface`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..rig import quat
from ..rig.skeleton import Skeleton
from . import rig
from .motion import curve

TWO_PI = 2.0 * np.pi


@dataclass
class Part:
    name: str
    kind: str                         # "skin" or "cloth"
    rings: int
    segs: int
    station_v: np.ndarray             # (K,) meridian coordinate 0..1 of the dense stations
    centre: np.ndarray                # (K, 3)
    side: np.ndarray                  # (K, 3) unit, theta = 0
    front: np.ndarray                 # (K, 3) unit, theta = pi/2
    rx: np.ndarray                    # (K,)
    ry: np.ndarray                    # (K,)
    close_start: bool
    close_end: bool
    bones: list                       # candidate joint names for skinning
    sigma: float                      # skinning falloff (m)
    weight_by: str = "axis"           # "axis": by the ring centre; "vertex": by the vertex itself
    floor: float | None = None        # flatten the surface at this height (soles)
    bumps: list = field(default_factory=list)    # (v0, sigma_v, theta0, sigma_theta, amplitude)
    density: float = 1.0              # relative texel density in the atlas
    length: float = 0.0               # meridian length (m)
    circumference: float = 0.0        # mean circumference (m)
    # filled in by build_mesh
    first: int = 0                    # first vertex index
    count: int = 0
    chart: tuple = (0.0, 0.0, 1.0, 1.0)   # x0, y0, w, h in UV units
    bias: dict = field(default_factory=dict)     # joint name -> metres taken off its distance (skinning)

    def _at(self, v):
        v = np.clip(np.asarray(v, dtype=np.float64), 0.0, 1.0)
        sv = self.station_v

        def lerp(a):
            if a.ndim == 1:
                return np.interp(v, sv, a)
            return np.stack([np.interp(v, sv, a[:, k]) for k in range(a.shape[1])], axis=-1)
        return lerp(self.centre), lerp(self.side), lerp(self.front), lerp(self.rx), lerp(self.ry)

    def radial_offset(self, u, v):
        theta = TWO_PI * np.asarray(u) - 0.5 * np.pi
        off = np.zeros(np.broadcast(np.asarray(u), np.asarray(v)).shape)
        for v0, sv, t0, st, amp in self.bumps:
            dth = np.angle(np.exp(1j * (theta - t0)))
            off = off + amp * np.exp(-0.5 * ((np.asarray(v) - v0) / sv) ** 2 - 0.5 * (dth / st) ** 2)
        return off

    def surface(self, u, v):
        """Bind-pose points (N, 3) at chart coordinates u (around, 0..1) and v (along, 0..1)."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        c, s, f, rx, ry = self._at(v)
        theta = TWO_PI * u - 0.5 * np.pi
        ct, st = np.cos(theta), np.sin(theta)
        # The ellipse's outward normal direction, for the bumps.
        nrm = (ry * ct)[..., None] * s + (rx * st)[..., None] * f
        nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
        p = c + (rx * ct)[..., None] * s + (ry * st)[..., None] * f
        p = p + self.radial_offset(u, v)[..., None] * nrm
        if self.floor is not None:
            p[..., 2] = np.maximum(p[..., 2], self.floor)
        return p

    def surface_normal(self, u, v, eps=1e-3):
        """Outward unit normals at (u, v), by finite differences of :meth:`surface`."""
        u = np.asarray(u, dtype=np.float64)
        v = np.clip(np.asarray(v, dtype=np.float64), eps, 1.0 - eps)
        du = self.surface(u + eps, v) - self.surface(u - eps, v)
        dv = self.surface(u, v + eps) - self.surface(u, v - eps)
        n = np.cross(du, dv)
        c, *_ = self._at(v)
        p = self.surface(u, v)
        flip = np.sum(n * (p - c), axis=-1) < 0
        n[flip] *= -1.0
        ln = np.linalg.norm(n, axis=-1, keepdims=True)
        # Degenerate (poles, flattened soles): fall back to the radial direction.
        bad = ln[..., 0] < 1e-12
        n = n / np.maximum(ln, 1e-12)
        if np.any(bad):
            r = p - c
            r /= np.maximum(np.linalg.norm(r, axis=-1, keepdims=True), 1e-12)
            n[bad] = r[bad]
        return n


def _smooth_path(points: np.ndarray, n: int, smooth: float) -> tuple[np.ndarray, np.ndarray]:
    """A dense, slightly smoothed polyline through ``points``: (n, 3) positions and arc fraction (n,)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, cum[-1], n)
    dense = np.stack([np.interp(s, cum, points[:, k]) for k in range(3)], axis=-1)
    if smooth > 0 and len(points) > 2:
        # Gaussian smoothing of the interior, ends pinned, rounds the corners at the joints.
        sig = smooth / max(cum[-1], 1e-9) * n
        half = int(3 * sig) + 1
        ker = np.exp(-0.5 * (np.arange(-half, half + 1) / max(sig, 1e-6)) ** 2)
        ker /= ker.sum()
        pad = np.concatenate([np.repeat(2 * dense[:1] - dense[1:half + 1][::-1], 1, axis=0), dense,
                              2 * dense[-1:] - dense[-half - 1:-1][::-1]])
        dense = np.stack([np.convolve(pad[:, k], ker, mode="valid") for k in range(3)], axis=-1)
    return dense, s / max(cum[-1], 1e-12)


def make_part(name, kind, points, profile, front_ref, rings, segs, *, bones, sigma, close_start=False,
              close_end=False, weight_by="axis", floor=None, bumps=(), density=1.0, smooth=0.04,
              profile_by="fraction", stations=256) -> Part:
    """A part swept along ``points`` (bind pose).  ``profile``: rows (s, rx, ry[, front offset]) with s the
    arc fraction (``profile_by="fraction"``) or the distance from the first point in metres ("distance")."""
    points = np.asarray(points, dtype=np.float64)
    path, frac = _smooth_path(points, stations, smooth)
    total = float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))
    prof = np.asarray(profile, dtype=np.float64)
    if prof.shape[1] == 3:
        prof = np.concatenate([prof, np.zeros((len(prof), 1))], axis=1)
    sp = prof[:, 0] / total if profile_by == "distance" else prof[:, 0]
    rx = np.maximum(curve(list(zip(sp, prof[:, 1])), frac), 0.0)
    ry = np.maximum(curve(list(zip(sp, prof[:, 2])), frac), 0.0)
    off = curve(list(zip(sp, prof[:, 3])), frac)
    if close_start:
        rx[0] = ry[0] = 0.0
    if close_end:
        rx[-1] = ry[-1] = 0.0
    tan = np.gradient(path, axis=0)
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
    fr = np.asarray(front_ref, dtype=np.float64)
    fr = np.broadcast_to(fr, path.shape)
    front = fr - np.sum(fr * tan, axis=1, keepdims=True) * tan
    front /= np.maximum(np.linalg.norm(front, axis=1, keepdims=True), 1e-12)
    side = np.cross(tan, front)
    centre = path + off[:, None] * front
    # Meridian arc length: the centre's travel and the change of radius both stretch the surface.
    rm = 0.5 * (rx + ry)
    dl = np.sqrt(np.sum(np.diff(centre, axis=0) ** 2, axis=1) + np.diff(rm) ** 2)
    cum = np.concatenate([[0.0], np.cumsum(dl)])
    station_v = cum / cum[-1]
    circ = float(np.mean(np.pi * (3 * (rx + ry) - np.sqrt(np.maximum((3 * rx + ry) * (rx + 3 * ry), 0)))))
    bumps_v = []
    for b in bumps:
        # bumps are given with v as an arc fraction of the path; convert to the meridian coordinate
        v0 = float(np.interp(b[0], frac, station_v))
        bumps_v.append((v0,) + tuple(b[1:]))
    return Part(name, kind, int(rings), int(segs), station_v, centre, side, front, rx, ry, close_start,
                close_end, list(bones), float(sigma), weight_by, floor, bumps_v, float(density),
                float(cum[-1]), circ)


# -- the performer -----------------------------------------------------------------------------------------

def _scaled(n, density, minimum):
    return max(minimum, int(round(n * density)))


def _even(n):
    return n + (n % 2)


def make_parts(skeleton: Skeleton, density: float = 1.0) -> list[Part]:
    bpos, brot = rig.bind_pose(skeleton)
    ends = rig.bone_ends(bpos[None], brot[None])[0]
    J = rig.J

    def P(name):
        return bpos[J[name]]

    def E(name):
        return ends[J[name]]

    R = lambda n, m=4: _scaled(n, density, m)          # noqa: E731
    S = lambda n, m=6: _even(_scaled(n, density, m))   # noqa: E731
    front = np.array([0.0, -1.0, 0.0])
    parts = []

    # Head and neck, one surface of revolution; profile rows (z, rx, ry, y of the centre).
    zb, zt = 1.40, 1.752
    head_prof = [(1.40, .060, .060, .012), (1.47, .057, .059, .012), (1.52, .057, .060, .010),
                 (1.545, .062, .072, .000), (1.57, .070, .088, -.010), (1.61, .077, .097, -.008),
                 (1.66, .080, .100, -.002), (1.70, .075, .094, .004), (1.73, .058, .073, .006),
                 (1.745, .036, .046, .006), (1.752, 0.0, 0.0, .006)]
    prof = [((z - zb) / (zt - zb), rx, ry, -y) for z, rx, ry, y in head_prof]   # front axis is -Y
    fz = lambda z: (z - zb) / (zt - zb)                 # noqa: E731
    parts.append(make_part(
        "head", "skin", [(0, 0, zb), (0, 0, zt)], prof, front, R(22, 8), S(20, 10), close_end=True,
        bones=["Spine2", "Neck", "Head"], sigma=0.035, smooth=0.0, density=1.7,
        bumps=[(fz(1.624), 0.045, 0.5 * np.pi, 0.20, 0.017),      # nose
               (fz(1.556), 0.035, 0.5 * np.pi, 0.45, 0.007),      # chin
               (fz(1.625), 0.05, 0.0, 0.16, 0.011), (fz(1.625), 0.05, np.pi, 0.16, 0.011),   # ears
               (fz(1.70), 0.10, -0.5 * np.pi, 0.9, 0.008)]))     # hair volume at the back

    # The tunic: a loose long shirt from the collar to mid-thigh, hem free below the hips.
    tz0, tz1 = 1.478, 0.62
    tunic_prof = [(1.478, .076, .070, .012), (1.470, .095, .078, .012), (1.455, .148, .094, .010),
                  (1.435, .186, .110, .008), (1.41, .204, .121, .006), (1.38, .203, .128, .004),
                  (1.33, .186, .134, .000), (1.25, .178, .136, -.004), (1.15, .172, .132, -.002),
                  (1.05, .180, .134, .000), (0.95, .196, .142, .000), (0.82, .210, .152, .000),
                  (0.70, .225, .163, .000), (0.62, .238, .173, .000)]
    prof = [((tz0 - z) / (tz0 - tz1), rx, ry, -y) for z, rx, ry, y in tunic_prof]
    parts.append(make_part(
        "tunic", "cloth", [(0, 0, tz0), (0, 0, tz1)], prof, front, R(28, 6), S(40, 12),
        bones=["Hips", "Spine", "Spine1", "Spine2"], sigma=0.07, smooth=0.0))

    for side, sx in (("L", 1.0), ("R", -1.0)):
        full = "Left" if side == "L" else "Right"
        sh, el, wr = P(full + "Arm"), P(full + "ForeArm"), P(full + "Hand")
        d_up = (el - sh) / np.linalg.norm(el - sh)
        d_lo = (wr - el) / np.linalg.norm(wr - el)
        upper = np.linalg.norm(el - sh)
        # Sleeve: from inside the shoulder to just below the elbow, flaring like a bell.  The sleeve head is
        # closed (a cap inside the shoulder), so no opening shows when the arm turns.
        parts.append(make_part(
            f"sleeve_{side}", "cloth", [sh - 0.03 * d_up, sh + 1.1 * upper * d_up],
            [(0.0, 0.0, 0.0), (0.05, .048, .053), (0.13, .066, .071), (0.35, .074, .077), (0.7, .080, .083),
             (1.0, .094, .097)],
            front, R(13, 5), S(20, 8), close_start=True, bones=[full + "Arm"],
            sigma=0.05, smooth=0.0))
        # Bare arm from under the sleeve to the wrist (rows: distance from the shoulder joint, rx, ry).
        arm_pts = [sh + 0.30 * upper * d_up, el, wr + 0.01 * d_lo]
        start = 0.30 * upper
        arm_prof = [(0.087, .046, .048), (0.15, .046, .049), (0.22, .043, .045), (0.28, .041, .042),
                    (0.31, .044, .045), (0.38, .042, .043), (0.45, .036, .038), (0.50, .030, .034),
                    (0.545, .023, .029)]
        parts.append(make_part(
            f"arm_{side}", "skin", arm_pts, [(d - start, a, b) for d, a, b in arm_prof], front, R(14, 5), S(12, 6),
            bones=[full + "Arm", full + "ForeArm", full + "Hand"], sigma=0.045, profile_by="distance",
            smooth=0.03))
        # Hand: a mitten with a thumb, the back of the hand towards ``front``.
        hand_dir = (E(full + "Hand") - wr) / np.linalg.norm(E(full + "Hand") - wr)
        back = quat.rotate(brot[J[full + "Hand"]], np.array([0.0, 0.0, 1.0]))
        hand_prof = [(0.0, 0, 0), (0.007, .020, .016), (0.015, .026, .019), (0.045, .036, .019),
                     (0.085, .044, .017), (0.115, .045, .015), (0.145, .041, .013), (0.175, .037, .012),
                     (0.192, .028, .010), (0.2, 0, 0)]
        # The thumb points forward (-Y) in the T-pose; find its angle in the hand's frame, a little
        # towards the palm (-back).
        thumb = quat.rotate(brot[J[full + "Hand"]], np.array([0.0, -1.0, 0.0]))
        hside = np.cross(hand_dir, back)
        thumb_theta = float(np.arctan2(np.dot(thumb, back) - 0.45, np.dot(thumb, hside)))
        parts.append(make_part(
            f"hand_{side}", "skin", [wr - 0.015 * hand_dir, wr + 0.185 * hand_dir], hand_prof, back,
            R(10, 5), S(10, 6), close_start=True, close_end=True, bones=[full + "ForeArm", full + "Hand"],
            sigma=0.03, profile_by="distance", smooth=0.0, density=0.9,
            bumps=[(0.3, 0.1, thumb_theta, 0.35, 0.012)]))
        # Loose calf-length trousers from the waist (under the tunic) to below the knee.
        hip, knee, ankle = P(full + "UpLeg"), P(full + "Leg"), P(full + "Foot")
        top = np.array([sx * 0.078, 0.0, 1.0])
        hem = knee + 0.36 * (ankle - knee)
        tr_prof = [(1.00, .082, .090), (0.93, .090, .096), (0.85, .096, .101), (0.75, .097, .101), (0.60, .091, .095),
                   (0.48, .083, .087), (0.40, .086, .090), (hem[2], .094, .097)]
        pts = [top, hip, knee, hem]
        zs = [p[2] for p in pts]
        # profile rows by height -> arc fraction along this (nearly vertical) path
        seglen = np.linalg.norm(np.diff(np.array(pts), axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seglen)]) / seglen.sum()
        prof = [(float(np.interp(-z, -np.array(zs), cum)), a, b) for z, a, b in tr_prof]
        parts.append(make_part(
            f"trousers_{side}", "cloth", pts, prof, front, R(19, 5), S(18, 8),
            bones=["Hips", full + "UpLeg", full + "Leg"], sigma=0.09, smooth=0.05))
        parts[-1].bias = {"Hips": 0.06}
        # Bare calf from inside the trousers to inside the shoe; the calf muscle bulges at the back.
        c_top, c_bot = knee + np.array([0, 0, -0.075]), ankle + np.array([0, 0, 0.005])
        calf_prof = [(0.405, .054, .056, -.002), (0.37, .057, .060, -.006), (0.32, .055, .058, -.006),
                     (0.26, .048, .050, -.003), (0.18, .039, .040, 0.0), (0.12, .034, .036, 0.0),
                     (0.085, .033, .036, 0.0)]
        zc0, zc1 = c_top[2], c_bot[2]
        prof = [((zc0 - z) / (zc0 - zc1), a, b, o) for z, a, b, o in calf_prof]
        parts.append(make_part(
            f"calf_{side}", "skin", [c_top, c_bot], prof, front, R(10, 4), S(12, 6),
            bones=[full + "Leg", full + "Foot"], sigma=0.03, smooth=0.0))
        # Shoe: heel to toe along the foot, flat sole.
        x = ankle[0]
        shoe_prof = [(0.0, 0, 0, 0), (0.01, .028, .032, 0.0), (0.03, .036, .046, .005), (0.07, .040, .055, .012),
                     (0.12, .044, .046, .005), (0.17, .047, .037, -.004), (0.22, .046, .031, -.009),
                     (0.26, .038, .025, -.011), (0.28, .026, .018, -.012), (0.29, 0, 0, -.012)]
        parts.append(make_part(
            f"shoe_{side}", "skin", [(x, 0.075, 0.05), (x, -0.215, 0.035)], shoe_prof,
            np.array([0.0, 0.0, 1.0]), R(12, 5), S(14, 8), close_start=True, close_end=True,
            bones=[full + "Foot", full + "ToeBase"], sigma=0.03, weight_by="vertex", floor=0.0,
            profile_by="distance", smooth=0.0, density=0.9))
    return parts


# -- mesh --------------------------------------------------------------------------------------------------

@dataclass
class Mesh:
    vertices: np.ndarray      # (V, 3) bind pose
    normals: np.ndarray       # (V, 3)
    faces: np.ndarray         # (F, 3) int32
    uv: np.ndarray            # (F, 3, 2) float32
    face_part: np.ndarray     # (F,) part index
    vert_part: np.ndarray     # (V,) part index
    vert_u: np.ndarray        # (V,) chart coordinates
    vert_v: np.ndarray
    vert_ring: np.ndarray     # (V,) ring index within the part
    vert_seg: np.ndarray      # (V,) segment index (-1 for poles)
    edges: np.ndarray         # (E, 2) unique
    edge_kind: np.ndarray     # (E,) 0 along the part (axial), 1 around it (ring), 2 diagonal
    parts: list


def _part_grid(part: Part):
    """Vertex (u, v) and topology of one part.  Returns uv per vertex, ring/seg ids, faces, face uvs."""
    R, S = part.rings, part.segs
    vs = np.linspace(0.0, 1.0, R)
    ring_ids, seg_ids, us, vv = [], [], [], []
    index = {}
    for r in range(R):
        pole = (r == 0 and part.close_start) or (r == R - 1 and part.close_end)
        if pole:
            index[(r, None)] = len(us)
            ring_ids.append(r), seg_ids.append(-1), us.append(0.5), vv.append(vs[r])
            continue
        for s in range(S):
            index[(r, s)] = len(us)
            ring_ids.append(r), seg_ids.append(s), us.append(s / S), vv.append(vs[r])
    faces, fuv = [], []

    def vid(r, s):
        if (r, None) in index:
            return index[(r, None)]
        return index[(r, s % S)]

    for r in range(R - 1):
        p0 = (r, None) in index
        p1 = (r + 1, None) in index
        for s in range(S):
            u0, u1 = s / S, (s + 1) / S
            um = (s + 0.5) / S
            a, b = vid(r, s), vid(r, s + 1)
            c, d = vid(r + 1, s + 1), vid(r + 1, s)
            if p0:
                faces.append((a, c, d)), fuv.append(((um, vs[r]), (u1, vs[r + 1]), (u0, vs[r + 1])))
            elif p1:
                faces.append((a, b, c)), fuv.append(((u0, vs[r]), (u1, vs[r]), (um, vs[r + 1])))
            else:
                # alternate the diagonal so the triangulation has no direction bias
                if (r + s) % 2 == 0:
                    faces.append((a, b, c)), fuv.append(((u0, vs[r]), (u1, vs[r]), (u1, vs[r + 1])))
                    faces.append((a, c, d)), fuv.append(((u0, vs[r]), (u1, vs[r + 1]), (u0, vs[r + 1])))
                else:
                    faces.append((a, b, d)), fuv.append(((u0, vs[r]), (u1, vs[r]), (u0, vs[r + 1])))
                    faces.append((b, c, d)), fuv.append(((u1, vs[r]), (u1, vs[r + 1]), (u0, vs[r + 1])))
    return (np.array(us), np.array(vv), np.array(ring_ids), np.array(seg_ids),
            np.array(faces, dtype=np.int64), np.array(fuv, dtype=np.float64))


def _skyline(sizes, order, margin):
    """Bottom-left skyline packing of rectangles (w, h) into the unit square; None if they do not fit."""
    sky = [(0.0, 1.0, 0.0)]            # segments (x, width, height of the top)
    rects = {}
    for i in order:
        w, h = sizes[i][0] + margin, sizes[i][1] + margin
        best = None
        for k in range(len(sky)):
            x = sky[k][0]
            if x + w > 1.0 - margin + 1e-12:
                break
            # the rectangle rests on the highest segment it spans
            top, span, j = 0.0, 0.0, k
            while span < w - 1e-12 and j < len(sky):
                top = max(top, sky[j][2])
                span += sky[j][1]
                j += 1
            if span < w - 1e-12:
                break
            if top + h > 1.0 - margin + 1e-12:
                continue
            if best is None or top < best[1] - 1e-12:
                best = (x, top)
        if best is None:
            return None
        x, y = best
        rects[i] = (x + margin, y + margin, sizes[i][0], sizes[i][1])
        # raise the skyline under the new rectangle
        new = []
        for sx, sw, sh in sky:
            ex = sx + sw
            if ex <= x + 1e-12 or sx >= x + w - 1e-12:
                new.append((sx, sw, sh))
                continue
            if sx < x:
                new.append((sx, x - sx, sh))
            if ex > x + w:
                new.append((x + w, ex - (x + w), sh))
        new.append((x, w, y + h))
        new.sort()
        merged = [new[0]]
        for seg in new[1:]:
            if abs(seg[2] - merged[-1][2]) < 1e-12 and abs(merged[-1][0] + merged[-1][1] - seg[0]) < 1e-12:
                merged[-1] = (merged[-1][0], merged[-1][1] + seg[1], seg[2])
            else:
                merged.append(seg)
        sky = merged
    return rects


def pack_atlas(parts: list[Part], texture_size: int) -> None:
    """Place every part's chart in [0, 1]^2 at the largest common scale that fits (skyline packing, tallest
    first), with a margin of a few texels between charts.  Chart sizes follow each part's circumference
    and length (times its texel density), so texel density is about even over the body."""
    margin = max(2.5 / texture_size, 0.003)
    base = [(p.circumference * np.sqrt(p.density), p.length * np.sqrt(p.density)) for p in parts]
    order = sorted(range(len(parts)), key=lambda i: (-base[i][1], -base[i][0], i))

    def place(scale):
        return _skyline([(w * scale, h * scale) for w, h in base], order, margin)

    lo, hi = 0.01, 10.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if place(mid) is None:
            hi = mid
        else:
            lo = mid
    rects = place(lo)
    for i, p in enumerate(parts):
        p.chart = rects[i]


def build_mesh(parts: list[Part], texture_size: int) -> Mesh:
    pack_atlas(parts, texture_size)
    verts, norms, faces, uvs, fpart, vpart, vu, vv, vring, vseg = ([] for _ in range(10))
    base = 0
    for pi, part in enumerate(parts):
        us, vs, rid, sid, f, fuv = _part_grid(part)
        p = part.surface(us, vs)
        n = part.surface_normal(us, vs)
        # Poles: the normal points along the path.
        poles = sid < 0
        if np.any(poles):
            mid = part._at(np.array([0.5]))[0][0]
            for k in np.nonzero(poles)[0]:
                d = p[k] - mid
                n[k] = d / max(np.linalg.norm(d), 1e-12)
        # Outward winding: compare one face normal per part with the surface normal.
        tri = p[f]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        score = np.sum(fn * n[f].mean(axis=1), axis=1)
        if np.sum(score) < 0:
            f = f[:, [0, 2, 1]]
            fuv = fuv[:, [0, 2, 1]]
        x0, y0, w, h = part.chart
        fuv_atlas = np.stack([x0 + fuv[..., 0] * w, y0 + fuv[..., 1] * h], axis=-1)
        part.first, part.count = base, len(us)
        verts.append(p), norms.append(n), faces.append(f + base), uvs.append(fuv_atlas)
        fpart.append(np.full(len(f), pi)), vpart.append(np.full(len(us), pi))
        vu.append(us), vv.append(vs), vring.append(rid), vseg.append(sid)
        base += len(us)
    V = np.concatenate(verts)
    F = np.concatenate(faces).astype(np.int32)
    ring = np.concatenate(vring)
    seg = np.concatenate(vseg)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    same_ring = ring[e[:, 0]] == ring[e[:, 1]]
    same_seg = (seg[e[:, 0]] == seg[e[:, 1]]) | (seg[e[:, 0]] < 0) | (seg[e[:, 1]] < 0)
    kind = np.where(same_ring, 1, np.where(same_seg, 0, 2))
    return Mesh(V, np.concatenate(norms), F, np.concatenate(uvs).astype(np.float32), np.concatenate(fpart),
                np.concatenate(vpart), np.concatenate(vu), np.concatenate(vv), ring, seg, e, kind, parts)


# -- skinning weights ---------------------------------------------------------------------------------------

def _seg_dist(p, a, b):
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=-1) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def skin_weights(mesh: Mesh, skeleton: Skeleton, influences: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(V, k) joint indices and weights: smooth falloff with the distance to each candidate bone."""
    bpos, brot = rig.bind_pose(skeleton)
    ends = rig.bone_ends(bpos[None], brot[None])[0]
    V = len(mesh.vertices)
    idx = np.zeros((V, influences), dtype=np.int64)
    wts = np.zeros((V, influences))
    for part in mesh.parts:
        sl = slice(part.first, part.first + part.count)
        if part.weight_by == "axis":
            q, *_ = part._at(mesh.vert_v[sl])
        else:
            q = mesh.vertices[sl]
        cands = [rig.J[b] for b in part.bones]
        d = np.stack([np.maximum(_seg_dist(q, bpos[j], ends[j]) - part.bias.get(b, 0.0), 0.0)
                      for b, j in zip(part.bones, cands)], axis=1)
        logits = -(d ** 2 - d.min(axis=1, keepdims=True) ** 2) / part.sigma ** 2
        w = np.exp(logits)
        w /= w.sum(axis=1, keepdims=True)
        if part.name == "tunic":
            # The shoulders of the tunic ride on the shoulder girdle and the arms, not on the spine.
            p = mesh.vertices[sl]
            left = (p[:, 0] > 0).astype(float)
            sh = 0.6 * _smooth01(0.10, 0.20, np.abs(p[:, 0])) * _smooth01(1.33, 1.42, p[:, 2])
            arm = 0.25 * _smooth01(0.15, 0.21, np.abs(p[:, 0])) * _smooth01(1.30, 1.40, p[:, 2])
            sh = np.minimum(sh, 1.0 - arm)
            rest = np.clip(1.0 - sh - arm, 0.0, 1.0)
            cands = cands + [rig.J["LeftShoulder"], rig.J["RightShoulder"], rig.J["LeftArm"], rig.J["RightArm"]]
            w = np.concatenate([w * rest[:, None], (sh * left)[:, None], (sh * (1 - left))[:, None],
                                (arm * left)[:, None], (arm * (1 - left))[:, None]], axis=1)
        k = min(influences, w.shape[1])
        top = np.argsort(-w, axis=1, kind="stable")[:, :k]
        wt = np.take_along_axis(w, top, axis=1)
        wt /= wt.sum(axis=1, keepdims=True)
        idx[sl, :k] = np.array(cands)[top]
        wts[sl, :k] = wt
        if k < influences:
            idx[sl, k:] = idx[sl, :1]
    return idx, wts


def _smooth01(a, b, x):
    s = np.clip((x - a) / (b - a), 0.0, 1.0)
    return s * s * (3 - 2 * s)
