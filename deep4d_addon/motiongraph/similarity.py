"""How alike two captured frames are, from the learnt representation (the paper's eq. 6-9).

Every frame of every sequence is decoded from its baked code: the shape in the root's frame and the texture
at a small level of detail.  For a pair of frames (i, j):

* shape: ``d_pos(i, j) + d_vel(i, j)``, the root-mean-square over vertices of the distance between the two
  meshes, plus the same for their vertex velocities (each frame's displacement from the frame before it in
  its sequence; the first frame uses the displacement to the next).  The paper takes the mean distance; the
  RMS is its upper bound, equal to it where all vertices move alike, and is exact through one matrix product
  (``|x_i - x_j|^2 = |x_i|^2 + |x_j|^2 - 2 x_i.x_j``), which is what lets 2,000 frames build in seconds;
* appearance: the mean absolute difference of the two textures (RGB in [0, 1]) decoded at
  ``appearance_size`` texels a side (default 16: the colour layout of clothes and skin, not the print
  detail, which a pose does not change);

each divided by its largest value over all pairs (so both lie in [0, 1]) and combined as
``theta * shape + (1 - theta) * appearance`` (shape alone for a model without an appearance part).
"""
from __future__ import annotations

import numpy as np

from ..core.errors import Deep4DError


def decode_frames(model, *, appearance_size: int = 16, progress=None) -> list[dict]:
    """Per sequence of the model: ``name``, ``codes`` (T, D), ``root_position``, ``root_rotation``, ``mu``,
    ``vertices`` (T, V, 3) float32 in the root frame and ``textures`` (T, s*s*3) float32 or None."""
    from ..model.decoding import AppearanceDecoder, ShapeDecoder
    shape = ShapeDecoder(model)
    appearance, lod = None, None
    if model.has_appearance:
        appearance = AppearanceDecoder(model)
        fits = [s for s in appearance.lods if s >= appearance_size]
        lod = fits[0] if fits else appearance.lods[-1]
    names = model.sequence_names
    out = []
    for n, name in enumerate(names):
        codes, pos, rot = model.latents(name)
        T = len(codes)
        verts = np.empty((T, model.num_vertices, 3), np.float32)
        tex = None if appearance is None else np.empty((T, lod * lod * 3), np.float32)
        for a in range(0, T, 64):
            b = min(T, a + 64)
            shape.decode(codes[a:b], out=verts[a:b])
            if appearance is not None:
                rgba = appearance.decode(codes[a:b], lod=lod)
                tex[a:b] = np.clip(rgba[..., :3], 0.0, 1.0).reshape(b - a, -1)
            if progress is not None:
                progress("decode", n * 1000 + int(1000 * b / T), 1000 * len(names))
        out.append(dict(name=name, codes=codes, root_position=pos, root_rotation=rot, mu=model.mu(name),
                        vertices=verts, textures=tex))
    return out


def _velocities(v: np.ndarray) -> np.ndarray:
    d = np.empty_like(v)
    if len(v) > 1:
        d[1:] = v[1:] - v[:-1]
        d[0] = v[1] - v[0]
    else:
        d[:] = 0.0
    return d


def rms_distances(X: np.ndarray, points: int) -> np.ndarray:
    """(N, P*3) rows -> (N, N) RMS over the ``points`` points of the distance between two rows."""
    X = np.asarray(X, dtype=np.float64)
    X = X - X.mean(axis=0)                          # smaller numbers: the products lose less
    X = X.astype(np.float32)
    sq = np.einsum("ij,ij->i", X, X, dtype=np.float64)
    G = X @ X.T
    d2 = sq[:, None] + sq[None, :] - 2.0 * G.astype(np.float64)
    np.maximum(d2, 0.0, out=d2)
    np.fill_diagonal(d2, 0.0)
    return np.sqrt(d2 / max(points, 1))


def mean_abs_distances(X: np.ndarray, chunk: int = 64) -> np.ndarray:
    """(N, K) rows -> (N, N) mean absolute difference (scipy's cityblock distance where it is installed)."""
    X = np.ascontiguousarray(X, dtype=np.float32)
    N, K = X.shape
    try:
        from scipy.spatial.distance import cdist
        return cdist(X, X, metric="cityblock") / K
    except ImportError:
        pass
    out = np.empty((N, N))
    for a in range(0, N, chunk):
        out[a:a + chunk] = np.abs(X[a:a + chunk, None, :] - X[None, :, :]).sum(axis=2) / K
    return out


def _normalised(D: np.ndarray) -> np.ndarray:
    top = float(D.max()) if D.size else 0.0
    return D / top if top > 0 else np.zeros_like(D)


def dissimilarity(frames: list[dict], theta: float = 0.5, *, progress=None) -> tuple[np.ndarray, dict]:
    """(N, N) frame dissimilarity in [0, 1] over all frames of all sequences (in order), and the raw figures
    (metres and texture units) it was normalised by."""
    if not 0.0 <= theta <= 1.0:
        raise Deep4DError(f"theta must lie between 0 and 1, got {theta}")
    verts = np.concatenate([f["vertices"] for f in frames])
    vel = np.concatenate([_velocities(f["vertices"]) for f in frames])
    V = verts.shape[1]
    if progress is not None:
        progress("similarity", 0, 3)
    pos = rms_distances(verts.reshape(len(verts), -1), V)
    if progress is not None:
        progress("similarity", 1, 3)
    shape = pos + rms_distances(vel.reshape(len(vel), -1), V)
    info = {"shape_max_m": float(shape.max()), "theta": float(theta)}
    S = _normalised(shape)
    if progress is not None:
        progress("similarity", 2, 3)
    if frames[0]["textures"] is not None and theta < 1.0:
        app = mean_abs_distances(np.concatenate([f["textures"] for f in frames]))
        info["appearance_max"] = float(app.max())
        S = theta * S + (1.0 - theta) * _normalised(app)
    else:
        info["appearance_max"] = None
    if progress is not None:
        progress("similarity", 3, 3)
    return S, info
