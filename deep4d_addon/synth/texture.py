"""Per-frame textures: a static printed albedo times pose-dependent shading.

Once per character and texture size, the UV triangles are rasterised (vectorised numpy) into a per-texel
triangle id and barycentric coordinates, and the albedo is painted: Breton stripes, a chest logo and the
text "DEEP4D" in a small bitmap font on the tunic, tartan on the trousers, a face and hair on the head,
skin, socks, shoes with laces.  Painting works in the bind pose's 3D space (each texel's surface point is
known analytically), so prints are straight and the face is not distorted by the UV layout.

Each frame then only interpolates a few per-vertex values (fold strength, ambient occlusion from nearby
body parts, soft top lighting as a studio capture bakes in) through the precomputed barycentrics and
multiplies them into the albedo; fold lines darken along the same fold pattern the geometry uses, so a
compressed elbow gets darker creases.  A 1024^2 texture takes a few tens of milliseconds.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .body import Mesh, Part
from .deform import fold_phase

# 5x7 bitmap glyphs, rows top to bottom.
FONT = {
    "D": ["1110.", "1..1.", "1...1", "1...1", "1...1", "1..1.", "1110."],
    "E": ["11111", "1....", "1....", "1111.", "1....", "1....", "11111"],
    "P": ["1111.", "1...1", "1...1", "1111.", "1....", "1....", "1...."],
    "4": ["...1.", "..11.", ".1.1.", "1..1.", "11111", "...1.", "...1."],
    "S": [".1111", "1....", "1....", ".111.", "....1", "....1", "1111."],
    "Y": ["1...1", "1...1", ".1.1.", "..1..", "..1..", "..1..", "..1.."],
    "N": ["1...1", "11..1", "1.1.1", "1..11", "1...1", "1...1", "1...1"],
    "T": ["11111", "..1..", "..1..", "..1..", "..1..", "..1..", "..1.."],
    "H": ["1...1", "1...1", "1...1", "11111", "1...1", "1...1", "1...1"],
    " ": [".....", ".....", ".....", ".....", ".....", ".....", "....."],
}
_GLYPHS = {k: np.array([[c == "1" for c in row] for row in v]) for k, v in FONT.items()}


def text_coverage(x: np.ndarray, y: np.ndarray, text: str, height: float, pixel: float) -> np.ndarray:
    """Anti-aliased :func:`text_mask`: the fraction of a texel of size ``pixel`` (metres) the text covers."""
    out = np.zeros(np.shape(x))
    for dx in (-0.375, -0.125, 0.125, 0.375):
        for dy in (-0.375, -0.125, 0.125, 0.375):
            out += text_mask(x + dx * pixel, y + dy * pixel, text, height)
    return out / 16.0


def text_mask(x: np.ndarray, y: np.ndarray, text: str, height: float) -> np.ndarray:
    """True where (x, y) (metres; text centred on the origin, y up) falls on a lit pixel of ``text``."""
    cell = height / 7.0
    width = (6 * len(text) - 1) * cell
    col = np.floor((x + 0.5 * width) / cell).astype(np.int64)
    row = np.floor((0.5 * height - y) / cell).astype(np.int64)
    inside = (col >= 0) & (col < 6 * len(text)) & (row >= 0) & (row < 7)
    ch = np.clip(col // 6, 0, len(text) - 1)
    cc = col % 6
    out = np.zeros(x.shape, dtype=bool)
    lit = inside & (cc < 5)
    for i, c in enumerate(text):
        g = _GLYPHS.get(c.upper(), _GLYPHS[" "])
        m = lit & (ch == i)
        if np.any(m):
            out[m] = g[np.clip(row[m], 0, 6), np.clip(cc[m], 0, 4)]
    return out


# -- rasterising the atlas --------------------------------------------------------------------------------

def rasterize(uv: np.ndarray, size: int, chunk: int = 4_000_000):
    """Per-texel triangle id (size*size,) int32 (-1 where none) and barycentrics (size*size, 3) float32.

    Texel (row r, column c) has its centre at u = (c + 0.5) / size, v = 1 - (r + 0.5) / size (row 0 = top).
    """
    H = W = int(size)
    tri = np.empty(H * W, dtype=np.int32)
    tri.fill(-1)
    bary = np.zeros((H * W, 3), dtype=np.float32)
    # Triangle corners in pixel space: x = u * W - 0.5, y = (1 - v) * H - 0.5 (texel centres at integers).
    px = uv[:, :, 0].astype(np.float64) * W - 0.5
    py = (1.0 - uv[:, :, 1].astype(np.float64)) * H - 0.5
    x0 = np.clip(np.floor(px.min(axis=1)).astype(np.int64), 0, W - 1)
    x1 = np.clip(np.ceil(px.max(axis=1)).astype(np.int64), 0, W - 1)
    y0 = np.clip(np.floor(py.min(axis=1)).astype(np.int64), 0, H - 1)
    y1 = np.clip(np.ceil(py.max(axis=1)).astype(np.int64), 0, H - 1)
    bw, bh = x1 - x0 + 1, y1 - y0 + 1
    order = np.argsort(bw * bh, kind="stable")
    i = 0
    F = len(uv)
    while i < F:
        # a chunk of triangles of similar size, padded to the largest box in it
        j = i
        mw = mh = 1
        while j < F:
            f = order[j]
            nw, nh = max(mw, bw[f]), max(mh, bh[f])
            if (j - i + 1) * nw * nh > chunk and j > i:
                break
            mw, mh = nw, nh
            j += 1
        fs = order[i:j]
        gx = x0[fs, None, None] + np.arange(mw)[None, None, :]
        gy = y0[fs, None, None] + np.arange(mh)[None, :, None]
        ax, ay = px[fs, 0, None, None], py[fs, 0, None, None]
        bx, by = px[fs, 1, None, None], py[fs, 1, None, None]
        cx, cy = px[fs, 2, None, None], py[fs, 2, None, None]
        den = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
        den = np.where(np.abs(den) < 1e-12, 1e-12, den)
        l0 = ((by - cy) * (gx - cx) + (cx - bx) * (gy - cy)) / den
        l1 = ((cy - ay) * (gx - cx) + (ax - cx) * (gy - cy)) / den
        l2 = 1.0 - l0 - l1
        eps = -1e-7
        ok = (l0 >= eps) & (l1 >= eps) & (l2 >= eps) & (gx <= x1[fs, None, None]) & (gy <= y1[fs, None, None])
        k, r, c = np.nonzero(ok)
        flat = (y0[fs][k] + r) * W + (x0[fs][k] + c)
        tri[flat] = fs[k]
        bary[flat] = np.stack([l0[k, r, c], l1[k, r, c], l2[k, r, c]], axis=1)
        i = j
    return tri, bary


def dilate(tri: np.ndarray, size: int, uv: np.ndarray, passes: int):
    """Grow the triangle id map into uncovered texels (``passes`` pixels), so bilinear filtering and
    mip-mapping at chart borders never see the background.  Returns the new ids and their barycentrics
    (extrapolated, then clamped into the triangle)."""
    H = W = int(size)
    t = tri.reshape(H, W).copy()
    filled = np.zeros((H, W), dtype=bool)
    for _ in range(passes):
        empty = t < 0
        if not empty.any():
            break
        src = np.full((H, W), -1, dtype=np.int32)
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            sh = np.full((H, W), -1, dtype=np.int32)
            ys = slice(max(dy, 0), H + min(dy, 0))
            yd = slice(max(-dy, 0), H + min(-dy, 0))
            xs = slice(max(dx, 0), W + min(dx, 0))
            xd = slice(max(-dx, 0), W + min(-dx, 0))
            sh[yd, xd] = t[ys, xs]
            src = np.where((src < 0) & (sh >= 0), sh, src)
        new = empty & (src >= 0)
        t[new] = src[new]
        filled |= new
    t = t.ravel()
    idx = np.nonzero(filled.ravel())[0]
    bary = None
    if len(idx):
        f = t[idx]
        r, c = np.divmod(idx, W)
        gx, gy = c.astype(np.float64), r.astype(np.float64)
        px = uv[f, :, 0].astype(np.float64) * W - 0.5
        py = (1.0 - uv[f, :, 1].astype(np.float64)) * H - 0.5
        den = (py[:, 1] - py[:, 2]) * (px[:, 0] - px[:, 2]) + (px[:, 2] - px[:, 1]) * (py[:, 0] - py[:, 2])
        den = np.where(np.abs(den) < 1e-12, 1e-12, den)
        l0 = ((py[:, 1] - py[:, 2]) * (gx - px[:, 2]) + (px[:, 2] - px[:, 1]) * (gy - py[:, 2])) / den
        l1 = ((py[:, 2] - py[:, 0]) * (gx - px[:, 2]) + (px[:, 0] - px[:, 2]) * (gy - py[:, 2])) / den
        b = np.clip(np.stack([l0, l1, 1.0 - l0 - l1], axis=1), 0.0, None)
        bary = (b / np.maximum(b.sum(axis=1, keepdims=True), 1e-12)).astype(np.float32)
    return t, idx, bary


# -- painting ---------------------------------------------------------------------------------------------

def _mix(a, b, t):
    t = np.asarray(t, dtype=np.float64)[..., None]
    return a * (1.0 - t) + np.asarray(b, dtype=np.float64) * t


def _sstep(a, b, x):
    s = np.clip((x - a) / (b - a), 0.0, 1.0)
    return s * s * (3 - 2 * s)


def _value_noise(x, y, seed, scale):
    """Smooth 2D value noise in [-1, 1] at (x, y) / scale, deterministic for ``seed``."""
    gx, gy = x / scale, y / scale
    ix, iy = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
    fx, fy = gx - ix, gy - iy

    def h(a, b):
        v = (a * 73856093) ^ (b * 19349663) ^ (seed * 83492791)
        v = (v ^ (v >> 13)) * 1274126177
        return ((v & 0xFFFF) / 32767.5) - 1.0
    sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    a = h(ix, iy) * (1 - sx) + h(ix + 1, iy) * sx
    b = h(ix, iy + 1) * (1 - sx) + h(ix + 1, iy + 1) * sx
    return a * (1 - sy) + b * sy


class Palette:
    """The performer's colours, varied per seed."""

    def __init__(self, seed: int):
        rng = np.random.default_rng([int(seed), 0x7E47])
        self.shirt = np.array([0.93, 0.90, 0.82]) + rng.uniform(-0.03, 0.02, 3)
        self.stripe = [np.array(c) for c in ([0.10, 0.15, 0.36], [0.58, 0.10, 0.12], [0.08, 0.30, 0.26])][rng.integers(3)]
        self.logo = np.array([0.80, 0.14, 0.12]) if self.stripe[0] < 0.3 else np.array([0.10, 0.18, 0.42])
        tartans = [([0.12, 0.30, 0.20], [0.10, 0.13, 0.30], [0.75, 0.15, 0.12], [0.85, 0.75, 0.25]),
                   ([0.55, 0.12, 0.12], [0.12, 0.12, 0.14], [0.10, 0.30, 0.20], [0.90, 0.85, 0.70]),
                   ([0.25, 0.28, 0.35], [0.10, 0.10, 0.16], [0.60, 0.55, 0.20], [0.80, 0.30, 0.20])]
        self.tartan = [np.array(c) for c in tartans[rng.integers(len(tartans))]]
        tones = np.array([[0.95, 0.80, 0.68], [0.86, 0.66, 0.52], [0.66, 0.46, 0.33], [0.45, 0.30, 0.21]])
        a = rng.uniform(0, len(tones) - 1)
        i = int(a)
        self.skin = tones[i] * (1 - (a - i)) + tones[min(i + 1, len(tones) - 1)] * (a - i)
        self.hair = [np.array(c) for c in ([0.09, 0.06, 0.04], [0.28, 0.17, 0.08], [0.55, 0.40, 0.20],
                                           [0.05, 0.05, 0.05])][rng.integers(4)]
        self.iris = [np.array(c) for c in ([0.30, 0.18, 0.08], [0.25, 0.40, 0.60], [0.25, 0.40, 0.25])][rng.integers(3)]
        self.shoe = [np.array(c) for c in ([0.70, 0.12, 0.10], [0.15, 0.25, 0.55], [0.16, 0.16, 0.17],
                                           [0.30, 0.45, 0.30])][rng.integers(4)]
        self.sock = np.array([0.92, 0.92, 0.90])
        self.seed = int(seed)


class _Texels(NamedTuple):
    """Where a part's texels lie: chart coordinates, surface normals and points, metres along (s) and around
    (c) the part, the fabric grain, and the side (1 left, -1 right)."""
    u: np.ndarray
    v: np.ndarray
    n: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    s: np.ndarray
    c: np.ndarray
    noise: np.ndarray
    side: float


def paint(part: Part, u: np.ndarray, v: np.ndarray, pal: Palette, pixel: float = 0.003) -> np.ndarray:
    """Albedo (N, 3) in [0, 1] for texels at chart coordinates (u, v) of ``part``; ``pixel`` is the texel
    size on the surface (metres), for anti-aliasing."""
    P = part.surface(u, v)
    n = part.surface_normal(u, v)
    side = 1.0 if part.name.endswith("_L") else -1.0
    s = v * part.length                         # along the part, metres
    c = u * part.circumference                  # around the part, metres
    noise = _value_noise(c * 1.0, s * 1.0, pal.seed + len(part.name), 0.004)   # fabric grain
    t = _Texels(u, v, n, P[:, 0], P[:, 1], P[:, 2], s, c, noise, side)
    kind = part.name.split("_")[0]
    painter = _PAINTERS.get(kind)
    if painter is None:
        col = np.zeros((len(u), 3))
        col[:] = 0.5
    else:
        col = painter(part, kind, t, pal, pixel)
    return np.clip(col, 0.0, 1.0)


def _paint_shirt(part: Part, kind: str, t: _Texels, pal: Palette, pixel: float) -> np.ndarray:
    """The tunic (Breton stripes, the chest print, "4D" on the back, collar and hem) and the sleeves."""
    v, n, x, z, s, noise = t.v, t.n, t.x, t.z, t.s, t.noise
    col = np.zeros((len(t.u), 3))
    col[:] = pal.shirt
    if kind == "tunic":
        stripes = np.mod(z - 0.615, 0.056) < 0.021
        col[stripes] = pal.stripe
        # a plain chest panel carrying the print
        front = n[:, 1] < -0.25
        panel = front & (np.abs(x) < 0.135) & (z > 1.185) & (z < 1.335)
        col[panel] = pal.shirt
        ring = np.hypot(x, z - 1.29)
        emblem = front & (np.abs(ring - 0.027) < 0.006)
        col[emblem] = pal.logo
        col[front & (ring < 0.011)] = pal.stripe
        cov = front * text_coverage(x, z - 1.222, "DEEP4D", 0.046, pixel)
        col = _mix(col, pal.logo, cov)
        back = n[:, 1] > 0.25
        col = _mix(col, pal.logo, back * text_coverage(-x, z - 1.02, "4D", 0.13, pixel))
        collar = s < 0.03
        col[collar] = pal.stripe
        hem = z < 0.64
        col[hem] = pal.stripe * 0.9
    else:
        stripes = np.mod(s + 0.01, 0.056) < 0.021
        col[stripes] = pal.stripe
        col[v > 0.93] = pal.stripe * 0.9        # cuff
    col *= (1.0 + 0.05 * noise)[:, None]
    return col


def _paint_trousers(part: Part, kind: str, t: _Texels, pal: Palette, pixel: float) -> np.ndarray:
    """Tartan in a twill weave, a dark waistband and hem."""
    v, s, c, noise = t.v, t.s, t.c, t.noise
    base, dark, red, yellow = pal.tartan

    def sett(t):
        t = np.mod(t, 0.095)
        out = np.repeat(base[None], len(t), axis=0)
        out[(t > 0.040) & (t < 0.068)] = dark
        out[(t > 0.052) & (t < 0.056)] = base
        out[(t > 0.078) & (t < 0.083)] = red
        out[t > 0.090] = yellow
        return out
    warp, weft = sett(c + 0.02), sett(s)
    # twill: the two thread directions alternate diagonally
    tw = (np.mod((c + s) / 0.0025, 2.0) < 1.0)[:, None]
    col = np.where(tw, 0.65 * warp + 0.35 * weft, 0.35 * warp + 0.65 * weft)
    col *= (1.0 + 0.04 * noise)[:, None]
    col[v < 0.04] = dark * 0.8                  # waistband
    col[v > 0.965] = dark                       # hem
    return col


def _paint_head(part: Part, kind: str, t: _Texels, pal: Palette, pixel: float) -> np.ndarray:
    """Skin, a face (eyes, brows, nose, lips, cheeks) and hair."""
    n, x, y, z, noise = t.n, t.x, t.y, t.z, t.noise
    col = np.zeros((len(t.u), 3))
    col[:] = pal.skin
    hx, hz = x, z
    fwd = -n[:, 1]
    face = (y < -0.035) & (fwd > 0.0)
    # eyes, brows, nose, mouth, cheeks (projected on the front plane)
    for ex in (0.031, -0.031):
        d = ((hx - ex) / 0.0125) ** 2 + ((hz - 1.645) / 0.0062) ** 2
        white = face & (d < 1.0)
        col[white] = [0.95, 0.94, 0.92]
        rr = np.hypot(hx - ex, hz - 1.6445)
        col[white & (rr < 0.0058)] = pal.iris
        col[white & (rr < 0.0026)] = [0.03, 0.03, 0.03]
        lid = face & (np.abs(d - 1.0) < 0.35) & (hz > 1.645)
        col[lid] = pal.skin * 0.45
        bx = (hx - ex * 1.08) / 0.019
        brow = face & (np.abs(bx) < 1.0) & (np.abs(hz - (1.664 + 0.004 * (1 - bx ** 2))) < 0.0028)
        col[brow] = pal.hair * 0.9 + 0.05
        cheek = np.exp(-((hx - ex * 1.45) ** 2 + (hz - 1.612) ** 2) / (2 * 0.012 ** 2))
        col[face] = _mix(col[face], [0.85, 0.45, 0.42], 0.25 * cheek[face])
    for nx in (0.0085, -0.0085):
        nos = face & (np.hypot(hx - nx, hz - 1.607) < 0.0032)
        col[nos] = pal.skin * 0.55
    lips = face & (((hx / 0.022) ** 2 + ((hz - 1.586) / 0.0062) ** 2) < 1.0)
    col[lips] = _mix(pal.skin[None], [0.70, 0.30, 0.30], 0.6)[0]
    col[lips & (np.abs(hz - 1.586) < 0.0011)] = pal.skin * 0.4
    # hair above a hairline that is high at the forehead and low at the nape
    hairline = 1.575 + 0.12 * _sstep(-0.6, 0.9, fwd)
    ear = (np.abs(n[:, 0]) > 0.8) & (hz < 1.655) & (hz > 1.59)
    hair = (hz > hairline + 0.004 * np.sin(hx * 180.0)) & ~ear
    strand = _value_noise(x * 1.0, z * 0.15, pal.seed + 5, 0.0015)
    col[hair] = pal.hair * (0.85 + 0.15 * strand[hair])[:, None]
    col[ear] *= 0.92
    # under the jaw is in shadow in every capture
    col[(hz < 1.55) & (hz > 1.50)] *= 0.85
    col *= (1.0 + 0.025 * noise)[:, None]
    return col


def _paint_skin(part: Part, kind: str, t: _Texels, pal: Palette, pixel: float) -> np.ndarray:
    """Bare arms (a watch on the left), hands (nails, finger gaps) and calves (socks)."""
    u, v, n, z, s, c, side = t.u, t.v, t.n, t.z, t.s, t.c, t.side
    col = np.zeros((len(t.u), 3))
    col[:] = pal.skin
    col *= (1.0 + 0.03 * _value_noise(c, s, pal.seed + 9, 0.01))[:, None]
    if kind == "arm" and side > 0:
        band = (v > 0.88) & (v < 0.95)
        col[band] = [0.12, 0.10, 0.09]
        face_ = band & (np.abs(np.mod(u - 0.25, 1.0) - 0.5) < 0.1)
        col[face_] = [0.75, 0.76, 0.78]
    if kind == "hand":
        dist = v * part.length
        back = np.sum(n * part.surface_normal(np.full_like(u, 0.5), v), axis=1) > 0.6
        nails = back & (dist > part.length * 0.9)
        col[nails] = _mix(pal.skin[None], [1.0, 0.85, 0.85], 0.5)[0]
        # finger gaps on the back and the palm
        lane = np.mod(u * 4.0 * 2.0, 2.0)
        gaps = (dist > part.length * 0.68) & (np.abs(lane - 1.0) < 0.06)
        col[gaps] *= 0.72
    if kind == "calf":
        sock = z < 0.175
        col[sock] = pal.sock
        col[sock & ((np.abs(z - 0.155) < 0.005) | (np.abs(z - 0.138) < 0.005))] = pal.stripe
    return col


def _paint_shoe(part: Part, kind: str, t: _Texels, pal: Palette, pixel: float) -> np.ndarray:
    """Shoes: a white sole and toe cap, laces on top."""
    n, x, y, z, noise = t.n, t.x, t.y, t.z, t.noise
    col = np.zeros((len(t.u), 3))
    col[:] = pal.shoe
    col *= (1.0 + 0.05 * noise)[:, None]
    sole = z < 0.022
    col[sole] = [0.92, 0.91, 0.88]
    col[z < 0.006] = [0.35, 0.33, 0.3]
    cap = (y < -0.175) & (z < 0.05)
    col[cap] = [0.92, 0.91, 0.88]
    top = (n[:, 2] > 0.55) & (y > -0.15) & (y < -0.035)
    xm = np.mean(part.centre[:, 0])
    lace_zone = top & (np.abs(x - xm) < 0.022)
    laces = lace_zone & (np.mod(y + (x - xm) * 0.8, 0.022) < 0.005)
    col[lace_zone] *= 0.8
    col[laces] = [0.95, 0.95, 0.93]
    return col


_PAINTERS = {"tunic": _paint_shirt, "sleeve": _paint_shirt, "trousers": _paint_trousers, "head": _paint_head,
             "arm": _paint_skin, "hand": _paint_skin, "calf": _paint_skin, "shoe": _paint_shoe}


class TextureBaker:
    """Everything static about a character's textures at one size; :meth:`frame` makes each frame's."""

    def __init__(self, mesh: Mesh, size: int, seed: int):
        self.size = int(size)
        self.mesh = mesh
        S = self.size
        tri, bary = rasterize(mesh.uv, S)
        tri, grown, gbary = dilate(tri, S, mesh.uv, passes=max(2, int(np.ceil(S / 64))))
        if gbary is not None:
            bary[grown] = gbary
        self.covered = np.nonzero(tri >= 0)[0]
        t = tri[self.covered]
        self.tri_vertices = mesh.faces[t].astype(np.int32)          # (N, 3)
        self.bary = bary[self.covered].astype(np.float32)
        fuv = mesh.uv[t].astype(np.float64)
        tex_uv = np.einsum("nk,nkc->nc", self.bary.astype(np.float64), fuv)
        part_ids = mesh.face_part[t]
        pal = Palette(seed)
        self.palette = pal
        albedo = np.zeros((len(t), 3))
        fold_lines = np.zeros(len(t))
        for pi, part in enumerate(mesh.parts):
            m = np.nonzero(part_ids == pi)[0]
            if not len(m):
                continue
            x0, y0, w, h = part.chart
            # chart coordinates of the texel; the seam column wraps
            lu = np.clip((tex_uv[m, 0] - x0) / w, 0.0, 1.0)
            lv = np.clip((tex_uv[m, 1] - y0) / h, 0.0, 1.0)
            pixel = part.circumference / max(w * S, 1e-9)
            albedo[m] = paint(part, lu, lv, pal, pixel)
            if part.kind == "cloth":
                ph = fold_phase(part, lu, lv)
                theta = 2 * np.pi * lu
                valley = 0.5 - 0.5 * np.sin(ph)
                fine = np.abs(np.sin(3.0 * ph + 0.8 * np.sin(11.0 * theta))) ** 10
                fold_lines[m] = 0.75 * valley ** 1.5 + 0.45 * fine
        self.albedo = albedo.astype(np.float32)
        self.fold_lines = fold_lines.astype(np.float32)
        self.background = np.array([40, 40, 40], dtype=np.uint8)

    def albedo_image(self) -> np.ndarray:
        img = np.empty((self.size * self.size, 3), dtype=np.uint8)
        img[:] = self.background
        img[self.covered] = np.clip(self.albedo * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return img.reshape(self.size, self.size, 3)

    def frame(self, fold: np.ndarray, occlusion: np.ndarray, light: np.ndarray) -> np.ndarray:
        """This frame's texture (H, W, 3) uint8 from per-vertex fold strength, occlusion and light."""
        vals = np.stack([fold, occlusion, light], axis=1).astype(np.float32)    # (V, 3)
        g = vals[self.tri_vertices]                                             # (N, 3 corners, 3)
        t = np.einsum("nk,nkc->nc", self.bary, g)
        shade = (1.0 - 0.42 * t[:, 1]) * (0.80 + 0.20 * t[:, 2]) * (1.0 - 0.5 * t[:, 0] * self.fold_lines)
        img = np.empty((self.size * self.size, 3), dtype=np.uint8)
        img[:] = self.background
        img[self.covered] = np.clip(self.albedo * (shade[:, None] * 255.0) + 0.5, 0, 255).astype(np.uint8)
        return img.reshape(self.size, self.size, 3)
