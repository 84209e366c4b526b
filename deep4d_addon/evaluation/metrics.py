"""Mesh error figures (numpy only): RMSE, spread and Hausdorff distance between decoded and captured meshes.

Definitions (all in metres), for a set of frames with vertices ``P`` (decoded) and ``Q`` (captured), same
vertex order:

* ``mesh_rmse``: ``sqrt(mean over frames and vertices of |p_v - q_v|^2)``;
* ``mesh_std``: the standard deviation of the per-vertex Euclidean errors ``|p_v - q_v|`` over the same set;
* ``mesh_hausdorff``: per frame the symmetric Hausdorff distance between the two vertex sets
  ``max(max_p min_q |p - q|, max_q min_p |p - q|)`` (no correspondence assumed), averaged over the frames;
* per part (``ErrorStats(parts=...)``, :meth:`ErrorStats.part_results`): ``mesh_rmse`` over the part's
  vertices only.

The Hausdorff distance is exact (float64, distances computed as differences, never through the Gram form).
Each point's distance to its own-index vertex of the other set bounds its nearest-neighbour distance from
above; the points are taken in decreasing order of that bound, in growing chunks, and only those whose bound
exceeds the largest exact distance found so far are looked up in a spatial index of the other set
(:class:`PointIndex`: scipy's ``cKDTree`` where scipy is installed, else a uniform grid in numpy with the same
answers).  A frame of the demo (3,731 vertices, a model or a baseline against the capture) costs 1-2 ms with
the k-d tree, 2-7 ms with the grid (2 loaded cores), against 8-23 ms for the exhaustive search.

Poses (:func:`nearest_pose_distance`): the distance between two poses is the RMS over joints of the Euclidean
distance between their root-frame joint positions, ``sqrt(mean_j |a_j - b_j|^2)`` (metres).
"""
from __future__ import annotations

import numpy as np

from ..geometry.spatial import PointIndex
from ..geometry.surface import StretchStats

def directed_hausdorff(a: np.ndarray, b: np.ndarray, table: np.ndarray | None = None, *,
                       backend: str = "auto", first: int = 64) -> float:
    """max over points of ``a`` of the distance to the nearest point of ``b`` (exact).

    Points of ``a`` are looked up in a :class:`PointIndex` of ``b`` in decreasing order of an upper bound on
    their distance (to ``b``'s vertex of the same index when ``a`` and ``b`` have as many points; with
    ``table`` (:func:`neighbour_table`), to the nearest of ``b``'s vertices listed for that index): the
    ``first`` largest bounds, then the points whose bound exceeds the largest distance found, in chunks of 4,
    16, ... ``first``, skipping those whose bound no longer exceeds it."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    if not len(a):
        return 0.0
    if len(a) != len(b):
        return float(PointIndex(b, backend).distances(a).max())
    d = a - b
    ub = np.sqrt(np.einsum("ij,ij->i", d, d))
    if table is not None:
        cand = b[table] - a[:, None, :]
        ub = np.minimum(ub, np.sqrt(np.einsum("ijk,ijk->ij", cand, cand).min(axis=1)))
    index = PointIndex(b, backend)
    k = min(first, len(a))
    top = np.argpartition(-ub, k - 1)[:k] if k < len(a) else np.arange(len(a))
    best = index.max_distance(a[top], 0.0)
    ub[top] = -1.0                                   # done
    rest = np.flatnonzero(ub > best)
    rest = rest[np.argsort(-ub[rest], kind="stable")]
    s, size = 0, 4 * first
    while s < len(rest):
        idx = rest[s:s + size]
        idx = idx[ub[idx] > best]
        if not len(idx):
            break
        best = index.max_distance(a[idx], best)
        s, size = s + size, size * 4
    return best


def hausdorff(a: np.ndarray, b: np.ndarray, table: np.ndarray | None = None, *, backend: str = "auto") -> float:
    """Symmetric Hausdorff distance between two vertex sets (V, 3) (exact; ``table``: see
    :func:`directed_hausdorff`)."""
    return max(directed_hausdorff(a, b, table, backend=backend), directed_hausdorff(b, a, table, backend=backend))


def hausdorff_bruteforce(a: np.ndarray, b: np.ndarray) -> float:
    """Reference implementation (for tests): full distance matrix."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2))
    return float(max(d.min(axis=1).max(), d.min(axis=0).max()))


class ErrorStats:
    """Accumulates the figures above over chunks of frames.

    ``hausdorff``: False or None (no Hausdorff distance), True, or a :func:`neighbour_table` (the distance
    with that table's bound).  ``parts``: {name: (first vertex, end vertex)} whose RMSE is accumulated too
    (:meth:`part_results`).  ``stretch``: (edges (E, 2), reference lengths (E,)) to accumulate
    :data:`STRETCH` of the predicted frames too (``result()["stretch"]``)."""

    def __init__(self, hausdorff=None, parts: dict | None = None, backend: str = "auto", stretch=None):
        self.with_hausdorff = hausdorff is not None and hausdorff is not False
        self.table = hausdorff if isinstance(hausdorff, np.ndarray) else None
        self.backend = backend
        self.parts = {k: (int(a), int(b)) for k, (a, b) in (parts or {}).items()}
        self.n = 0            # vertex samples
        self.sum = 0.0        # of |e|
        self.sumsq = 0.0      # of |e|^2
        self.frames = 0
        self.haus_sum = 0.0
        self.frame_ms = []    # per frame: mean over vertices of |e|^2 (the spread of the per-frame error)
        self.part_sumsq = dict.fromkeys(self.parts, 0.0)
        self.stretch = StretchStats(*stretch) if stretch is not None else None

    def add(self, pred: np.ndarray, target: np.ndarray) -> None:
        pred = np.asarray(pred, dtype=np.float64).reshape(-1, *np.shape(target)[-2:])
        target = np.asarray(target, dtype=np.float64).reshape(pred.shape)
        d = pred - target
        e2 = np.einsum("...k,...k->...", d, d)
        self.n += e2.size
        self.sum += float(np.sqrt(e2).sum())
        self.sumsq += float(e2.sum())
        self.frames += pred.shape[0]
        self.frame_ms.extend(float(v) for v in e2.reshape(pred.shape[0], -1).mean(axis=1))
        for name, (a, b) in self.parts.items():
            self.part_sumsq[name] += float(e2[..., a:b].sum())
        if self.with_hausdorff:
            for p, q in zip(pred, target):
                self.haus_sum += hausdorff(p, q, self.table, backend=self.backend)
        if self.stretch is not None:
            self.stretch.add(pred)

    def merge(self, other: "ErrorStats") -> None:
        self.n += other.n
        self.sum += other.sum
        self.sumsq += other.sumsq
        self.frames += other.frames
        self.haus_sum += other.haus_sum
        self.frame_ms.extend(other.frame_ms)
        for name in self.part_sumsq:
            self.part_sumsq[name] += other.part_sumsq.get(name, 0.0)
        if self.stretch is not None and other.stretch is not None:
            self.stretch.merge(other.stretch)

    def result(self) -> dict:
        if self.n == 0:
            return {"frames": 0, "mesh_rmse": None, "mesh_std": None, "mesh_hausdorff": None}
        mean = self.sum / self.n
        var = max(self.sumsq / self.n - mean * mean, 0.0)
        extra = {} if self.stretch is None else {"stretch": self.stretch.result()}
        return {**extra,
            "frames": int(self.frames),
            "mesh_rmse": float(np.sqrt(self.sumsq / self.n)),
            "mesh_std": float(np.sqrt(var)),
            "mesh_hausdorff": float(self.haus_sum / self.frames) if self.with_hausdorff else None,
            "frame_rmse": frame_spread(self.frame_ms),
        }

    def part_results(self) -> dict:
        """{part: {"frames", "mesh_rmse"}}: the RMSE over each part's vertices (None for an empty part)."""
        out = {}
        for name, (a, b) in self.parts.items():
            n = self.frames * (b - a)
            out[name] = {"frames": int(self.frames),
                         "mesh_rmse": float(np.sqrt(self.part_sumsq[name] / n)) if n else None}
        return out


def frame_spread(frame_ms, resamples: int = 400, seed: int = 0) -> dict:
    """The spread of the per-frame error: per-frame RMSE percentiles and their standard deviation, and a
    bootstrap 95 % interval of the group's ``mesh_rmse`` (frames resampled with replacement, seeded).  Frames
    of one sequence are correlated, so the interval is narrower than a fresh capture's spread would be."""
    ms = np.asarray(frame_ms, dtype=np.float64)
    r = np.sqrt(ms)
    out = {"std": float(r.std()), "p10": float(np.percentile(r, 10)), "p50": float(np.percentile(r, 50)),
           "p90": float(np.percentile(r, 90)), "max": float(r.max())}
    if len(ms) > 1:
        idx = np.random.default_rng(seed).integers(0, len(ms), size=(resamples, len(ms)))
        boot = np.sqrt(ms[idx].mean(axis=1))
        out["rmse_ci95"] = [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))]
    return out


# -- texture figures ------------------------------------------------------------------------------------------
#
# Computed on 8-bit RGB textures as values in [0, 1] (value / 255), at the full texture size:
#
# * ``tex_mse``: mean over frames, texels and the three channels of the squared difference;
# * ``tex_psnr``: ``10 log10(1 / tex_mse)`` dB, from the MSE of the whole group of frames (not a mean of
#   per-frame PSNRs);
# * ``tex_ssim``: the standard SSIM of Wang et al. (2004): Gaussian window sigma = 1.5, 11 x 11 (normalised),
#   K1 = 0.01, K2 = 0.03, dynamic range 1, population (not sample) statistics, over the positions where the
#   window fits inside the image ("valid"); computed on each of R, G and B and averaged over the channels,
#   then over the frames.  Equal to ``skimage.metrics.structural_similarity(a, b, channel_axis=2,
#   data_range=1, gaussian_weights=True, sigma=1.5, use_sample_covariance=False)``.

SSIM_SIGMA = 1.5
SSIM_RADIUS = 5
SSIM_K1, SSIM_K2 = 0.01, 0.03


def gaussian_window(sigma: float = SSIM_SIGMA, radius: int = SSIM_RADIUS) -> np.ndarray:
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def _filter_valid(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Separable 'valid' correlation of (..., H, W, C) arrays with the 1-D window ``w`` along H and W."""
    n = len(w)
    H, W = x.shape[-3], x.shape[-2]
    rows = w[0] * x[..., 0:H - n + 1, :, :]
    for i in range(1, n):
        rows = rows + w[i] * x[..., i:H - n + 1 + i, :, :]
    out = w[0] * rows[..., :, 0:W - n + 1, :]
    for i in range(1, n):
        out = out + w[i] * rows[..., :, i:W - n + 1 + i, :]
    return out


def to_unit(rgb8: np.ndarray) -> np.ndarray:
    return np.asarray(rgb8, dtype=np.float32) * np.float32(1.0 / 255.0)


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """SSIM of two (H, W, C) images with values in [0, 1] (mean over the valid window positions and channels)."""
    return float(ssim_map(a, b).mean())


def ssim_map(a: np.ndarray, b: np.ndarray, stats_a=None) -> np.ndarray:
    """The SSIM map (H-10, W-10, C).  ``stats_a``: :func:`ssim_stats` of ``a`` when reused across calls."""
    w = gaussian_window().astype(np.float32)
    a = np.asarray(a, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    if a.shape != b.shape or a.ndim != 3:
        raise ValueError(f"ssim: images of shapes {a.shape} and {b.shape}; expected the same (H, W, C)")
    if min(a.shape[0], a.shape[1]) < 2 * SSIM_RADIUS + 1:
        raise ValueError(f"ssim: images of {a.shape[1]}x{a.shape[0]} are smaller than the 11x11 window")
    mu_a, s_aa = stats_a if stats_a is not None else ssim_stats(a)
    mu_b, s_bb = ssim_stats(b)
    s_ab = _filter_valid(a * b, w) - mu_a * mu_b
    c1, c2 = SSIM_K1 ** 2, SSIM_K2 ** 2
    return ((2 * mu_a * mu_b + c1) * (2 * s_ab + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (s_aa + s_bb + c2))


def ssim_stats(a: np.ndarray):
    """Local means and variances of an image under the SSIM window (to reuse a reference's)."""
    w = gaussian_window().astype(np.float32)
    a = np.asarray(a, dtype=np.float32)
    mu = _filter_valid(a, w)
    return mu, _filter_valid(a * a, w) - mu * mu


def psnr(mse: float) -> float | None:
    if mse is None:
        return None
    return float(10.0 * np.log10(1.0 / max(float(mse), 1e-12)))


class TextureStats:
    """Accumulates tex_mse / tex_psnr / tex_ssim over frames (see the definitions above)."""

    def __init__(self):
        self.frames = 0
        self.sq = 0.0
        self.n = 0
        self.ssim_sum = 0.0

    def add(self, pred: np.ndarray, truth: np.ndarray, truth_stats=None) -> None:
        """One frame: ``pred`` and ``truth`` (H, W, 3) in [0, 1] (float) or uint8."""
        p = to_unit(pred) if np.asarray(pred).dtype == np.uint8 else np.asarray(pred, np.float32)
        t = to_unit(truth) if np.asarray(truth).dtype == np.uint8 else np.asarray(truth, np.float32)
        d = p.astype(np.float64) - t
        self.sq += float((d * d).sum())
        self.n += d.size
        self.ssim_sum += float(ssim_map(t, p, stats_a=truth_stats).mean())
        self.frames += 1

    def merge(self, other: "TextureStats") -> None:
        self.frames += other.frames
        self.sq += other.sq
        self.n += other.n
        self.ssim_sum += other.ssim_sum

    def result(self) -> dict:
        if self.frames == 0:
            return {"tex_mse": None, "tex_psnr": None, "tex_ssim": None}
        mse = self.sq / self.n
        return {"tex_mse": mse, "tex_psnr": psnr(mse), "tex_ssim": self.ssim_sum / self.frames}
