"""Parametric motions: two compatible cyclic motions (a walk and a run) blended by a speed parameter
(beyond the paper; its stated future work, cf. Casas et al. 2012, 4D parametric motion graphs).

Found at build time, for every pair of motions that are both cyclic and move:

* a motion's **cycle** is the shortest period P (at least ``b_min`` frames) at which the motion repeats:
  the mean dissimilarity between frames t and t + P, a clear dip against the periods before it;
* its **speed** is the ground-plane path length of the root over one cycle, per second;
* the two cycles are **aligned** by the same DTW warp as transitions (least-sum path through the frame
  dissimilarity from the slow cycle's first frame and the fast motion's frame most like it, to one period
  later on both), and the pair is kept when the mean dissimilarity along that warp is at most 0.8 of its
  mean over every pair of frames of the two cycles: the motions are alike phase by phase, not merely alike
  (on the demo a walk and a run gain 0.63-0.73, a walk and a jump 0.90-0.94).

A blend with weight ``beta`` (0 the slow motion, 1 the fast one) plays the warp at a uniform rate, one
cycle in ``n(beta) = (1 - beta) P_slow + beta P_fast`` frames, the codes of both sides blended by beta (the
joint rotations by slerp) and the root moving by the beta-blend of both sides' motion.  Its speed is
``fps * ((1 - beta) D_slow + beta D_fast) / n(beta)`` (D: each cycle's path length), so a requested speed
gives beta in closed form.
"""
from __future__ import annotations

import numpy as np

from ..core.errors import Deep4DError
from .graph import warp_cells

CYCLE_DIP = 0.35          # a cycle's score is at most this fraction of the largest score at shorter periods
CYCLE_NEAR_BEST = 1.5     # the first dip within this factor of the deepest one (not a multiple of it)
MIN_SPEED = 0.3           # m/s: a motion slower than this does not take part (standing, waving)
MIN_RATIO = 1.2           # the fast motion at least this much faster
START = 2                 # first frame of a cycle at the earliest
ALIGNED_GAIN = 0.8        # a pair's warp at most this fraction of the mean over all pairs of their cycles' frames


def find_cycles(S_aa: np.ndarray, b_min: int) -> list[tuple[int, float]]:
    """The periods (at least ``b_min`` frames) at which a motion repeats, from its own dissimilarity matrix:
    [(period, score)], the clear dips of the mean dissimilarity between frames t and t + period, shortest
    first; empty for a motion that does not repeat."""
    T = len(S_aa)
    if T < 2 * b_min + START + 2:
        return []
    score = np.array([np.mean(np.diagonal(S_aa, p)) for p in range(T - b_min)])
    dips = [p for p in range(b_min, min(len(score) - 1, T - START - 1))
            if score[p] <= score[p - 1] and score[p] <= score[p + 1] and score[p] <= CYCLE_DIP * score[:p].max()]
    return [(int(p), float(score[p])) for p in dips]


def find_cycle(S_aa: np.ndarray, b_min: int):
    """(period, score) of a motion's cycle: the first dip within CYCLE_NEAR_BEST of the deepest (not one of
    its multiples), or None."""
    dips = find_cycles(S_aa, b_min)
    if not dips:
        return None
    best = min(sc for _, sc in dips)
    return next((p, sc) for p, sc in dips if sc <= CYCLE_NEAR_BEST * best)


def cycle_speed(pos: np.ndarray, start: int, period: int, fps: float) -> tuple[float, float]:
    """(path length of the root on the ground over one cycle in metres, speed in m/s)."""
    seg = np.asarray(pos, dtype=np.float64)[start:start + period + 1, :2]
    length = float(np.linalg.norm(np.diff(seg, axis=0), axis=1).sum())
    return length, length * fps / period


def find_pairs(S: np.ndarray, frames: list, offsets: list, b_min: int, fps: float, dtw_path) -> list[dict]:
    """Every compatible (slow, fast) pair of motions (module docstring), as the graph stores them: each
    motion's own cycle (a walk's two steps against a run's two), aligned."""
    info = []
    for k, f in enumerate(frames):
        sl = slice(offsets[k], offsets[k] + len(f["codes"]))
        cycle = find_cycle(S[sl, sl], b_min)
        info.append(None if cycle is None else dict(
            period=cycle[0], speed=cycle_speed(f["root_position"], START, cycle[0], fps)[1]))
    pairs = []
    for a, ca in enumerate(info):
        for b, cb in enumerate(info):
            if a == b or ca is None or cb is None or ca["speed"] < MIN_SPEED or cb["speed"] < ca["speed"] * MIN_RATIO:
                continue
            best = _align(S, frames, offsets, a, b, ca["period"], cb["period"], dtw_path)
            if best is None or best["dissimilarity"] > ALIGNED_GAIN * best["unaligned"]:
                continue
            for side, m in (("slow", a), ("fast", b)):
                best[f"{side}_length"], best[f"{side}_speed"] = cycle_speed(
                    frames[m]["root_position"], best[f"{side}_start"], best[f"{side}_period"], fps)
            pairs.append(best)
    return pairs


def _align(S, frames, offsets, a, b, pa, pb, dtw_path):
    """The warp between motion a's cycle of ``pa`` frames (from START) and b's of ``pb`` frames (from b's frame
    most like a's first), or None where b's cycle does not fit."""
    Ta, Tb = len(frames[a]["codes"]), len(frames[b]["codes"])
    a0 = START
    if a0 + pa >= Ta or START + pb >= Tb:
        return None
    row = S[offsets[a] + a0, offsets[b] + START:offsets[b] + Tb - pb]
    b0 = START + int(np.argmin(row))
    sub = S[offsets[a] + a0:offsets[a] + a0 + pa + 1, offsets[b] + b0:offsets[b] + b0 + pb + 1]
    steps = dtw_path(sub)
    cells = warp_cells(steps)
    return {"slow": a, "fast": b, "slow_start": a0, "slow_period": pa, "fast_start": b0, "fast_period": pb,
            "dissimilarity": float(sub[cells[:, 0], cells[:, 1]].mean()), "unaligned": float(sub.mean()),
            "warp": [int(x) for x in steps]}


class Blend:
    """One stored pair, played: phase ``tau`` in [0, 1) along the warp -> fractional frames of both motions."""

    def __init__(self, pair: dict, fps: float):
        self.p = pair
        self.fps = float(fps)
        cells = warp_cells(pair["warp"]).astype(np.float64)
        self.s = np.linspace(0.0, 1.0, len(cells))
        self.i, self.j = cells[:, 0], cells[:, 1]

    def beta_for(self, speed: float) -> float:
        """The weight whose cycle moves at ``speed`` m/s (Deep4DError outside the two motions' speeds)."""
        p = self.p
        lo, hi = p["slow_speed"], p["fast_speed"]
        if not lo * 0.999 <= speed <= hi * 1.001:
            raise Deep4DError(f"{speed:g} m/s is outside what this pair of motions can blend: {lo:.2f} m/s to "
                              f"{hi:.2f} m/s")
        Pa, Pb, Da, Db = p["slow_period"], p["fast_period"], p["slow_length"], p["fast_length"]
        den = self.fps * (Db - Da) - speed * (Pb - Pa)
        beta = (speed * Pa - self.fps * Da) / den if abs(den) > 1e-12 else 0.0
        return float(np.clip(beta, 0.0, 1.0))

    def speed(self, beta: float) -> float:
        p = self.p
        n = (1 - beta) * p["slow_period"] + beta * p["fast_period"]
        return self.fps * ((1 - beta) * p["slow_length"] + beta * p["fast_length"]) / n

    def frames_per_cycle(self, beta: float) -> float:
        return (1 - beta) * self.p["slow_period"] + beta * self.p["fast_period"]

    def advance(self, tau: float, beta: float) -> float:
        """The phase one output frame after ``tau`` at weight ``beta``: where the blended frame position
        ``(1 - beta) * slow + beta * fast`` has moved on by one frame (at beta 0 the slow motion plays frame
        by frame, at 1 the fast one); may be past 1 (the next cycle)."""
        F = (1.0 - beta) * self.i + beta * self.j + 1e-9 * self.s      # strictly increasing
        x = float(np.interp(tau, self.s, F)) + 1.0
        if x <= F[-1]:
            return float(np.interp(x, F, self.s))
        return 1.0 + float(np.interp(x - F[-1] + F[0], F, self.s))

    def at(self, tau: float) -> tuple[float, float]:
        """Fractional frames (slow, fast) at phase ``tau`` (any real: whole cycles are added)."""
        k, t = divmod(tau, 1.0)
        a = self.p["slow_start"] + np.interp(t, self.s, self.i) + k * self.p["slow_period"]
        b = self.p["fast_start"] + np.interp(t, self.s, self.j) + k * self.p["fast_period"]
        return float(a), float(b)

    def phase_of(self, side: str, frame: float) -> float | None:
        """The phase at which the slow (``side`` "slow") or fast motion is at ``frame`` (of any of its cycles);
        None before its first cycle."""
        start, period = self.p[f"{side}_start"], self.p[f"{side}_period"]
        if frame < start:
            return None
        x = (frame - start) % period           # the motion repeats: a later cycle is played as the first
        axis = self.i if side == "slow" else self.j
        return float(np.interp(x, axis, self.s))
