"""The motion graph and the frame dissimilarity matrix drawn as RGB images (numpy only).

Blender has neither matplotlib nor Pillow, so everything is rasterised here: a perceptual colour ramp built
from a few control points, sequence colours spread around the hue circle, curves sampled as points and
stamped with numpy indexing, and a tiny 5x7 bitmap font for the names.  Pixel arrays are ``(H, W, 3)``
uint8, row 0 at the top (what :func:`deep4d_addon.io.imageio.write_png` takes).

* :func:`similarity_image`: the (N, N) dissimilarity matrix, dark = similar, white lines at sequence
  boundaries and a strip of sequence colours along the top and left edges.
* :func:`graph_image`: one row of frame nodes per sequence and every transition as an arc above the rows.
* :func:`write_images`: both as ``<prefix>_graph.png`` and ``<prefix>_similarity.png``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.errors import Deep4DError
from ..io.imageio import write_png

STRIP = 6                       # width of the sequence-colour strips of the similarity image
BACKGROUND = (250, 250, 250)
TEXT = (40, 40, 40)
ROW_HEIGHT = 72                 # graph image: one sequence row, the arc space above its strip included
ARC_SPACE = 52                  # height above a strip that its arcs may use
NODE_HEIGHT = 10
MARGIN = 10
MAX_LABEL = 16                  # characters of a name drawn

# a magma-like ramp, black -> purple -> red -> orange -> pale yellow (position, r, g, b)
_RAMP = np.array([
    (0.00, 0, 0, 4), (0.20, 50, 16, 104), (0.40, 130, 37, 129), (0.60, 205, 64, 113),
    (0.80, 250, 138, 98), (1.00, 252, 246, 186)], dtype=np.float64)

# 5x7 glyphs: seven rows of five bits (bit 4 = left column), as 14 hex digits
_GLYPH_HEX = {
    "A": "0e11111f111111", "B": "1e11111e11111e", "C": "0e11101010110e",
    "D": "1c12111111121c", "E": "1f10101e10101f", "F": "1f10101e101010",
    "G": "0e11101711110f", "H": "1111111f111111", "I": "0e04040404040e",
    "J": "0702020202120c", "K": "11121418141211", "L": "1010101010101f", "M": "111b1515111111",
    "N": "11111915131111", "O": "0e11111111110e", "P": "1e11111e101010", "Q": "0e11111115120d",
    "R": "1e11111e141211", "S": "0f10100e01011e", "T": "1f040404040404", "U": "1111111111110e",
    "V": "11111111110a04", "W": "1111111515150a", "X": "11110a040a1111",
    "Y": "11110a04040404", "Z": "1f01020408101f", "0": "0e11131519110e",
    "1": "040c040404040e", "2": "0e11010204081f", "3": "1f02040201110e", "4": "02060a121f0202",
    "5": "1f101e0101110e", "6": "0608101e11110e", "7": "1f010204080808", "8": "0e11110e11110e",
    "9": "0e11110f01020c", "_": "0000000000001f", "-": "0000001f000000", ".": "00000000000c0c",
    " ": "00000000000000", "?": "0e110102040004",
}
_GLYPH_ORDER = "".join(_GLYPH_HEX)
_GLYPHS = np.array([[[(int(h[2 * r:2 * r + 2], 16) >> (4 - c)) & 1 for c in range(5)] for r in range(7)]
                    for h in _GLYPH_HEX.values()], dtype=bool)          # (n, 7, 5)


# -- colours -------------------------------------------------------------------------------------------------

def colour_ramp(values) -> np.ndarray:
    """Values in [0, 1] (clipped) -> uint8 RGB of the ramp, shape ``values.shape + (3,)``; 0 is darkest."""
    v = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)
    out = np.stack([np.interp(v, _RAMP[:, 0], _RAMP[:, k]) for k in (1, 2, 3)], axis=-1)
    return np.rint(out).astype(np.uint8)


def sequence_colours(n: int) -> np.ndarray:
    """``n`` distinct saturated colours, (n, 3) uint8: hues a golden angle apart, so neighbours differ."""
    h = (np.arange(n) * 0.618033988749895 + 0.58) % 1.0
    s, v = 0.70, 0.85
    k = (np.array([5.0, 3.0, 1.0])[None, :] + h[:, None] * 6.0) % 6.0
    rgb = v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return np.rint(rgb * 255).astype(np.uint8)


def _tint(colour, amount: float = 0.6) -> np.ndarray:
    """``colour`` mixed with white (``amount`` of white): the frames outside a sequence's core."""
    c = np.asarray(colour, dtype=np.float64)
    return np.rint(c * (1.0 - amount) + 255.0 * amount).astype(np.uint8)


# -- text ----------------------------------------------------------------------------------------------------

def text_mask(text: str) -> np.ndarray:
    """The 7-row bool mask of ``text`` in the 5x7 font, 6 px a character (lower case drawn as upper case,
    characters it lacks as '?')."""
    idx = [_GLYPH_ORDER.find(ch) if ch in _GLYPH_HEX else _GLYPH_ORDER.find("?") for ch in str(text).upper()]
    if not idx:
        return np.zeros((7, 0), dtype=bool)
    cells = np.zeros((len(idx), 7, 6), dtype=bool)
    cells[:, :, :5] = _GLYPHS[idx]
    return cells.transpose(1, 0, 2).reshape(7, -1)[:, :-1]


def _draw_text(img: np.ndarray, x: int, y: int, text: str, colour=TEXT) -> int:
    """Draw ``text`` with its top-left corner at (x, y), clipped to the image; returns its width."""
    mask = text_mask(text)
    h, w = mask.shape
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, img.shape[1]), min(y + h, img.shape[0])
    if x1 > x0 and y1 > y0:
        region = img[y0:y1, x0:x1]
        region[mask[y0 - y:y1 - y, x0 - x:x1 - x]] = colour
    return w


# -- the similarity matrix -----------------------------------------------------------------------------------

def _sequence_frames(sequences) -> list[tuple[str, int]]:
    """``sequences`` as (name, frames) pairs; dicts with "name"/"frames" (the graph's form) are accepted."""
    out = []
    for i, item in enumerate(sequences):
        name, frames = (item["name"], item["frames"]) if hasattr(item, "keys") else item
        if isinstance(frames, bool) or not isinstance(frames, (int, np.integer, float)) or int(frames) != frames \
                or frames < 1:
            raise Deep4DError(f"similarity image: sequence {i} ({name}) has {frames!r} frames; "
                              "a frame count must be a positive whole number")
        out.append((str(name), int(frames)))
    if not out:
        raise Deep4DError("similarity image: no sequences given")
    return out


def _check_similarity(S, sequences) -> tuple[np.ndarray, list[tuple[str, int]]]:
    """S as a float array after the checks that make it drawable, with the (name, frames) list."""
    S = np.asarray(S)
    if S.ndim != 2 or S.shape[0] != S.shape[1]:
        raise Deep4DError(f"similarity image: the dissimilarity matrix must be square (N, N), got shape {S.shape}")
    if not np.issubdtype(S.dtype, np.number) or np.issubdtype(S.dtype, np.complexfloating):
        raise Deep4DError(f"similarity image: the dissimilarity matrix must hold real numbers, got {S.dtype}")
    seqs = _sequence_frames(sequences)
    total = sum(f for _, f in seqs)
    if total != S.shape[0]:
        raise Deep4DError(f"similarity image: the sequences have {total} frames in all but the dissimilarity "
                          f"matrix is {S.shape[0]} x {S.shape[1]}")
    bad = ~np.isfinite(S)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise Deep4DError(f"similarity image: the dissimilarity matrix is not finite ({int(bad.sum())} entries, "
                          f"first at [{i}, {j}] = {S[i, j]})")
    return S, seqs


def _block_means(S: np.ndarray, m: int) -> np.ndarray:
    """S (N, N) reduced to (m, m) by the mean of each block; blocks differ by at most one frame a side."""
    n = S.shape[0]
    if m >= n:
        return S.astype(np.float64)
    edges = (np.arange(m) * n) // m
    counts = np.diff(np.append(edges, n)).astype(np.float64)
    rows = np.add.reduceat(S, edges, axis=0, dtype=np.float64)
    return np.add.reduceat(rows, edges, axis=1) / (counts[:, None] * counts[None, :])


def similarity_image(S, sequences, *, size: int | None = None) -> np.ndarray:
    """Draw the (N, N) dissimilarity matrix ``S`` (values in [0, 1], clipped) as an RGB image.

    ``sequences``: (name, frames) pairs in the order their frames are concatenated in S.  Dark = similar.
    The whole image is at most ``size`` (default 1024) pixels a side: one pixel per frame pair while
    N + 6 <= size, else block means.  White 1-px lines mark where a sequence starts; a 6-px strip of the
    sequence colours runs along the top and left edges.  Raises Deep4DError naming what is wrong with S.
    """
    S, seqs = _check_similarity(S, sequences)
    size = 1024 if size is None else int(size)
    if size < STRIP + 8:
        raise Deep4DError(f"similarity image: size must be at least {STRIP + 8} pixels, got {size}")
    n = S.shape[0]
    m = min(n, size - STRIP)
    img = np.empty((m + STRIP, m + STRIP, 3), dtype=np.uint8)
    img[STRIP:, STRIP:] = colour_ramp(_block_means(S, m))
    starts = np.cumsum([0] + [f for _, f in seqs])
    pixel_start = (np.arange(m) * n) // m                   # first frame of each pixel's block
    seq_of_pixel = np.searchsorted(starts, pixel_start, side="right") - 1
    colours = sequence_colours(len(seqs))[seq_of_pixel]
    img[:STRIP, STRIP:] = colours[None, :, :]
    img[STRIP:, :STRIP] = colours[:, None, :]
    img[:STRIP, :STRIP] = TEXT
    for line in boundary_pixels(seqs, m)[1:]:
        img[STRIP:, STRIP + line] = 255
        img[STRIP + line, STRIP:] = 255
    return img


def boundary_pixels(sequences, m: int) -> np.ndarray:
    """The matrix pixel (0-based, strips not counted) where each sequence starts when N frames are drawn
    in ``m`` pixels: the pixel whose block holds the sequence's first frame."""
    seqs = _sequence_frames(sequences)
    n = sum(f for _, f in seqs)
    starts = np.cumsum([0] + [f for _, f in seqs])[:-1]
    if m >= n:
        return starts
    return np.searchsorted((np.arange(m) * n) // m, starts, side="right") - 1


# -- the graph -----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Transitions:
    """The transitions of a graph dict as arrays (k of each)."""
    source_sequence: np.ndarray
    source_frame: np.ndarray
    target_sequence: np.ndarray
    target_frame: np.ndarray
    cost: np.ndarray


def _int(value, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer, float)) or int(value) != value:
        raise Deep4DError(f"graph image: {what} must be a whole number, got {value!r}")
    return int(value)


def _check_sequences(graph) -> list[dict]:
    """The graph's sequences as plain dicts (name, frames, core_start, core_end, loop), checked."""
    try:
        items = list(graph["sequences"])
    except (KeyError, TypeError):
        raise Deep4DError("graph image: the graph has no \"sequences\" list") from None
    if not items:
        raise Deep4DError("graph image: the graph has no sequences")
    out = []
    for i, item in enumerate(items):
        try:
            seq = {"name": str(item["name"]), **{k: _int(item[k], f"sequence {i} {k!r}")
                                                 for k in ("frames", "core_start", "core_end", "loop")}}
        except (KeyError, TypeError) as e:
            raise Deep4DError(f"graph image: sequence {i} lacks the field {e}") from None
        if seq["frames"] < 1:
            raise Deep4DError(f"graph image: sequence {i} ({seq['name']}) has {seq['frames']} frames")
        out.append(seq)
    return out


def _check_transitions(graph, seqs: list[dict]) -> Transitions:
    """The graph's transitions as arrays; every index must name a frame of a sequence, every cost be finite."""
    table = graph.get("transitions") or {}
    names = ("source_sequence", "source_frame", "target_sequence", "target_frame", "cost")
    try:
        cols = [np.asarray(list(table.get(k, [])), dtype=np.float64).reshape(-1) for k in names]
    except (TypeError, ValueError) as e:
        raise Deep4DError(f"graph image: the transitions are not lists of numbers ({e})") from None
    if len({c.size for c in cols}) != 1:
        sizes = ", ".join(f"{k} {c.size}" for k, c in zip(names, cols))
        raise Deep4DError(f"graph image: the transition lists differ in length ({sizes})")
    if not all(np.isfinite(c).all() for c in cols):
        bad = [k for k, c in zip(names, cols) if not np.isfinite(c).all()]
        raise Deep4DError(f"graph image: transition {', '.join(bad)} not finite")
    frames = np.array([s["frames"] for s in seqs])
    for side in ("source", "target"):
        seq, frame = cols[names.index(f"{side}_sequence")], cols[names.index(f"{side}_frame")]
        bad = (seq < 0) | (seq >= len(seqs)) | (seq != np.rint(seq))
        if not bad.any():
            lengths = frames[seq.astype(np.int64)]
            bad = (frame < 0) | (frame >= lengths) | (frame != np.rint(frame))
        if bad.any():
            e = int(np.flatnonzero(bad)[0])
            raise Deep4DError(f"graph image: transition {e} has {side} (sequence {seq[e]:g}, frame {frame[e]:g}), "
                              "not a frame of the graph's sequences")
    k = cols[0].size
    for i, s in enumerate(seqs):
        if not -1 <= s["loop"] < k:
            raise Deep4DError(f"graph image: sequence {i} ({s['name']}) loop {s['loop']} is not a transition "
                              f"index (0..{k - 1}) or -1")
    ints = [c.astype(np.int64) for c in cols[:4]]
    return Transitions(*ints, cost=cols[4])


@dataclass(frozen=True)
class GraphLayout:
    """Where :func:`graph_image` puts things: frame ``f`` of any sequence is centred at ``x(f)``; sequence
    ``i``'s strip of nodes spans rows ``strip_top(i) .. strip_top(i) + NODE_HEIGHT - 1``."""
    width: int
    height: int
    x0: int                 # left edge of frame 0
    step: float             # pixels a frame
    top: int                # y of the first row's arc space (below the legend)

    def x(self, frame):
        return self.x0 + (np.asarray(frame, dtype=np.float64) + 0.5) * self.step

    def strip_top(self, seq):
        return self.top + ARC_SPACE + np.asarray(seq) * ROW_HEIGHT


def _legend_items(seqs: list[dict], width: int, with_cost: bool) -> tuple[list, int]:
    """The legend flowed into lines: (x, y, sequence index or -1 for the cost bar) and its height."""
    items, x, y = [], MARGIN, MARGIN
    widths = [14 + text_mask(s["name"][:MAX_LABEL]).shape[1] for s in seqs]
    if with_cost:
        widths.append(text_mask("cheap").shape[1] + 68 + text_mask("costly").shape[1])
    for i, w in enumerate(widths):
        if x > MARGIN and x + w > width - MARGIN:
            x, y = MARGIN, y + 16
        items.append((x, y, i if i < len(seqs) else -1))
        x += w + 16
    return items, y + 16 + 4


def graph_layout(graph: dict, *, width: int = 1600, with_cost: bool = True) -> GraphLayout:
    """The layout :func:`graph_image` draws ``graph`` with (for callers and tests that need positions)."""
    seqs = _check_sequences(graph)
    return _layout(seqs, int(width), with_cost)


def _layout(seqs: list[dict], width: int, with_cost: bool) -> GraphLayout:
    label = 6 * min(max(len(s["name"]) for s in seqs), MAX_LABEL) + 8
    x0 = MARGIN + label
    if width < x0 + 64 + MARGIN:
        raise Deep4DError(f"graph image: width {width} is too small (at least {x0 + 64 + MARGIN} pixels for "
                          "these names)")
    _, legend = _legend_items(seqs, width, with_cost)
    step = (width - MARGIN - x0) / max(s["frames"] for s in seqs)
    return GraphLayout(width, legend + len(seqs) * ROW_HEIGHT + MARGIN, x0, step, legend)


# -- rasterising ---------------------------------------------------------------------------------------------

def _offsets(radius: float, square: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Pixel offsets of a stamp: a ``square`` x ``square`` block when given, else a disk of ``radius``."""
    if square:
        r = np.arange(-((square - 1) // 2), square // 2 + 1)
        dy, dx = np.meshgrid(r, r, indexing="ij")
    else:
        r = np.arange(-int(radius), int(radius) + 1)
        dy, dx = np.meshgrid(r, r, indexing="ij")
        keep = dx * dx + dy * dy <= radius * radius + 0.5
        dy, dx = dy[keep], dx[keep]
    return dy.ravel(), dx.ravel()


def _stamp(img: np.ndarray, x, y, colours, offsets) -> None:
    """Paint the stamp ``offsets`` at each point (x, y) with its colour (one per point); later points win.
    A point on the same pixel as the one before it is stamped once (curves are sampled finer than a pixel)."""
    dy, dx = offsets
    xi = np.rint(np.asarray(x, dtype=np.float64)).astype(np.int64)
    yi = np.rint(np.asarray(y, dtype=np.float64)).astype(np.int64)
    colours = np.asarray(colours, dtype=np.uint8).reshape(-1, 3)
    keep = np.r_[True, (xi[1:] != xi[:-1]) | (yi[1:] != yi[:-1]) | (colours[1:] != colours[:-1]).any(axis=1)]
    xi, yi, colours = xi[keep], yi[keep], colours[keep]
    h, w = img.shape[:2]
    xs, ys = xi[:, None] + dx[None, :], yi[:, None] + dy[None, :]
    inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
    flat = img.reshape(-1, 3)
    flat[(ys * w + xs)[inside]] = np.broadcast_to(colours[:, None, :], xs.shape + (3,))[inside]


def _bezier_points(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points along quadratic Bezier curves (k, 2 each), about one a pixel, and the curve of each point.
    The polygon's length bounds the curve's, so consecutive points are under a pixel apart."""
    length = np.hypot(*(p1 - p0).T) + np.hypot(*(p2 - p1).T)
    counts = np.ceil(length).astype(np.int64) + 2
    curve = np.repeat(np.arange(len(counts)), counts)
    first = np.cumsum(counts) - counts
    t = ((np.arange(curve.size) - first[curve]) / (counts[curve] - 1))[:, None]
    pts = (1 - t) ** 2 * p0[curve] + 2 * t * (1 - t) * p1[curve] + t ** 2 * p2[curve]
    return pts, curve


def _arc_controls(lay: GraphLayout, tr: Transitions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start, control and end points of each transition's arc: from the top of the source node to the top
    of the target node, its highest point ``h`` pixels above the higher of the two strips (within a
    sequence, ``h`` grows with the distance it jumps), so no arc reaches the row above."""
    xs, xt = lay.x(tr.source_frame), lay.x(tr.target_frame)
    ys = lay.strip_top(tr.source_sequence).astype(np.float64) - 1
    yt = lay.strip_top(tr.target_sequence).astype(np.float64) - 1
    same = tr.source_sequence == tr.target_sequence
    h = np.where(same, np.clip(np.abs(xt - xs) * 0.5, 10.0, ARC_SPACE - 6.0), ARC_SPACE - 8.0)
    # the control point that makes the curve's highest point m = min(ys, yt) - h: a quadratic's extremum
    # is m + ((ys - m)(yt - m) - (yc - m)^2) / (ys + yt - 2 yc), zero when yc = m - sqrt((ys - m)(yt - m))
    m = np.minimum(ys, yt) - h
    yc = m - np.sqrt((ys - m) * (yt - m))
    p0 = np.stack([xs, ys], axis=1)
    p1 = np.stack([(xs + xt) / 2, yc], axis=1)
    p2 = np.stack([xt, yt], axis=1)
    return p0, p1, p2


def _arc_colours(tr: Transitions, seq_colours: np.ndarray, by: str) -> np.ndarray:
    """(k, 3) arc colours: by cost (the cheapest light, the costliest dark) or by target sequence colour."""
    if by == "target":
        return seq_colours[tr.target_sequence]
    if by != "cost":
        raise Deep4DError(f"graph image: arcs are coloured by 'cost' or 'target', not {by!r}")
    c = tr.cost
    span = float(c.max() - c.min()) if c.size else 0.0
    rel = (c - c.min()) / span if span > 0 else np.full(c.shape, 0.5)
    return colour_ramp(0.85 - 0.7 * rel)


def _draw_arcs(img: np.ndarray, lay: GraphLayout, tr: Transitions, colours: np.ndarray, loops: set) -> None:
    """Every transition as a 2-px arc (loop edges 4 px, drawn last), the costliest first so cheap ones show."""
    k = tr.cost.size
    if not k:
        return
    is_loop = np.isin(np.arange(k), sorted(loops))
    order = np.lexsort((-tr.cost, is_loop))            # plain arcs by falling cost, then the loops
    p0, p1, p2 = _arc_controls(lay, tr)
    for want, thickness in ((False, 2), (True, 4)):
        sel = order[is_loop[order] == want]
        if sel.size:
            pts, curve = _bezier_points(p0[sel], p1[sel], p2[sel])
            _stamp(img, pts[:, 0], pts[:, 1], colours[sel][curve], _offsets(0, square=thickness))


def _draw_ends(img: np.ndarray, lay: GraphLayout, tr: Transitions, colours: np.ndarray) -> None:
    """A dot with a dark rim where each arc lands, so the direction of a transition can be read."""
    if not tr.cost.size:
        return
    x = lay.x(tr.target_frame)
    y = lay.strip_top(tr.target_sequence) - 1
    _stamp(img, x, y, np.broadcast_to(np.array(TEXT, np.uint8), (x.size, 3)), _offsets(3.2))
    _stamp(img, x, y, colours, _offsets(2.2))


def _draw_strips(img: np.ndarray, lay: GraphLayout, seqs: list[dict], seq_colours: np.ndarray) -> None:
    """Each sequence's row of frame nodes, its core frames solid and the rest a light tint, and its name.
    When a frame is 4 px or wider, a 1-px gap separates neighbouring nodes."""
    for i, s in enumerate(seqs):
        cols = np.arange(lay.x0, int(math.ceil(lay.x0 + s["frames"] * lay.step)))
        cols = cols[cols < lay.width]
        frame = np.minimum(((cols + 0.5 - lay.x0) / lay.step).astype(np.int64), s["frames"] - 1)
        core = (frame >= s["core_start"]) & (frame <= s["core_end"])
        colour = np.where(core[:, None], seq_colours[i], _tint(seq_colours[i]))
        if lay.step >= 4:
            gap = np.r_[False, frame[1:] != frame[:-1]]
            cols, colour = cols[~gap], colour[~gap]
        top = int(lay.strip_top(i))
        img[top:top + NODE_HEIGHT, cols] = colour[None, :, :]
        _draw_text(img, MARGIN, top + (NODE_HEIGHT - 7) // 2, s["name"][:MAX_LABEL])


def _draw_legend(img: np.ndarray, seqs: list[dict], seq_colours: np.ndarray, with_cost: bool) -> None:
    """Colour swatches with the sequence names; when arcs are coloured by cost, the cheap-costly ramp."""
    items, _ = _legend_items(seqs, img.shape[1], with_cost)
    for x, y, i in items:
        if i >= 0:
            img[y:y + 10, x:x + 10] = seq_colours[i]
            _draw_text(img, x + 14, y + 2, seqs[i]["name"][:MAX_LABEL])
            continue
        x += _draw_text(img, x, y + 2, "cheap") + 4
        bar = colour_ramp(0.85 - 0.7 * np.linspace(0.0, 1.0, 60))
        img[y:y + 10, x:x + 60] = bar[None, :, :]
        _draw_text(img, x + 64, y + 2, "costly")


def graph_image(graph: dict, *, width: int = 1600, colour_by: str = "cost") -> np.ndarray:
    """Draw a motion graph (its dict form, see :mod:`deep4d_addon.motiongraph`) as an RGB image.

    One row per sequence: a strip of frame nodes (x = frame index, the same scale for every sequence; core
    frames solid, the frames outside the core a lighter tint).  Every transition is a 2-px quadratic Bezier
    arc from its source node to its target node, bulging upward (between rows, or above the strip for a
    jump within a sequence), ending in a dot; loop edges are 4 px.  ``colour_by`` "cost" (cheap = light,
    costly = dark) or "target" (the target sequence's colour).  A legend of sequence colours sits on top.
    """
    seqs = _check_sequences(graph)
    tr = _check_transitions(graph, seqs)
    with_cost = colour_by == "cost"
    lay = _layout(seqs, int(width), with_cost)
    seq_colours = sequence_colours(len(seqs))
    colours = _arc_colours(tr, seq_colours, colour_by)
    img = np.empty((lay.height, lay.width, 3), dtype=np.uint8)
    img[:] = BACKGROUND
    _draw_legend(img, seqs, seq_colours, with_cost)
    _draw_arcs(img, lay, tr, colours, {s["loop"] for s in seqs if s["loop"] >= 0})
    _draw_strips(img, lay, seqs, seq_colours)
    _draw_ends(img, lay, tr, colours)
    return img


def write_images(prefix, graph: dict, S=None) -> list[str]:
    """Write ``<prefix>_graph.png`` and, when ``S`` (the dissimilarity matrix of the graph's sequences) is
    given, ``<prefix>_similarity.png``; returns the paths written.  Each file is written atomically."""
    prefix = str(prefix)
    paths = [prefix + "_graph.png"]
    images = [graph_image(graph)]
    if S is not None:
        images.append(similarity_image(S, _check_sequences(graph)))
        paths.append(prefix + "_similarity.png")
    for path, img in zip(paths, images):
        write_png(path, img)
    return paths
