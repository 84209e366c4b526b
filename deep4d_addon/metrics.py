"""Mesh error figures (numpy only): RMSE, spread and Hausdorff distance between decoded and captured meshes.

Definitions (all in metres), for a set of frames with vertices ``P`` (decoded) and ``Q`` (captured), same
vertex order:

* ``mesh_rmse``: ``sqrt(mean over frames and vertices of |p_v - q_v|^2)``;
* ``mesh_std``: the standard deviation of the per-vertex Euclidean errors ``|p_v - q_v|`` over the same set;
* ``mesh_hausdorff``: per frame the symmetric Hausdorff distance between the two vertex sets
  ``max(max_p min_q |p - q|, max_q min_p |p - q|)`` (no correspondence assumed), averaged over the frames.

The Hausdorff distance is exact.  It is found quickly through an upper bound per point: the distance to the
nearest of a few candidate vertices (the vertices nearest to the point's own index on a reference shape);
only points whose bound exceeds the largest exact distance found so far are searched exhaustively (in
chunks, float64), so most frames cost a few milliseconds at 4k vertices.
"""
from __future__ import annotations

import numpy as np


def neighbour_table(reference: np.ndarray, k: int = 8, chunk: int = 1024) -> np.ndarray:
    """(V, k) indices of the k nearest vertices of each vertex on a reference shape (itself included)."""
    ref = np.asarray(reference, dtype=np.float64)
    V = len(ref)
    k = min(k, V)
    sq = np.einsum("ij,ij->i", ref, ref)
    out = np.empty((V, k), dtype=np.int64)
    for s in range(0, V, chunk):
        d = sq[s:s + chunk, None] + sq[None, :] - 2.0 * ref[s:s + chunk] @ ref.T
        part = np.argpartition(d, k - 1, axis=1)[:, :k]
        out[s:s + chunk] = part
    return out


def _exact_nn(points: np.ndarray, cloud: np.ndarray, cloud_sq: np.ndarray) -> np.ndarray:
    d = np.einsum("ij,ij->i", points, points)[:, None] + cloud_sq[None, :] - 2.0 * points @ cloud.T
    return np.sqrt(np.maximum(d.min(axis=1), 0.0))


def directed_hausdorff(a: np.ndarray, b: np.ndarray, table: np.ndarray, chunk: int = 256) -> float:
    """max over points of ``a`` of the distance to the nearest point of ``b`` (exact)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    # Upper bound per point of a: nearest among b's candidate vertices for that index.
    cand = b[table]                                   # (V, k, 3)
    ub = np.sqrt(((cand - a[:, None, :]) ** 2).sum(axis=2).min(axis=1))
    order = np.argsort(-ub)
    b_sq = np.einsum("ij,ij->i", b, b)
    best = 0.0
    for s in range(0, len(order), chunk):
        idx = order[s:s + chunk]
        idx = idx[ub[idx] > best]
        if len(idx) == 0:
            break
        best = max(best, float(_exact_nn(a[idx], b, b_sq).max()))
    return best


def hausdorff(a: np.ndarray, b: np.ndarray, table: np.ndarray) -> float:
    """Symmetric Hausdorff distance between two vertex sets of the same mesh (V, 3)."""
    return max(directed_hausdorff(a, b, table), directed_hausdorff(b, a, table))


def hausdorff_bruteforce(a: np.ndarray, b: np.ndarray) -> float:
    """Reference implementation (for tests): full distance matrix."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2))
    return float(max(d.min(axis=1).max(), d.min(axis=0).max()))


class ErrorStats:
    """Accumulates the figures above over chunks of frames."""

    def __init__(self, table: np.ndarray | None = None):
        self.table = table
        self.n = 0            # vertex samples
        self.sum = 0.0        # of |e|
        self.sumsq = 0.0      # of |e|^2
        self.frames = 0
        self.haus_sum = 0.0
        self.frame_ms = []    # per frame: mean over vertices of |e|^2 (the spread of the per-frame error)

    def add(self, pred: np.ndarray, target: np.ndarray) -> None:
        pred = np.asarray(pred, dtype=np.float64).reshape(-1, *np.shape(target)[-2:])
        target = np.asarray(target, dtype=np.float64).reshape(pred.shape)
        e = np.sqrt(((pred - target) ** 2).sum(axis=-1))
        self.n += e.size
        self.sum += float(e.sum())
        self.sumsq += float((e ** 2).sum())
        self.frames += pred.shape[0]
        self.frame_ms.extend(float(v) for v in (e ** 2).reshape(pred.shape[0], -1).mean(axis=1))
        if self.table is not None:
            for p, q in zip(pred, target):
                self.haus_sum += hausdorff(p, q, self.table)

    def merge(self, other: "ErrorStats") -> None:
        self.n += other.n
        self.sum += other.sum
        self.sumsq += other.sumsq
        self.frames += other.frames
        self.haus_sum += other.haus_sum
        self.frame_ms.extend(other.frame_ms)

    def result(self) -> dict:
        if self.n == 0:
            return {"frames": 0, "mesh_rmse": None, "mesh_std": None, "mesh_hausdorff": None}
        mean = self.sum / self.n
        var = max(self.sumsq / self.n - mean * mean, 0.0)
        return {
            "frames": int(self.frames),
            "mesh_rmse": float(np.sqrt(self.sumsq / self.n)),
            "mesh_std": float(np.sqrt(var)),
            "mesh_hausdorff": float(self.haus_sum / self.frames) if self.table is not None else None,
            "frame_rmse": frame_spread(self.frame_ms),
        }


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


NEAR_DUPLICATE_M = 1e-3      # a test frame whose nearest training pose is closer than this is a near-duplicate


def nearest_poses(query: np.ndarray, pool: np.ndarray, chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """For each pose of ``query`` (N, J, 3), the nearest of ``pool`` (M, J, 3): (indices (N,), distances (N,))
    where the distance is the RMS over joints of the Euclidean joint distance (metres)."""
    q = np.asarray(query, dtype=np.float64).reshape(len(query), -1)
    p = np.asarray(pool, dtype=np.float64).reshape(len(pool), -1)
    J = max(q.shape[1] // 3, 1)
    psq = np.einsum("ij,ij->i", p, p)
    idx = np.empty(len(q), dtype=np.int64)
    dist = np.empty(len(q))
    for s in range(0, len(q), chunk):
        qs = q[s:s + chunk]
        d = np.einsum("ij,ij->i", qs, qs)[:, None] + psq[None, :] - 2.0 * qs @ p.T
        i = np.argmin(d, axis=1)
        idx[s:s + chunk] = i
        # Exact for the chosen one (the Gram form loses precision at small distances).
        dist[s:s + chunk] = np.sqrt(((qs - p[i]) ** 2).sum(axis=1) / J)
    return idx, dist


def near_duplicates(query_poses, pool_poses, query_meshes=None, pool_meshes=None,
                    threshold: float = NEAR_DUPLICATE_M) -> dict:
    """How close held-out frames are to training frames: for each query frame the nearest pool frame by pose
    (root-frame joint positions, :func:`nearest_poses`), its pose distance and (meshes given: (N, V, 3)
    root-frame vertices) the mesh RMSE between the two frames.  ``near_duplicates``: the query frames within
    ``threshold`` (a replayed loop, or a capture sampled faster than its motion changes)."""
    if len(query_poses) == 0 or len(pool_poses) == 0:
        return {"frames": int(len(query_poses)), "near_duplicates": 0, "threshold_m": threshold}
    idx, dist = nearest_poses(query_poses, pool_poses)
    out = {"frames": int(len(dist)), "near_duplicates": int((dist < threshold).sum()), "threshold_m": threshold,
           "nearest_pose_distance_m": {"min": float(dist.min()), "p50": float(np.median(dist)),
                                       "max": float(dist.max())}}
    if query_meshes is not None and pool_meshes is not None:
        m = np.array([rmse(np.asarray(pool_meshes[j]).reshape(-1, 3), np.asarray(query_meshes[i]).reshape(-1, 3))
                      for i, j in enumerate(idx)])
        out["nearest_mesh_rmse_m"] = {"min": float(m.min()), "p50": float(np.median(m)), "max": float(m.max())}
    return out


def duplicate_warning(report: dict, what: str = "test") -> str | None:
    """One sentence when ``report`` (:func:`near_duplicates`) found near-duplicates, else None."""
    n = int(report.get("near_duplicates", 0))
    if not n:
        return None
    return (f"{n} of {report['frames']} {what} frames have a training frame within "
            f"{1000 * report['threshold_m']:g} mm (RMS joint distance): the capture repeats its motion (a "
            "replayed loop?), so the figures on those frames measure recall, not generalisation; hold out a "
            "whole sequence or a whole cycle (--split sequence, or a capture without the repeat)")


def rmse(pred: np.ndarray, target: np.ndarray) -> float:
    """sqrt of the mean squared Euclidean vertex error."""
    d = np.asarray(pred, dtype=np.float64) - np.asarray(target, dtype=np.float64)
    return float(np.sqrt((d ** 2).sum(axis=-1).mean()))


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
