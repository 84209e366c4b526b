"""The report's pictures of meshes (laid out here, drawn by Blender through :mod:`.panels`).

* :func:`reconstruction_scene`: the paper's Fig. 10 for one sequence: rows of frames (held-out ones first),
  columns captured | decoded | decoded coloured by its per-vertex error against the capture; the captured
  and decoded meshes wear their own textures (each vertex the texel under its UV) where the model has an
  appearance part.
* :func:`interpolation_scene`: Fig. 6/8: the decoder's output along a straight line between the latents of
  the two most distant captured frames, shape and texture.
"""
from __future__ import annotations

import numpy as np

from ..model.decoding import to_world
from ..io.textures import to_rgb8
from . import panels

SPLIT_ORDER = ("test", "val", "train", "novel")


def vertex_uv(faces: np.ndarray, uv: np.ndarray | None, num_vertices: int) -> np.ndarray | None:
    """(V, 2): one UV per vertex, that of the first corner using it (seams: one side), or None."""
    if uv is None or not len(uv):
        return None
    faces = np.asarray(faces, dtype=np.int64)
    out = np.zeros((num_vertices, 2), dtype=np.float64)
    flat_f, flat_uv = faces.reshape(-1)[::-1], np.asarray(uv, np.float64).reshape(-1, 2)[::-1]
    out[flat_f] = flat_uv                     # reversed, so the first corner's UV is the one kept
    return out


def texture_colours(rgb8: np.ndarray | None, vuv: np.ndarray | None) -> np.ndarray | None:
    """(V, 3) sRGB in 0..1: the texel under each vertex's UV (row 0 of ``rgb8`` is the image's top, UV v = 0
    its bottom); None without a texture."""
    if rgb8 is None or vuv is None:
        return None
    h, w = rgb8.shape[:2]
    x = np.clip((vuv[:, 0] * w).astype(np.int64), 0, w - 1)
    y = np.clip(((1.0 - vuv[:, 1]) * h).astype(np.int64), 0, h - 1)
    return rgb8[y, x, :3].astype(np.float64) / 255.0


def shown_frames(groups: dict, frames: int, count: int) -> list[tuple[int, str]]:
    """``count`` frames of a sequence, (frame, split): held-out ones first (test, then val), spread evenly
    through each split's frames, then training frames if too few are held out."""
    chosen: list[tuple[int, str]] = []
    for split in SPLIT_ORDER:
        idx = np.asarray(groups.get(split, []), dtype=np.int64)
        need = count - len(chosen)
        if need <= 0 or not len(idx):
            continue
        take = panels.pick_frames(len(idx), min(need, len(idx)))
        chosen += [(int(idx[k]), split) for k in take]
    if not chosen:
        chosen = [(f, "") for f in panels.pick_frames(frames, count)]
    return sorted(chosen)


class Decoded:
    """What the pictures decode: the model's shape (and appearance) decoders and its UVs per vertex."""

    def __init__(self, model, capture):
        from ..model.decoding import AppearanceDecoder, ShapeDecoder
        self.model, self.capture = model, capture
        self.shape = ShapeDecoder(model)
        self.appearance = AppearanceDecoder(model) if model.has_appearance else None
        self.faces = np.asarray(capture.faces)
        self.vuv = vertex_uv(self.faces, capture.uv, capture.num_vertices)

    def texture(self, mu: np.ndarray) -> np.ndarray | None:
        if self.appearance is None:
            return None
        return to_rgb8(self.appearance.decode(np.asarray(mu, np.float32)))

    def world(self, code, root_position, root_rotation) -> np.ndarray:
        return to_world(self.shape.decode(np.asarray(code, np.float32)), root_position, root_rotation)


def _joints(capture, sequence: str, frame: int):
    """The frame's joints and names, which set the view (:func:`panels.row_view`); none where the capture has
    no joints or not that frame (the view then faces the default way)."""
    if not capture.num_joints or sequence not in capture.sequence_names:
        return (), ()
    joints = capture.joints(sequence)
    if not 0 <= frame < len(joints):
        return (), ()
    return np.asarray(joints[frame]), list(capture.joint_names)


def reconstruction_scene(dec: Decoded, sequence: str, groups: dict, count: int = 3) -> tuple[dict, dict]:
    """(scene for :func:`panels.render`, figures): Fig. 10 for ``sequence`` (module docstring)."""
    cap, model = dec.capture, dec.model
    code, rp, rr = model.latents(sequence)
    mu = model.mu(sequence)
    verts = cap.vertices(sequence)
    picked = shown_frames(groups, len(code), count)
    rows, figures = [], []
    for f, split in picked:
        truth = np.asarray(verts[f], dtype=np.float64)
        pred = dec.world(code[f], rp[f], rr[f]).astype(np.float64)
        err = np.linalg.norm(pred - truth, axis=1)
        captured_tex = cap.texture(sequence, f) if cap.has_textures else None
        colours = {"captured": texture_colours(captured_tex, dec.vuv),
                   "decoded": texture_colours(dec.texture(mu[f]), dec.vuv)}
        joints, names = _joints(cap, sequence, f)
        rmse = float(np.sqrt(np.mean(err ** 2)))
        figures.append({"frame": f, "split": split or None, "rmse": rmse, "error_max": float(err.max())})
        rows.append({"vertices": {"captured": truth, "decoded": pred, "error": pred},
                     "errors": {"error": err}, "colours": colours, "joints": joints, "names": names,
                     "label": f"frame {f}" + (f" ({split})" if split else ""),
                     "figures": {"captured": f"{cap.fps and f / cap.fps:.2f} s", "decoded": f"RMSE {1000 * rmse:.1f} mm",
                                 "error": f"largest {1000 * float(err.max()):.1f} mm"}})
    all_err = np.concatenate([r["errors"]["error"] for r in rows])
    scale = panels.nice_ceiling(1000 * float(np.percentile(all_err, 95))) / 1000
    labels = {"title": f"{sequence}: captured | decoded | error",
              "subtitle": "frames held out of training first (test, then validation); the decoded mesh is the "
                          "baked latent through the shape decoder" + (", its texture through the appearance decoder"
                                                                       if dec.appearance is not None else ""),
              "columns": ["captured", "decoded (Deep4D)", "per-vertex error"],
              "key": "per-vertex distance from the captured mesh (colours stop at the top of the bar)"}
    columns = (("captured", "grey"), ("decoded", "grey"), ("error", "error"))
    scene = panels.layout(rows, dec.faces, labels, scale, columns=columns)
    return scene, {"sequence": sequence, "frames": figures, "colour_scale_m": scale}


def farthest_pair(model) -> tuple[tuple[str, int], tuple[str, int]]:
    """Two captured frames whose latents are far apart: the frame farthest from the mean latent, then the
    frame farthest from it in another sequence (with one sequence: at least a third of it away), so the strip
    goes from one motion to another rather than across a single odd frame."""
    keys, mus = [], []
    for name in model.sequence_names:
        m = np.asarray(model.mu(name), dtype=np.float64)
        keys += [(name, i) for i in range(len(m))]
        mus.append(m)
    z = np.concatenate(mus)
    a = int(np.argmax(np.linalg.norm(z - z.mean(axis=0), axis=1)))
    seq_a, frame_a = keys[a]
    far_enough = np.array([s != seq_a for s, _ in keys])
    if not far_enough.any():
        gap = max(1, len(z) // 3)
        far_enough = np.array([abs(f - frame_a) >= gap for _, f in keys])
    d = np.linalg.norm(z - z[a], axis=1)
    d[~far_enough] = -np.inf
    return keys[a], keys[int(np.argmax(d))]


def interpolation_scene(dec: Decoded, steps: int = 6) -> tuple[dict, dict]:
    """(scene, figures): Fig. 6/8, the decoder along the straight line between two distant latents (each step
    the whole code, latent and pose code alike, interpolated; placed with the first frame's root)."""
    model, cap = dec.model, dec.capture
    (sa, fa), (sb, fb) = farthest_pair(model)
    ca, cb = model.latents(sa)[0][fa], model.latents(sb)[0][fb]
    ma, mb = model.mu(sa)[fa], model.mu(sb)[fb]
    _, rp, rr = model.latents(sa)
    joints, names = _joints(cap, sa, fa)
    ts = np.linspace(0.0, 1.0, steps)
    keys = [f"t{k}" for k in range(steps)]
    verts, colours = {}, {}
    for key, t in zip(keys, ts):
        verts[key] = dec.world((1 - t) * ca + t * cb, rp[fa], rr[fa]).astype(np.float64)
        colours[key] = texture_colours(dec.texture((1 - t) * ma + t * mb), dec.vuv)
    row = {"vertices": verts, "colours": colours, "joints": joints, "names": names, "label": "",
           "figures": {k: f"t = {t:.2f}" for k, t in zip(keys, ts)}}
    labels = {"title": f"latent interpolation: {sa} frame {fa} -> {sb} frame {fb}",
              "subtitle": "the decoders along a straight line between the two latents farthest apart",
              "columns": [f"{sa} {fa}"] + [""] * (steps - 2) + [f"{sb} {fb}"], "key": ""}
    scene = panels.layout([row], dec.faces, labels, None, columns=tuple((k, "grey") for k in keys))
    gap = float(np.linalg.norm(np.asarray(ma, np.float64) - np.asarray(mb, np.float64)))
    return scene, {"from": [sa, fa], "to": [sb, fb], "steps": steps, "latent_distance": gap}
