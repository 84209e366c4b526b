"""Pictures of meshes side by side, drawn by Blender: the layout in numpy, the drawing in a child process.

A picture is rows of panels, one mesh a panel, each row seen from the same view (:func:`row_view`: turned
about the vertical so that the body's facing is :data:`TURN_DEG` off the view, then :data:`ELEVATION_DEG`
from above), its columns grey or coloured by a per-vertex error on one colour scale (:func:`colour_ramp`, a
colour bar under the rows).  :func:`layout` makes the scene (every length in metres, already in the camera's
frame), :func:`render` draws it with ``blender_child/render_panels.py`` (Workbench, orthographic).  Used by
the report (captured | decoded | error, the latent-interpolation strip) and by
``bench/bench_unseen_picture.py`` (ground truth | model | classic LBS on a motion the model never saw).
"""
from __future__ import annotations

import json
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from ..core import blender as blender_child
from ..core.errors import Deep4DError

# The unseen-motion picture's columns (the default of :func:`layout`).
COLUMNS = (("ground_truth", "grey"), ("model", "error"), ("lbs_classic", "error"))
PANEL_W, PANEL_H = 480, 360            # pixels per panel
HEADER, FOOTER = 104, 104              # title and column headings; colour bar and key
TOP_PAD, BOTTOM_PAD, SIDE_PAD = 30, 34, 16
TURN_DEG, ELEVATION_DEG = 25.0, 8.0
GREY = (0.72, 0.72, 0.72)
INK = (0.08, 0.08, 0.08)
RULE = (0.82, 0.82, 0.82)
# Error colours, low to high (a turbo-like ramp that starts at a mid blue, so a good fit is not near-black
# under the studio light and not grey like the truth).
RAMP = np.array([(0.23, 0.30, 0.75), (0.16, 0.62, 0.95), (0.30, 0.85, 0.60), (0.85, 0.90, 0.25),
                 (0.98, 0.55, 0.15), (0.80, 0.10, 0.10)])


def colour_ramp(t) -> np.ndarray:
    """(..., 3) sRGB colours of values ``t`` in 0..1 (clipped) on :data:`RAMP`."""
    t = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0) * (len(RAMP) - 1)
    i = np.minimum(t.astype(np.int64), len(RAMP) - 2)
    f = (t - i)[..., None]
    return RAMP[i] * (1 - f) + RAMP[i + 1] * f


def nice_ceiling(x: float) -> float:
    """The smallest of 1, 1.5, 2, 2.5, 3, 4, 5, 6, 8 times a power of ten at or above ``x`` (> 0)."""
    if not x > 0 or not math.isfinite(x):
        return 1.0
    e = 10.0 ** math.floor(math.log10(x))
    return next(m * e for m in (1, 1.5, 2, 2.5, 3, 4, 5, 6, 8, 10) if m * e >= x * (1 - 1e-9))


def pick_frames(n: int, count: int, distance=None) -> list[int]:
    """``count`` frames of ``n``: with ``distance`` (n,) (each frame's pose distance from the training poses)
    the farthest, greedily, each at least ``n / (2 count)`` frames from those taken; else evenly spaced inside
    the clip (neither end)."""
    count = max(1, min(count, n))
    if count == n:
        return list(range(n))
    if distance is None:
        return sorted({min(n - 1, max(0, int(round((k + 1) * n / (count + 1))))) for k in range(count)})
    d = np.asarray(distance, dtype=np.float64)[:n].copy()
    gap = max(1, n // (2 * count))
    taken = []
    for _ in range(count):
        if not np.isfinite(d).any():
            break
        f = int(np.nanargmax(d))
        taken.append(f)
        d[max(0, f - gap + 1):f + gap] = -np.inf
    return sorted(taken)


def tick_step(top: float) -> float:
    """A step of 1, 2, 2.5 or 5 times a power of ten giving at most 6 steps up to ``top``."""
    e = 10.0 ** math.floor(math.log10(top / 6)) if top > 0 else 1.0
    return next(m * e for m in (1, 2, 2.5, 5, 10) if top / (m * e) <= 6 + 1e-9)


def row_view(joints, names, truth_vertices) -> tuple[np.ndarray, np.ndarray]:
    """(M (3, 3), pivot (3,)): world -> camera frame (x right, y up, z to the viewer) of a row: turned about
    the vertical through the truth's centre so that the truth's facing (from its hips and shoulders) is
    :data:`TURN_DEG` off the view, then seen :data:`ELEVATION_DEG` from above."""
    J = {n: i for i, n in enumerate(names)}
    j = np.asarray(joints, dtype=np.float64)
    across = np.zeros(3)
    for a, b in (("LeftUpLeg", "RightUpLeg"), ("LeftArm", "RightArm")):
        if a in J and b in J:
            across += j[J[a]] - j[J[b]]
    forward = np.cross(across, (0.0, 0.0, 1.0))
    yaw = math.atan2(forward[1], forward[0]) if np.linalg.norm(forward[:2]) > 1e-9 else -math.pi / 2
    a = math.radians(-90.0 + TURN_DEG) - yaw            # the view looks along +y: a front faces -y
    c, s = math.cos(a), math.sin(a)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    B = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])       # (X, Y, Z) -> (X, Z, -Y)
    e = math.radians(ELEVATION_DEG)
    E = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(e), -math.sin(e)], [0.0, math.sin(e), math.cos(e)]])
    v = np.asarray(truth_vertices, dtype=np.float64)
    pivot = np.array([*(0.5 * (v[:, :2].min(axis=0) + v[:, :2].max(axis=0))), 0.0])
    return E @ B @ Rz, pivot


def _rect(x0, y0, x1, y1, z, colour):
    """A quad (4 vertices, 2 triangles) with one colour."""
    v = np.array([(x0, y0, z), (x1, y0, z), (x1, y1, z), (x0, y1, z)], dtype=np.float64)
    return v, np.array([(0, 1, 2), (0, 2, 3)]), np.tile(colour, (4, 1))


def layout(rows, faces, labels, scale_m: float | None, columns=COLUMNS) -> dict:
    """The scene for ``blender_child/render_panels.py``: ``rows`` [{"vertices": {column: (V, 3) world},
    "errors": {column: (V,) m} (for the "error" columns), "colours": {column: (V, 3)} (optional, for "grey"
    ones: their own colours), "joints", "names" (the view, :func:`row_view`; may be empty), "label", "figures":
    {column: text}}]; ``columns`` ((key, "grey" | "error"), ...), the first one framing the row; ``labels``
    {"title", "subtitle", "columns" [a heading per column], "key"}; a colour bar up to ``scale_m`` when a column
    is coloured by error.  Every length in pixels turned into metres at the scale the first column fits."""
    keys = [c for c, _ in columns]
    kinds = dict(columns)
    first = keys[0]
    with_bar = scale_m is not None and "error" in kinds.values()
    placed = []
    fit = 0.0
    for r in rows:
        M, pivot = row_view(r.get("joints", ()), r.get("names", ()), r["vertices"][first])
        cam = {c: (np.asarray(v, np.float64) - pivot) @ M.T for c, v in r["vertices"].items()}
        t = cam[first]
        lo, hi = t.min(axis=0), t.max(axis=0)
        fit = max(fit, (hi[0] - lo[0]) / (PANEL_W - 2 * SIDE_PAD), (hi[1] - lo[1]) / (PANEL_H - TOP_PAD - BOTTOM_PAD))
        placed.append((cam, 0.5 * (lo + hi)))
    s = fit * 1.04                                             # metres a pixel
    W, H = len(keys) * PANEL_W, HEADER + len(rows) * PANEL_H + (FOOTER if with_bar else 24)

    def xy(px, py):                                            # image pixel (from the top left) -> metres
        return (px - W / 2) * s, (H / 2 - py) * s

    meshes, texts = [], []

    def text(t, px, py, size_px, align="LEFT", colour=INK):
        x, y = xy(px, py)
        texts.append({"text": t, "x": x, "y": y, "size": size_px * s, "align": align, "colour": list(colour)})

    for i, (r, (cam, centre)) in enumerate(zip(rows, placed)):
        top = HEADER + i * PANEL_H
        for j, col in enumerate(keys):
            cx, cy = xy(j * PANEL_W + PANEL_W / 2, top + TOP_PAD + (PANEL_H - TOP_PAD - BOTTOM_PAD) / 2)
            v = cam[col] - centre + (cx, cy, 0.0)
            if kinds[col] == "error":
                colours = colour_ramp(np.asarray(r["errors"][col]) / scale_m)
            else:
                colours = r.get("colours", {}).get(col)
                colours = np.broadcast_to(GREY, v.shape) if colours is None else np.asarray(colours)
            meshes.append((v, faces, colours))
            text(r["figures"][col], j * PANEL_W + PANEL_W / 2, top + PANEL_H - 12, 17, "CENTER")
        text(r["label"], 10, top + 22, 17)
    # Rules between the panels, behind the meshes.
    back = min(float(m[0][:, 2].min()) for m in meshes) - 1.0
    for j in range(1, len(keys)):
        x0, y0 = xy(j * PANEL_W - 1, HEADER - 40)
        x1, y1 = xy(j * PANEL_W + 1, HEADER + len(rows) * PANEL_H)
        meshes.append(_rect(x0, y1, x1, y0, back, RULE))
    for i in range(len(rows) + 1):
        x0, y0 = xy(8, HEADER + i * PANEL_H - 1)
        x1, y1 = xy(W - 8, HEADER + i * PANEL_H + 1)
        meshes.append(_rect(x0, y1, x1, y0, back, RULE))
    text(labels["title"], 14, 32, 24)
    text(labels["subtitle"], 14, 58, 16)
    for j, t in enumerate(labels["columns"]):
        text(t, j * PANEL_W + PANEL_W / 2, HEADER - 12, 21, "CENTER")
    if not with_bar:
        text(labels.get("key", ""), W / 2, H - 8, 15, "CENTER")
        return {"image": (W, H), "view": (0.0, 0.0, W * s), "meshes": meshes, "texts": texts, "metres_per_pixel": s}
    # The colour bar: a strip of quads, each end's colour on its vertices.
    bar_y = HEADER + len(rows) * PANEL_H + 22
    x_a, x_b, n = W / 2 - 300, W / 2 + 300, 64
    xs = np.linspace(x_a, x_b, n + 1)
    x0s = np.array([xy(px, 0)[0] for px in xs])
    ya, yb = xy(0, bar_y)[1], xy(0, bar_y + 18)[1]
    v = np.concatenate([np.stack([x0s, np.full(n + 1, yb), np.zeros(n + 1)], 1),
                        np.stack([x0s, np.full(n + 1, ya), np.zeros(n + 1)], 1)])
    f = np.array([(k, k + 1, n + 2 + k) for k in range(n)] + [(k, n + 2 + k, n + 1 + k) for k in range(n)])
    meshes.append((v, f, np.concatenate([colour_ramp(np.linspace(0, 1, n + 1))] * 2)))
    mm = 1000 * scale_m
    step = tick_step(mm)
    ticks = np.arange(0.0, mm + 1e-9 * mm, step)
    for k, val in enumerate(ticks):
        label = f"{val:g}" + (" mm" if k == len(ticks) - 1 else "")
        px = x_a + val / mm * (x_b - x_a)
        text(label, px, bar_y + 40, 16, "CENTER")
        x0, y0 = xy(px - 1, bar_y + 18)
        x1, y1 = xy(px + 1, bar_y + 24)
        meshes.append(_rect(x0, y1, x1, y0, 0.0, INK))
    text(labels["key"], W / 2, bar_y + 70, 15, "CENTER")
    return {"image": (W, H), "view": (0.0, 0.0, W * s), "meshes": meshes, "texts": texts, "metres_per_pixel": s}


def _save_scene(scene: dict, npz: Path) -> None:
    arrays = {"image": np.asarray(scene["image"]), "view": np.asarray(scene["view"], np.float64),
              "meshes": np.asarray(len(scene["meshes"])), "texts": np.asarray(json.dumps(scene["texts"]))}
    for i, (v, f, c) in enumerate(scene["meshes"]):
        arrays[f"v{i}"] = np.asarray(v, np.float32)
        arrays[f"f{i}"] = np.asarray(f, np.int32)
        arrays[f"c{i}"] = np.asarray(c, np.float32)
    np.savez(npz, **arrays)


def render_many(jobs, timeout: float = 600, blender: str | None = None, cancel=None) -> float:
    """Draw each (scene of :func:`layout`, PNG path) of ``jobs`` with ``blender_child/render_panels.py``, all
    in one Blender child process (:mod:`deep4d_addon.core.blender`: ``blender`` names a binary, else this
    Python's bpy module); the seconds it took.  Each PNG appears whole or not at all."""
    jobs = [(scene, Path(png).absolute()) for scene, png in jobs]
    if not jobs:
        return 0.0
    with tempfile.TemporaryDirectory(prefix="deep4d_picture_") as tmp:
        args, parts = [], []
        for k, (scene, png) in enumerate(jobs):
            png.parent.mkdir(parents=True, exist_ok=True)
            npz = Path(tmp) / f"scene{k}.npz"
            _save_scene(scene, npz)
            part = png.with_name(f".{png.stem}.part.png")          # beside it: the rename stays on one disk
            args += [npz, part]
            parts.append(part)
        t0 = time.monotonic()
        try:
            blender_child.run_script("render_panels.py", args, timeout=timeout, blender=blender, cancel=cancel)
            for part, (_, png) in zip(parts, jobs):
                if not part.is_file():
                    raise Deep4DError(f"{png}: Blender did not write the picture")
            for part, (_, png) in zip(parts, jobs):
                os.replace(part, png)
        finally:
            for part in parts:
                part.unlink(missing_ok=True)
        seconds = time.monotonic() - t0
    return seconds


def render(scene: dict, png, timeout: float = 300, blender: str | None = None) -> float:
    """One picture: :func:`render_many` of ``[(scene, png)]``."""
    return render_many([(scene, png)], timeout=timeout, blender=blender)
