"""The motion graph and the frame dissimilarity matrix drawn as PNG pictures with matplotlib.

matplotlib is in the training Python (requirements-dev.txt), not in Blender's: it is imported inside the
functions that draw, never at module level, so the engine imports without it, and a picture asked for
without it is refused in one line (:func:`require_matplotlib`).  Figures are built on
``matplotlib.figure.Figure`` with the Agg canvas (no pyplot, no global state) and written atomically.

* :func:`similarity_figure` ``(S, sequences, path)``: the (N, N) dissimilarity matrix, dark = alike, white
  lines where a sequence starts, the sequence names along both axes, a colour bar.
* :func:`graph_figure` ``(graph, path)``: one row per sequence, its frames as a strip (core frames solid, the
  blend-only frames outside the core light), every transition as an arc from its source frame to its target
  frame coloured by cost (colour bar), loops thicker, a dot where a transition lands, a legend.
* :func:`write_images` ``(prefix, graph, S=None)``: both as ``<prefix>_graph.png`` and
  ``<prefix>_similarity.png`` (what ``graph --image`` writes), every input checked before anything is written.

:func:`similarity_plot` and :func:`graph_plot` return the figure unsaved (for tests, or a caller that lays
figures out itself).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.errors import Deep4DError
from ..core.fileio import atomic_open

MAX_CELLS = 1024            # the similarity matrix is shown as at most this many block means a side
DPI = 110
STRIP_HEIGHT = 0.16         # graph: a sequence's strip, in rows (rows are 1 apart)
MAX_NAME = 32               # characters of a sequence name shown
ARC_POINTS = 48             # points along each transition's arc


# -- matplotlib, lazily ----------------------------------------------------------------------------------------

def require_matplotlib(what: str = "a motion-graph picture", instead: str = "") -> None:
    """Raise a one-line Deep4DError when matplotlib cannot be imported in this Python: ``what`` needs it,
    ``instead`` (optional) says what works without it."""
    try:
        import matplotlib  # noqa: F401  (only whether it imports)
    except ImportError as e:
        why = "" if getattr(e, "name", None) == "matplotlib" or "matplotlib" in str(e) else f" ({e})"
        raise Deep4DError(f"{what} needs matplotlib in this Python (pip install matplotlib){why}"
                          + (f"; {instead}" if instead else "")) from None


def _new_figure(width_in: float, height_in: float):
    """A Figure on the Agg canvas with constrained layout (no pyplot)."""
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path) -> str:
    """``fig`` as a PNG at ``path``, atomically (a temporary file in the same folder, then a rename)."""
    path = str(path)
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=DPI)
    return path


def _short(name: str) -> str:
    return name if len(name) <= MAX_NAME else name[:MAX_NAME - 1] + "\u2026"


# -- input checks (numpy only) ---------------------------------------------------------------------------------

def _whole(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, np.integer, float)) and int(value) == value


def _sequence_frames(sequences) -> list[tuple[str, int]]:
    """``sequences`` as (name, frames) pairs; dicts with "name"/"frames" (the graph's form) are accepted."""
    out = []
    for i, item in enumerate(sequences):
        name, frames = (item["name"], item["frames"]) if hasattr(item, "keys") else item
        if not _whole(frames) or frames < 1:
            raise Deep4DError(f"similarity picture: sequence {i} ({name}) has {frames!r} frames; "
                              "a frame count must be a positive whole number")
        out.append((str(name), int(frames)))
    if not out:
        raise Deep4DError("similarity picture: no sequences given")
    return out


def sequence_starts(sequences) -> np.ndarray:
    """The first frame of each sequence in the concatenated frame order (of S), (n,) int; ``sequences`` as
    for :func:`similarity_figure`."""
    return np.cumsum([0] + [f for _, f in _sequence_frames(sequences)])[:-1]


def _check_similarity(S, sequences) -> tuple[np.ndarray, list[tuple[str, int]]]:
    """S as a float array after the checks that make it drawable, with the (name, frames) list."""
    S = np.asarray(S)
    if S.ndim != 2 or S.shape[0] != S.shape[1]:
        raise Deep4DError(f"similarity picture: the dissimilarity matrix must be square (N, N), got shape "
                          f"{S.shape}")
    if not np.issubdtype(S.dtype, np.number) or np.issubdtype(S.dtype, np.complexfloating):
        raise Deep4DError(f"similarity picture: the dissimilarity matrix must hold real numbers, got {S.dtype}")
    seqs = _sequence_frames(sequences)
    total = sum(f for _, f in seqs)
    if total != S.shape[0]:
        raise Deep4DError(f"similarity picture: the sequences have {total} frames in all but the dissimilarity "
                          f"matrix is {S.shape[0]} x {S.shape[1]}")
    bad = ~np.isfinite(S)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise Deep4DError(f"similarity picture: the dissimilarity matrix is not finite ({int(bad.sum())} "
                          f"entries, first at [{i}, {j}] = {S[i, j]})")
    return S, seqs


def block_means(S: np.ndarray, m: int) -> np.ndarray:
    """S (N, N) reduced to (m, m) by the mean of each block (blocks differ by at most one frame a side);
    S itself as float64 when ``m >= N``."""
    n = S.shape[0]
    if m >= n:
        return S.astype(np.float64)
    edges = (np.arange(m) * n) // m
    counts = np.diff(np.append(edges, n)).astype(np.float64)
    rows = np.add.reduceat(S, edges, axis=0, dtype=np.float64)
    return np.add.reduceat(rows, edges, axis=1) / (counts[:, None] * counts[None, :])


@dataclass(frozen=True)
class Transitions:
    """The transitions of a graph dict as arrays (k of each)."""
    source_sequence: np.ndarray
    source_frame: np.ndarray
    target_sequence: np.ndarray
    target_frame: np.ndarray
    cost: np.ndarray


def _int(value, what: str) -> int:
    if not _whole(value):
        raise Deep4DError(f"graph picture: {what} must be a whole number, got {value!r}")
    return int(value)


def _check_sequences(graph) -> list[dict]:
    """The graph's sequences as plain dicts (name, frames, core_start, core_end, loop), checked."""
    try:
        items = list(graph["sequences"])
    except (KeyError, TypeError):
        raise Deep4DError("graph picture: the graph has no \"sequences\" list") from None
    if not items:
        raise Deep4DError("graph picture: the graph has no sequences")
    out = []
    for i, item in enumerate(items):
        try:
            seq = {"name": str(item["name"]), **{k: _int(item[k], f"sequence {i} {k!r}")
                                                 for k in ("frames", "core_start", "core_end", "loop")}}
        except (KeyError, TypeError) as e:
            raise Deep4DError(f"graph picture: sequence {i} lacks the field {e}") from None
        if seq["frames"] < 1:
            raise Deep4DError(f"graph picture: sequence {i} ({seq['name']}) has {seq['frames']} frames")
        out.append(seq)
    return out


def _check_transitions(graph, seqs: list[dict]) -> Transitions:
    """The graph's transitions as arrays; every index must name a frame of a sequence, every cost be finite."""
    table = graph.get("transitions") or {}
    names = ("source_sequence", "source_frame", "target_sequence", "target_frame", "cost")
    try:
        cols = [np.asarray(list(table.get(k, [])), dtype=np.float64).reshape(-1) for k in names]
    except (TypeError, ValueError) as e:
        raise Deep4DError(f"graph picture: the transitions are not lists of numbers ({e})") from None
    if len({c.size for c in cols}) != 1:
        sizes = ", ".join(f"{k} {c.size}" for k, c in zip(names, cols))
        raise Deep4DError(f"graph picture: the transition lists differ in length ({sizes})")
    if not all(np.isfinite(c).all() for c in cols):
        bad = [k for k, c in zip(names, cols) if not np.isfinite(c).all()]
        raise Deep4DError(f"graph picture: transition {', '.join(bad)} not finite")
    frames = np.array([s["frames"] for s in seqs])
    for side in ("source", "target"):
        seq, frame = cols[names.index(f"{side}_sequence")], cols[names.index(f"{side}_frame")]
        bad = (seq < 0) | (seq >= len(seqs)) | (seq != np.rint(seq))
        if not bad.any():
            lengths = frames[seq.astype(np.int64)]
            bad = (frame < 0) | (frame >= lengths) | (frame != np.rint(frame))
        if bad.any():
            e = int(np.flatnonzero(bad)[0])
            raise Deep4DError(f"graph picture: transition {e} has {side} (sequence {seq[e]:g}, frame "
                              f"{frame[e]:g}), not a frame of the graph's sequences")
    k = cols[0].size
    for i, s in enumerate(seqs):
        if not -1 <= s["loop"] < k:
            raise Deep4DError(f"graph picture: sequence {i} ({s['name']}) loop {s['loop']} is not a transition "
                              f"index (0..{k - 1}) or -1")
    ints = [c.astype(np.int64) for c in cols[:4]]
    return Transitions(*ints, cost=cols[4])


# -- the similarity matrix -------------------------------------------------------------------------------------

def similarity_plot(S, sequences):
    """The figure of :func:`similarity_figure`, unsaved: one axes in frame coordinates (x = column j,
    y = row i, row 0 at the top), ``fig.axes[0]``."""
    S, seqs = _check_similarity(S, sequences)
    n = S.shape[0]
    shown = block_means(S, min(n, MAX_CELLS))
    fig = _new_figure(9.0, 8.0)
    ax = fig.add_subplot()
    top = max(1.0, float(S.max()))
    im = ax.imshow(shown, cmap="magma", vmin=min(0.0, float(S.min())), vmax=top, extent=(0, n, n, 0),
                   interpolation="nearest" if shown.shape[0] == n else "antialiased")
    starts = np.cumsum([0] + [f for _, f in seqs])
    for s in starts[1:-1]:
        ax.axhline(s, color="white", linewidth=0.9)
        ax.axvline(s, color="white", linewidth=0.9)
    mids = (starts[:-1] + starts[1:]) / 2
    labels = [_short(name) for name, _ in seqs]
    size = 9 if len(seqs) <= 12 else max(5, int(9 * 12 / len(seqs)))
    ax.set_xticks(mids, labels, rotation=90 if len(seqs) > 4 or max(map(len, labels)) > 10 else 0, fontsize=size)
    ax.set_yticks(mids, labels, fontsize=size)
    ax.tick_params(length=0)
    ax.set_xlabel(f"frame j (the {len(seqs)} sequences' frames in order, white lines where one starts)")
    ax.set_ylabel("frame i")
    ax.set_title(f"Frame dissimilarity D(i, j) of {n} frames: dark = alike")
    fig.colorbar(im, ax=ax, shrink=0.85, label="dissimilarity (0 = the same frame, 1 = the most different pair)")
    return fig


def similarity_figure(S, sequences, path) -> str:
    """Write the (N, N) dissimilarity matrix ``S`` as a PNG at ``path`` (atomically); returns the path.

    ``sequences``: (name, frames) pairs (or the graph's sequence dicts) in the order their frames are
    concatenated in S.  Raises a one-line Deep4DError naming what is wrong with S before writing anything, or
    when matplotlib is missing.  Matrices over :data:`MAX_CELLS` frames are shown as block means."""
    return _save(similarity_plot(S, sequences), path)


# -- the graph -------------------------------------------------------------------------------------------------

def _sequence_colours(n: int) -> np.ndarray:
    """(n, 4) RGBA: matplotlib's qualitative tab10, beyond 10 hues a golden angle apart (neighbours differ)."""
    from matplotlib import colormaps
    from matplotlib.colors import hsv_to_rgb
    if n <= 10:
        return np.array([colormaps["tab10"](i) for i in range(n)])
    h = (np.arange(n) * 0.618033988749895) % 1.0
    rgb = hsv_to_rgb(np.stack([h, np.full(n, 0.65), np.full(n, 0.8)], axis=1))
    return np.concatenate([rgb, np.ones((n, 1))], axis=1)


def row_y(seq, n: int):
    """The y of sequence ``seq``'s strip centre in the graph plot: sequence 0 on top, rows 1 apart."""
    return (n - 1) - np.asarray(seq, dtype=np.float64)


def arc_points(tr: Transitions, n: int, max_frames: int) -> np.ndarray:
    """(k, ARC_POINTS, 2) points of each transition's arc in the graph plot's data coordinates: a quadratic
    Bezier from the top of the source frame's strip to the top of the target's, its highest point ``h`` rows
    above the higher of the two (within a sequence ``h`` grows with the jump), so it stays below the next row."""
    xs, xt = tr.source_frame.astype(np.float64), tr.target_frame.astype(np.float64)
    ys = row_y(tr.source_sequence, n) + STRIP_HEIGHT / 2
    yt = row_y(tr.target_sequence, n) + STRIP_HEIGHT / 2
    same = tr.source_sequence == tr.target_sequence
    h = np.where(same, np.clip(0.1 + 1.2 * np.abs(xt - xs) / max(max_frames, 1), 0.12, 0.6), 0.55)
    # the control point that puts the curve's highest point at m: a quadratic's extremum is
    # m - ((m - ys)(m - yt) - (yc - m)^2) / (2 yc - ys - yt), which is m when yc = m + sqrt((m - ys)(m - yt))
    m = np.maximum(ys, yt) + h
    yc = m + np.sqrt((m - ys) * (m - yt))
    t = np.linspace(0.0, 1.0, ARC_POINTS)[None, :]
    x = (1 - t) ** 2 * xs[:, None] + 2 * t * (1 - t) * ((xs + xt) / 2)[:, None] + t ** 2 * xt[:, None]
    y = (1 - t) ** 2 * ys[:, None] + 2 * t * (1 - t) * yc[:, None] + t ** 2 * yt[:, None]
    return np.stack([x, y], axis=2)


def _draw_strips(ax, seqs: list[dict], colours: np.ndarray) -> None:
    from matplotlib.colors import to_rgba
    n = len(seqs)
    for i, s in enumerate(seqs):
        y = float(row_y(i, n)) - STRIP_HEIGHT / 2
        light = 0.4 * np.asarray(colours[i]) + 0.6 * np.ones(4)
        ax.broken_barh([(-0.5, s["frames"])], (y, STRIP_HEIGHT), facecolors=to_rgba(light), zorder=3)
        lo, hi = max(s["core_start"], 0), min(s["core_end"], s["frames"] - 1)
        if hi >= lo:
            ax.broken_barh([(lo - 0.5, hi - lo + 1)], (y, STRIP_HEIGHT), facecolors=colours[i], zorder=3)


def _draw_transitions(ax, seqs: list[dict], tr: Transitions, max_frames: int):
    """The arcs coloured by cost (the costliest first so cheap ones show, translucent when there are many;
    the loops after them, thicker and opaque) and the landing dots; returns the colour scale (for the colour
    bar) or None without transitions."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize
    k = tr.cost.size
    if not k:
        return None
    c = tr.cost
    lo, hi = float(c.min()), float(c.max())
    if hi <= lo:
        lo, hi = lo - 0.5 * abs(lo) - 1e-6, hi + 0.5 * abs(hi) + 1e-6
    scale = ScalarMappable(Normalize(lo, hi), "viridis_r")
    loops = np.isin(np.arange(k), [s["loop"] for s in seqs if s["loop"] >= 0])
    order = np.argsort(-c, kind="stable")
    arcs = arc_points(tr, len(seqs), max_frames)
    for sel, width, alpha, z in ((order[~loops[order]], 1.3, float(np.clip(8 / np.sqrt(k), 0.3, 1.0)), 2.0),
                                 (order[loops[order]], 3.2, 1.0, 2.5)):
        if sel.size:
            ax.add_collection(LineCollection(arcs[sel], colors=scale.to_rgba(c[sel], alpha=alpha),
                                             linewidths=width, zorder=z, capstyle="round"))
    ax.scatter(tr.target_frame, row_y(tr.target_sequence, len(seqs)) + STRIP_HEIGHT / 2, c=scale.to_rgba(c),
               s=16, edgecolors="0.15", linewidths=0.6, zorder=4)
    return scale


def graph_plot(graph: dict):
    """The figure of :func:`graph_figure`, unsaved: one axes, x = frame, sequence ``i``'s strip centred at
    y = :func:`row_y` ``(i, n)``; ``fig.axes[0]``."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    seqs = _check_sequences(graph)
    tr = _check_transitions(graph, seqs)
    n, max_frames = len(seqs), max(s["frames"] for s in seqs)
    fig = _new_figure(12.0, 2.2 + 0.7 * n)
    ax = fig.add_subplot()
    colours = _sequence_colours(n)
    _draw_strips(ax, seqs, colours)
    scale = _draw_transitions(ax, seqs, tr, max_frames)
    ax.set_xlim(-0.02 * max_frames - 1, max_frames * 1.01 + 1)
    ax.set_ylim(-0.5, n - 1 + 0.85)
    ax.set_yticks(row_y(np.arange(n), n), [_short(s["name"]) for s in seqs], fontsize=9 if n <= 20 else 7)
    ax.tick_params(axis="y", length=0)
    for label, colour in zip(ax.get_yticklabels(), colours):
        label.set_color(0.6 * colour[:3])
    for side in ("top", "right", "left"):
        ax.spines[side].set_visible(False)
    ax.set_xlabel("frame of the sequence")
    loops = sum(s["loop"] >= 0 for s in seqs)
    ax.set_title(f"Motion graph: {n} sequences, {tr.cost.size} transitions ({loops} loop{'' if loops == 1 else 's'})")
    if scale is not None:
        fig.colorbar(scale, ax=ax, shrink=0.9, pad=0.01, label="transition cost (low = a smooth, short blend)")
    grey = np.array([0.35, 0.35, 0.35, 1.0])
    handles = [Patch(color=grey, label="core frames (graph nodes)"),
               Patch(color=0.4 * grey + 0.6, label="blend-only frames"),
               Line2D([], [], color=grey, linewidth=1.3, label="transition (arc up from source to target)"),
               Line2D([], [], color=grey, linewidth=3.2, label="loop (a motion's way back to itself)"),
               Line2D([], [], color=grey, marker="o", linestyle="", markeredgecolor="0.15", label="where it lands")]
    fig.legend(handles=handles, loc="outside lower center", ncols=5, fontsize=8, frameon=False)
    return fig


def graph_figure(graph: dict, path) -> str:
    """Write a motion graph (its dict form, see :mod:`deep4d_addon.motiongraph`) as a PNG at ``path``
    (atomically); returns the path.  Raises a one-line Deep4DError naming what is wrong with the graph before
    writing anything, or when matplotlib is missing."""
    return _save(graph_plot(graph), path)


def write_images(prefix, graph: dict, S=None) -> list[str]:
    """Write ``<prefix>_graph.png`` and, when ``S`` (the dissimilarity matrix of the graph's sequences) is
    given, ``<prefix>_similarity.png``; returns the paths written.  Both inputs are checked (and matplotlib
    imported) before either file is written; each file is written atomically."""
    prefix = str(prefix)
    require_matplotlib()
    seqs = _check_sequences(graph)
    _check_transitions(graph, seqs)
    if S is not None:
        _check_similarity(S, seqs)
    paths = [graph_figure(graph, prefix + "_graph.png")]
    if S is not None:
        paths.append(similarity_figure(S, seqs, prefix + "_similarity.png"))
    return paths
