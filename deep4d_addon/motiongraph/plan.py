"""Performances through a motion graph: motion requests -> a per-frame latent track (numpy only: this runs
inside Blender at play time).

A performance starts at frame 0 of ``start_motion`` and plays it.  At a request (frame F, motion M) the
least-cost path from where the character is (the node it stands on at F, or the end of the transition it
is in) to any node of M is planned with Dijkstra over the stored graph; the character follows it, waiting on
natural edges for the cheapest transition point, and then plays M.  Without a request it loops the motion it
is in: at the motion's last node it takes the motion's loop (or, for a motion without one, the cheapest way
back to its first node).  A later request replaces a plan not yet finished (``warnings`` says so).

Transition frames blend the two motions' codes with the weight ``w = k / (L - 1)`` along the warp (the
paper's eq. 5): the latent and the pose positions linearly, the pose's joint rotations as normalised
quaternions on the same hemisphere.  The root moves by the blend of the two motions' per-frame root motion
(ground-plane displacement and turn in the heading frame), so it never jumps, and its height is the blend of
the two heights.  A performance with no request plays its motion's captured root exactly.
"""
from __future__ import annotations

import heapq
import time
from typing import NamedTuple

import numpy as np

from .. import quat
from ..errors import Deep4DError
from . import graph as mg


class Request(NamedTuple):
    frame: int
    motion: str


def parse_request(text: str) -> Request:
    """``FRAME:MOTION`` (the CLI's ``--request``)."""
    frame, sep, motion = str(text).partition(":")
    if not sep or not motion:
        raise Deep4DError(f"request {text!r}: give FRAME:MOTION, e.g. 40:run")
    try:
        f = int(frame)
    except ValueError:
        raise Deep4DError(f"request {text!r}: {frame!r} is not a whole frame number") from None
    return Request(f, motion)


def check_requests(graph: mg.MotionGraph, requests, frames: int | None = None) -> list:
    """The requests as :class:`Request`, checked: known motions, frames inside the performance, in order and
    one per frame."""
    out = []
    names = graph.sequence_names
    for n, r in enumerate(requests):
        r = Request(int(r[0]), str(r[1]))
        where = f"request {n + 1} (frame {r.frame}: {r.motion})"
        if r.motion not in names:
            raise Deep4DError(f"{where}: no motion {r.motion!r} in the motion graph (it has {', '.join(names)})")
        if r.frame < 0 or (frames is not None and r.frame >= frames):
            raise Deep4DError(f"{where}: the frame lies outside the performance's frames 0-{(frames or 1) - 1}")
        if out and r.frame < out[-1].frame:
            raise Deep4DError(f"{where} comes after request {n} (frame {out[-1].frame}); give requests in frame "
                              "order")
        if out and r.frame == out[-1].frame:
            raise Deep4DError(f"{where}: request {n} is on the same frame; one request a frame")
        out.append(r)
    return out


class Performance(NamedTuple):
    codes: np.ndarray            # (N, D) float32
    root_position: np.ndarray    # (N, 3) float32
    root_rotation: np.ndarray    # (N, 4) float32, w x y z
    sources: np.ndarray          # (N, 5) float64: motion a, frame a, motion b, frame b, weight of b
    segments: list
    requests: list
    warnings: list
    plan_ms: list                # milliseconds each planning took

    @property
    def frames(self) -> int:
        return len(self.codes)


class Planner:
    """Dijkstra over a motion graph's nodes (core frames) with natural edges and transitions."""

    def __init__(self, graph: mg.MotionGraph):
        self.graph = graph
        self.out = graph.out_edges()
        self.alpha_frame = graph.alpha / graph.fps
        self.cost = graph.transitions["cost"]
        self.target = list(zip(graph.transitions["target_sequence"].tolist(),
                               graph.transitions["target_frame"].tolist()))
        self.duration = (graph.transitions["frames"] - 1).tolist()

    def path(self, start: tuple, goal) -> list:
        """Least-cost moves from node ``start`` to the first node satisfying ``goal(node)``, each
        ``("natural", node)`` or ``("transition", e)``, and their cost.  Raises if no node can be reached."""
        seqs = self.graph.sequences
        dist = {start: 0.0}
        back = {}
        heap = [(0.0, 0, start)]
        tie = 1
        while heap:
            d, _, x = heapq.heappop(heap)
            if d > dist.get(x, np.inf):
                continue
            if goal(x) and x != start:
                return self._moves(back, start, x), d
            s, f = x
            nexts = []
            if f < seqs[s].core_end:
                nexts.append(((s, f + 1), self.alpha_frame, None))
            for e in self.out.get(x, ()):
                nexts.append((self.target[e], float(self.cost[e]), e))
            for y, w, e in nexts:
                nd = d + w
                if nd < dist.get(y, np.inf):
                    dist[y] = nd
                    back[y] = (x, e)
                    heapq.heappush(heap, (nd, tie, y))
                    tie += 1
        raise Deep4DError(f"the motion graph has no path from {seqs[start[0]].name!r} frame {start[1]}; build the "
                          "motion graph again")

    @staticmethod
    def _moves(back, start, x) -> list:
        moves = []
        while x != start:
            prev, e = back[x]
            moves.append(("natural", x) if e is None else ("transition", e))
            x = prev
        return moves[::-1]


def _yaw(q: np.ndarray) -> np.ndarray:
    return 2.0 * np.arctan2(q[..., 3], q[..., 0])


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def blend_codes(za: np.ndarray, zb: np.ndarray, w: float, quats: slice) -> np.ndarray:
    """The code ``w`` of the way from ``za`` to ``zb``: linear, the joint rotations (``quats``, w x y z each)
    by slerp."""
    if w == 0.0:
        return za
    z = (1.0 - w) * za + w * zb
    if quats.stop > quats.start:
        qa = za[quats].reshape(-1, 4)
        qb = zb[quats].reshape(-1, 4)
        z[quats] = quat.slerp(qa, qb, w).reshape(-1)
    return z


def quat_slice(graph: mg.MotionGraph) -> slice:
    q0, qn = (int(x) for x in graph.model.get("quaternions", [0, 0]))
    return slice(q0, q0 + qn)


class _Tracks:
    """The captured motions' codes and root motion, indexed by motion number."""

    def __init__(self, codes, positions, rotations, quats: slice):
        self.codes = [np.asarray(c, dtype=np.float64) for c in codes]
        self.pos = [np.asarray(p, dtype=np.float64) for p in positions]
        self.yaw = [np.unwrap(_yaw(np.asarray(r, dtype=np.float64))) for r in rotations]
        self.quats = quats

    @classmethod
    def for_graph(cls, graph: mg.MotionGraph, tracks: dict) -> "_Tracks":
        arrays = []
        for s in graph.sequences:
            if s.name not in tracks:
                raise Deep4DError(f"no baked codes for motion {s.name!r}, which the motion graph has; load the "
                                  "model again")
            codes, pos, rot = (np.asarray(a) for a in tracks[s.name][:3])
            if len(codes) != s.frames or codes.shape[1:] != (int(graph.model["code_dim"]),):
                raise Deep4DError(f"motion {s.name!r}: {len(codes)} baked codes of {codes.shape[1:]} values, the "
                                  f"motion graph was built for {s.frames} of ({graph.model['code_dim']},); build "
                                  "the motion graph again")
            arrays.append((codes, pos, rot))
        return cls(*zip(*arrays), quat_slice(graph))

    def blend(self, a, fa, b, fb, w) -> np.ndarray:
        return blend_codes(self.codes[a][fa], self.codes[b][fb], w, self.quats)



def performance(graph: mg.MotionGraph, tracks: dict, requests, frames: int, *, start_motion: str | None = None,
                planner: Planner | None = None) -> Performance:
    """The latent track of ``frames`` frames planned from ``requests`` (see the module docstring)."""
    frames = int(frames)
    if frames < 1:
        raise Deep4DError(f"a performance needs at least one frame, got {frames}")
    reqs = check_requests(graph, requests, frames)
    planner = planner or Planner(graph)
    tr = _Tracks.for_graph(graph, tracks)
    seqs = graph.sequences
    s = graph.index(start_motion) if start_motion else 0
    sources = []                       # per output frame: (a, fa, b, fb, w)
    segments, warnings, plan_ms, resolved = [], [], [], []
    f = 0                               # the frame of motion s the character is on
    plan = []                           # moves still to make
    pending = None                      # the request being carried out: (index, request)
    r_next = 0
    sources.append((s, 0, s, 0, 0.0, 0, 0))
    while len(sources) < frames:
        t = len(sources) - 1             # the output frame just emitted: the character stands on (s, f)
        node = (s, f) if seqs[s].core_start <= f <= seqs[s].core_end else None
        while r_next < len(reqs) and reqs[r_next].frame <= t and node is not None:
            r = reqs[r_next]
            if pending is not None:
                warnings.append(f"request at frame {r.frame} ({r.motion}) came before the character reached "
                                f"{pending[1].motion} (requested at frame {pending[1].frame}); planned again from "
                                f"frame {t}")
                resolved[-1]["reached"] = None
            elif resolved and resolved[-1]["reached"] is not None and resolved[-1]["reached"] > r.frame:
                warnings.append(f"request at frame {r.frame} ({r.motion}) came while the character was still "
                                f"going to {resolved[-1]['motion']} (reached at frame {resolved[-1]['reached']}); "
                                f"carried out from frame {t}")
            target = graph.index(r.motion)
            t0 = time.perf_counter()
            if s == target:
                plan = []
                pending = None
                resolved.append({"frame": r.frame, "motion": r.motion, "planned_at": t, "reached": t, "cost": 0.0})
            else:
                plan, cost = planner.path(node, lambda x, target=target: x[0] == target)
                pending = (len(resolved), r)
                resolved.append({"frame": r.frame, "motion": r.motion, "planned_at": t, "reached": None,
                                 "cost": round(float(cost), 6)})
            plan_ms.append(round(1000 * (time.perf_counter() - t0), 3))
            r_next += 1
        if not plan and node is not None and f == seqs[s].core_end:       # idle: loop the motion
            loop = seqs[s].loop
            if loop >= 0 and int(graph.transitions["source_frame"][loop]) == f:
                plan = [("transition", loop)]
            else:
                plan, _ = planner.path(node, lambda x, s=s: x == (s, seqs[s].core_start) or
                                       (x[0] == s and x[1] < f - graph.settings.get("b_min", 2)))
        if plan:
            kind, what = plan.pop(0)
        else:
            kind, what = "natural", (s, f + 1)
        if kind == "natural":
            if f + 1 >= seqs[s].frames:
                raise Deep4DError(f"motion {seqs[s].name!r} ended at frame {f} with nowhere to go; build the "
                                  "motion graph again")
            f += 1
            sources.append((s, f, s, f, 0.0, f - 1, f - 1))
            _segment(segments, "natural", t + 1, seqs[s].name)
        else:
            e = what
            b, v, added = _transition(graph, e, sources)
            segments.append({"kind": "transition", "start": t + 1, "frames": added, "edge": int(e),
                             "from": seqs[s].name, "from_frame": int(f), "to": seqs[b].name, "to_frame": int(v)})
            s, f = b, v
        if pending is not None and s == graph.index(pending[1].motion):
            resolved[pending[0]]["reached"] = len(sources) - 1
            pending = None
    sources = np.array(sources[:frames], dtype=np.float64)
    codes, pos, rot = _render(tr, sources)
    return Performance(codes, pos, rot, sources[:, :5].copy(), segments, resolved, warnings, plan_ms)


def _segment(segments, kind, start, motion):
    if segments and segments[-1]["kind"] == kind and segments[-1].get("motion") == motion and \
            segments[-1]["start"] + segments[-1]["frames"] == start:
        segments[-1]["frames"] += 1
    else:
        segments.append({"kind": kind, "start": start, "frames": 1, "motion": motion})


def _transition(graph, e, sources):
    """Append transition ``e``'s frames after its first (the node already shown); return (motion, frame) where
    it lands and how many frames were added."""
    t = graph.transitions
    a, u = int(t["source_sequence"][e]), int(t["source_frame"][e])
    b, v, lb = int(t["target_sequence"][e]), int(t["target_frame"][e]), int(t["lb"][e])
    steps = graph.warp(e)
    L = len(steps) + 1
    fa, fb = u, v - lb + 1
    for k, st in enumerate(steps, start=1):
        pa, pb = fa, fb
        fa += st != mg.STEP_B
        fb += st != mg.STEP_A
        sources.append((a, fa, b, fb, k / (L - 1), pa, pb))
    return b, v, len(steps)


def _gather(arrays: list, motion: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Row t: ``arrays[motion[t]][frame[t]]``."""
    out = np.empty((len(motion),) + arrays[0].shape[1:])
    for m in np.unique(motion):
        rows = motion == m
        out[rows] = arrays[int(m)][frame[rows]]
    return out


def _render(tr: _Tracks, sources: np.ndarray):
    """Codes and root of every output frame; ``sources`` rows are (a, fa, b, fb, w, fa_prev, fb_prev): the
    frames of both sides and where each side was on the frame before."""
    a, fa, b, fb = (sources[:, k].astype(np.int64) for k in range(4))
    w = sources[:, 4]
    pa, pb = sources[:, 5].astype(np.int64), sources[:, 6].astype(np.int64)
    za, zb = _gather(tr.codes, a, fa), _gather(tr.codes, b, fb)
    codes = (1.0 - w)[:, None] * za + w[:, None] * zb
    q = tr.quats
    if q.stop > q.start:
        n = len(w)
        qa, qb = za[:, q].reshape(n, -1, 4), zb[:, q].reshape(n, -1, 4)
        codes[:, q] = quat.slerp(qa, qb, np.broadcast_to(w[:, None], qa.shape[:2])).reshape(n, -1)
    codes[w == 0.0] = za[w == 0.0]
    yaw_a, yaw_b = _gather(tr.yaw, a, fa), _gather(tr.yaw, b, fb)
    turn = (1.0 - w) * (yaw_a - _gather(tr.yaw, a, pa)) + w * (yaw_b - _gather(tr.yaw, b, pb))
    d = (1.0 - w)[:, None] * _local_step(tr, a, pa, fa) + w[:, None] * _local_step(tr, b, pb, fb)
    yaw = _gather(tr.yaw, a[:1], fa[:1])[0] + np.cumsum(np.concatenate([[0.0], turn[1:]]))
    before = np.concatenate([yaw[:1], yaw[:-1]])          # each step turns by the heading it starts from
    c, sn = np.cos(before), np.sin(before)
    step = np.stack([c * d[:, 0] - sn * d[:, 1], sn * d[:, 0] + c * d[:, 1]], axis=1)
    step[0] = 0.0
    pos = np.empty((len(w), 3))
    pos[:, :2] = _gather(tr.pos, a[:1], fa[:1])[0, :2] + np.cumsum(step, axis=0)
    pos[:, 2] = (1.0 - w) * _gather(tr.pos, a, fa)[:, 2] + w * _gather(tr.pos, b, fb)[:, 2]
    rot = np.zeros((len(w), 4), np.float32)
    rot[:, 0] = np.cos(0.5 * yaw)
    rot[:, 3] = np.sin(0.5 * yaw)
    return codes.astype(np.float32), pos.astype(np.float32), rot


def _local_step(tr: _Tracks, motion, f0, f1) -> np.ndarray:
    """(N, 2) ground-plane root displacement from frame f0 to f1 of each row's motion, in f0's heading."""
    d = _gather(tr.pos, motion, f1)[:, :2] - _gather(tr.pos, motion, f0)[:, :2]
    y = _gather(tr.yaw, motion, f0)
    c, sn = np.cos(y), np.sin(y)
    return np.stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]], axis=1)
