"""The error overlay and the playback statistics in numbers (numpy, no bpy).

The Blender glue (``overlay.py`` at the add-on's root) colours a character's vertices by how far each decoded
vertex is from the captured one at the frame shown.  What it writes into the mesh's colour attribute comes
from here:

    overlay = ErrorOverlay(num_vertices)
    colours = overlay.compare(decoded, matrix, captured, scale=0.02)   # (V, 4) linear RGBA, alpha 1
    overlay.errors, overlay.mean, overlay.max                           # metres
    colours = overlay.neutral()                                         # no captured counterpart: alpha 0

``decoded`` are the shape decoder's vertices in the root's frame and ``matrix`` the frame's root (what the
character object is moved by); ``captured`` is the capture's frame (world space).  Each distance is measured in
the world (a rigid root does not change distances, so this is also the distance on the object).  The colours
follow :data:`RAMP` from blue (0) to red (``scale`` and above), looked up in a 256-entry table; buffers are
allocated once per vertex count and reused frame after frame.  Neutral colours are a light grey with alpha 0:
the character's material mixes the attribute over its base colour by that alpha, so a frame with no captured
counterpart shows its texture, and the Solid view's *Attribute* colour shows grey.

:class:`MovingMean` and :class:`PlaybackStats` hold the panel's statistics line (the last frames' decode times,
the level of detail); :func:`stats_lines` writes it.
"""
from __future__ import annotations

import numpy as np

# The ramp's stops (position, sRGB): blue, light blue, green, yellow, red; lightness rises to the yellow and
# falls to the red, so small and large errors both stand out against a grey or textured body.
RAMP = ((0.0, (0.17, 0.25, 0.80)), (0.25, (0.20, 0.62, 0.95)), (0.5, (0.35, 0.80, 0.40)),
        (0.75, (0.98, 0.82, 0.20)), (1.0, (0.85, 0.10, 0.08)))
NEUTRAL = (0.8, 0.8, 0.8, 0.0)          # linear RGBA of a vertex with no error to show
LEVELS = 256                             # entries of the colour table


def srgb_to_linear(c) -> np.ndarray:
    """sRGB components (0..1) as scene-linear ones (Blender's float colour attributes are linear)."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def ramp_rgb(t) -> np.ndarray:
    """The ramp at ``t`` (0..1, clipped): linear RGB, shape ``t.shape + (3,)``."""
    t = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0)
    stops = np.array([p for p, _ in RAMP])
    srgb = np.array([c for _, c in RAMP])
    return srgb_to_linear(np.stack([np.interp(t, stops, srgb[:, k]) for k in range(3)], axis=-1))


def colour_table(levels: int = LEVELS) -> np.ndarray:
    """(levels, 4) float32 linear RGBA, alpha 1: entry ``i`` is the ramp at ``i / (levels - 1)``."""
    table = np.ones((levels, 4), dtype=np.float32)
    table[:, :3] = ramp_rgb(np.linspace(0.0, 1.0, levels))
    return table


_TABLE = colour_table()


class ErrorOverlay:
    """Reused buffers for one vertex count: the world positions, per-vertex errors and colours of a frame."""

    def __init__(self, num_vertices: int):
        V = int(num_vertices)
        self.world = np.empty((V, 3), dtype=np.float32)
        self.errors = np.zeros(V, dtype=np.float32)
        self._level = np.empty(V, dtype=np.float32)
        self._index = np.empty(V, dtype=np.intp)
        self.colours = np.empty((V, 4), dtype=np.float32)
        self.colours_flat = self.colours.reshape(-1)        # for foreach_set
        self.mean = self.max = None                          # metres, None while neutral

    @property
    def num_vertices(self) -> int:
        return len(self.errors)

    def compare(self, decoded, matrix, captured, scale: float) -> np.ndarray:
        """Colours of the distances between ``decoded`` (V, 3, root frame) placed by ``matrix`` (4, 4) and
        ``captured`` (V, 3, world), blue at 0 to red at ``scale`` metres (> 0) and beyond."""
        decoded, captured = np.asarray(decoded), np.asarray(captured)
        V = self.num_vertices
        if decoded.shape != (V, 3) or captured.shape != (V, 3):
            raise ValueError(f"error overlay of {V} vertices: decoded {decoded.shape}, captured {captured.shape}")
        scale = float(scale)
        if not (np.isfinite(scale) and scale > 0.0):
            raise ValueError(f"error overlay scale must be a positive number of metres, got {scale!r}")
        m = np.asarray(matrix, dtype=np.float32)
        world = self.world
        np.matmul(decoded, m[:3, :3].T, out=world)
        world += m[:3, 3]
        world -= captured
        world *= world
        np.sum(world, axis=1, out=self.errors)
        np.sqrt(self.errors, out=self.errors)
        self.mean, self.max = float(self.errors.mean()), float(self.errors.max())
        level = self._level
        np.multiply(self.errors, np.float32((LEVELS - 1) / scale), out=level)
        np.clip(level, 0.0, LEVELS - 1, out=level)
        np.rint(level, out=level)
        self._index[:] = level
        np.take(_TABLE, self._index, axis=0, out=self.colours)
        return self.colours

    def neutral(self) -> np.ndarray:
        """No error to show: every vertex :data:`NEUTRAL` (alpha 0), errors 0 and no mean."""
        self.colours[:] = NEUTRAL
        self.errors.fill(0.0)
        self.mean = self.max = None
        return self.colours


class MovingMean:
    """The mean of the last ``window`` values added (a short moving mean for the panel)."""

    def __init__(self, window: int = 8):
        self._values = np.zeros(max(1, int(window)), dtype=np.float64)
        self.count = 0                  # values added so far

    def add(self, value: float) -> None:
        self._values[self.count % len(self._values)] = value
        self.count += 1

    @property
    def mean(self) -> float | None:
        n = min(self.count, len(self._values))
        return float(self._values[:n].mean()) if n else None

    def clear(self) -> None:
        self.count = 0


class PlaybackStats:
    """What the panel's statistics line shows for one character: the decode times of the last frames
    (milliseconds: the shape, including the frames decoded ahead in a batch, the texture and the error
    overlay, each a moving mean over the frames that needed one), the texture size shown and the vertices."""

    WINDOW = 8                          # frames in each moving mean (a batch of shapes decoded ahead is 8)

    def __init__(self):
        self.shape_ms = MovingMean(self.WINDOW)
        self.texture_ms = MovingMean(self.WINDOW)
        self.overlay_ms = MovingMean(self.WINDOW)
        self.lod = None                 # texture size shown last (None: no texture)
        self.vertices = 0

    def clear(self) -> None:
        for m in (self.shape_ms, self.texture_ms, self.overlay_ms):
            m.clear()
        self.lod = None


def stats_lines(stats: PlaybackStats, hits: int | None = None, lookups: int | None = None) -> tuple:
    """The statistics line as the panel shows it, in two short labels: (decode times, cache and level of
    detail); () before any frame was decoded.  ``hits`` / ``lookups``: the texture cache's, None without one."""
    shape = stats.shape_ms.mean
    if shape is None:
        return ()
    parts = [f"shape {shape:.1f} ms"]
    texture = stats.texture_ms.mean
    if texture is not None:
        parts.append(f"texture {texture:.1f} ms")
    overlay = stats.overlay_ms.mean
    if overlay is not None:
        parts.append(f"overlay {overlay:.1f} ms")
    n = min(stats.shape_ms.count, PlaybackStats.WINDOW)
    first = f"Decode: {', '.join(parts)} (mean of {n} frame{'s' if n != 1 else ''})"
    detail = []
    if lookups:
        detail.append(f"cache {hits}/{lookups} hits")
    if stats.lod is not None:
        detail.append(f"texture {stats.lod}\u00b2")
    detail.append(f"{stats.vertices:,} vertices")
    second = ", ".join(detail)
    return first, second[0].upper() + second[1:]
