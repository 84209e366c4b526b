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

from ..core import checks
from ..rig import quat
from ..core.errors import Deep4DError
from . import graph as mg, parametric


class Request(NamedTuple):
    frame: int
    motion: str
    speed: float | None = None      # m/s: the motion's parametric blend at this speed (None: as captured)


def parse_request(text: str) -> Request:
    """``FRAME:MOTION`` or ``FRAME:MOTION@SPEED`` (m/s; the CLI's ``--request``)."""
    frame, sep, motion = str(text).partition(":")
    if not sep or not motion:
        raise Deep4DError(f"request {text!r}: give FRAME:MOTION, e.g. 40:run, or FRAME:MOTION@SPEED, e.g. "
                          "40:walk@1.6")
    try:
        f = int(frame)
    except ValueError:
        raise Deep4DError(f"request {text!r}: {frame!r} is not a whole frame number") from None
    motion, at, speed = motion.partition("@")
    if not at:
        return Request(f, motion)
    problem = checks.number_problem(speed, positive=True, text=True)
    if problem:
        raise Deep4DError(f"request {text!r}: the speed {problem}, got {speed!r}")
    return Request(f, motion, float(speed))


def check_requests(graph: mg.MotionGraph, requests, frames: int | None = None, *, shown_offset: int = 0) -> list:
    """The requests as :class:`Request`, checked: known motions, a finite positive speed, frames inside the
    performance, in order and one per frame.  Messages name a request's frame plus ``shown_offset`` (a scene
    frame in Blender, where performance frame 0 is the Start Frame)."""
    out = []
    names = graph.sequence_names
    for n, r in enumerate(requests):
        r = Request(int(r[0]), str(r[1]), None if len(r) < 3 or r[2] is None else r[2])
        where = f"request {n + 1} (frame {r.frame + shown_offset}: {_what(r)})"
        if r.speed is not None:
            problem = checks.number_problem(r.speed, positive=True)
            if problem:
                raise Deep4DError(f"{where}: the speed {problem}, got {r.speed!r}")
            r = r._replace(speed=float(r.speed))
        if r.motion not in names:
            raise Deep4DError(f"{where}: no motion {r.motion!r} in the motion graph (it has {', '.join(names)})")
        if r.speed is not None:
            pair = _pair_for(graph, graph.index(r.motion), r.speed)
            if pair is None:
                have = ", ".join(f"{names[q['slow']]} + {names[q['fast']]}" for q in graph.parametric) or "none"
                raise Deep4DError(f"{where}: {r.motion!r} has no parametric blend to set its speed (the graph's "
                                  f"blends: {have})")
            try:
                parametric.Blend(graph.parametric[pair], graph.fps).beta_for(r.speed)
            except Deep4DError as e:
                raise Deep4DError(f"{where}: {e}") from None
        if r.frame < 0 or (frames is not None and r.frame >= frames):
            raise Deep4DError(f"{where}: the frame lies outside the performance's frames {shown_offset}-"
                              f"{shown_offset + (frames or 1) - 1}")
        if out and r.frame < out[-1].frame:
            raise Deep4DError(f"{where} comes after request {n} (frame {out[-1].frame + shown_offset}); give "
                              "requests in frame order")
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
        # Dijkstra ends only on finite weights of at least 0 (read_graph / from_dict refuse others; this is for
        # a graph made in code): a negative one on a cycle made it push onto its heap forever.
        if not (np.isfinite(self.alpha_frame) and self.alpha_frame > 0) or \
                not (np.isfinite(self.cost).all() and (self.cost >= 0).all()):
            raise Deep4DError("the motion graph has a negative or non-finite alpha or transition cost; build the "
                              "motion graph again")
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



MAX_FRAMES = 2_000_000          # the longest performance planned (18.5 hours at 30 fps; the issue asks >= 10^6)
RENDER_CHUNK = 16384            # output frames rendered at a time (float64 intermediates stay ~40 MB)
CANCEL_EVERY = 4096             # planned frames between two cancel points


def check_frames(frames, what: str = "a performance") -> int:
    """``frames`` as an int from 1 to :data:`MAX_FRAMES`, else a Deep4DError: checked from the request alone,
    before any work (a performance of 10^9 frames grew until it was killed)."""
    problem = checks.number_problem(frames, integer=True, minimum=1)
    if problem:
        raise Deep4DError(f"{what} needs a whole number of frames of at least 1, got {frames!r}")
    n = int(frames)
    if n > MAX_FRAMES:
        raise Deep4DError(f"{what} of {n:,} frames is past the limit of {MAX_FRAMES:,} frames; plan it in parts")
    return n


def performance(graph: mg.MotionGraph, tracks: dict, requests, frames: int, *, start_motion: str | None = None,
                planner: Planner | None = None, progress=None) -> Performance:
    """The latent track of ``frames`` frames planned from ``requests`` (see the module docstring).

    Memory stays bounded beyond the output itself: each planned frame is 7 float64 in one buffer, runs of
    natural frames are laid out at once, and the codes are rendered :data:`RENDER_CHUNK` frames at a time into
    the float32 output.  Every loop has a cancel point (:func:`..cancel.check_active`)."""
    from ..core import cancel
    frames = check_frames(frames)
    reqs = check_requests(graph, requests, frames)
    tr = _Tracks.for_graph(graph, tracks)           # a mismatched bake is refused before the planning
    p = _Performer(graph, planner or Planner(graph), graph.index(start_motion) if start_motion else 0)
    r_next = 0
    next_check = CANCEL_EVERY
    while len(p.sources) < frames:
        t = len(p.sources) - 1           # the output frame just emitted
        while r_next < len(reqs) and reqs[r_next].frame <= t and p.can_plan():
            p.request(reqs[r_next], t)
            r_next += 1
        # Rows that may be laid out before the next request must be looked at (it is taken once row
        # ``frame`` exists), and never past the end.
        until = min(frames, reqs[r_next].frame + 1) if r_next < len(reqs) else frames
        p.step(t, room=max(1, until - len(p.sources)))
        if len(p.sources) >= next_check:
            cancel.check_active(at=f"planning frame {len(p.sources)}")
            if progress is not None:
                progress("plan", min(len(p.sources), frames), frames)
            next_check = len(p.sources) + CANCEL_EVERY
    sources = p.sources.array(frames)
    codes, pos, rot = _render(tr, sources, progress=progress)
    return Performance(codes, pos, rot, sources[:, :5], p.segments, p.resolved, p.warnings, p.plan_ms)


class _Rows:
    """The planned frames, (a, fa, b, fb, w, fa_prev, fb_prev) each, as float64 in one growing buffer (a list
    of tuples took ~250 bytes a frame)."""

    WIDTH = 7

    def __init__(self, first):
        from array import array
        self._buf = array("d", first)

    def append(self, row) -> None:
        self._buf.extend(row)

    def extend_rows(self, rows: np.ndarray) -> None:
        self._buf.frombytes(np.ascontiguousarray(rows, dtype=np.float64).tobytes())

    def __len__(self) -> int:
        return len(self._buf) // self.WIDTH

    def array(self, n: int) -> np.ndarray:
        return np.frombuffer(self._buf, dtype=np.float64).reshape(-1, self.WIDTH)[:n]


class _Performer:
    """The character's state while a performance is laid out, one output frame at a time: on a captured
    frame (motion ``s``, frame ``f``), following ``plan``, or in a parametric blend (``param``)."""

    def __init__(self, graph, planner, s: int):
        self.g, self.planner, self.seqs = graph, planner, graph.sequences
        self.s, self.f = s, 0
        self.plan = []
        self.pending = None               # (index in resolved, request) not reached yet
        self.param = None                 # in a blend: dict(pair, blend, tau, beta, target, leave)
        self.want = None                  # a speed asked for, to enter once in one of its motions
        self.after_blend = None           # (motion, request entry) to plan for once a blend is left
        self.sources = _Rows((s, 0, s, 0, 0.0, 0, 0))
        self.segments, self.warnings, self.plan_ms, self.resolved = [], [], [], []
        self.blends = [parametric.Blend(q, graph.fps) for q in graph.parametric]

    def node(self):
        s, f = self.s, self.f
        return (s, f) if self.seqs[s].core_start <= f <= self.seqs[s].core_end else None

    def can_plan(self) -> bool:
        return self.node() is not None or self.param is not None

    # -- requests ---------------------------------------------------------------------------------------
    def request(self, r: Request, t: int) -> None:
        last = self.resolved[-1] if self.resolved else None
        if self.pending is not None:
            self.warnings.append(f"request at frame {r.frame} ({_what(r)}) came before the character reached "
                                 f"{_what(self.pending[1])} (requested at frame {self.pending[1].frame}); planned "
                                 f"again from frame {t}")
            last["reached"] = None
        elif last is not None and last["reached"] is not None and last["reached"] > r.frame:
            self.warnings.append(f"request at frame {r.frame} ({_what(r)}) came while the character was still "
                                 f"going to {last['motion']} (reached at frame {last['reached']}); carried out "
                                 f"from frame {t}")
        t0 = time.perf_counter()
        entry = {"frame": r.frame, "motion": r.motion, "planned_at": t, "reached": None, "cost": 0.0}
        if r.speed is not None:
            entry["speed"] = float(r.speed)
        self.resolved.append(entry)
        self.pending = (len(self.resolved) - 1, r)
        target = self.g.index(r.motion)
        pair = _pair_for(self.g, target, r.speed) if r.speed is not None else None
        self.want = None
        if self.param is not None:
            same = pair is not None and pair == self.param["pair"]
            if same:
                self.param.update(target=self.blends[pair].beta_for(r.speed), leave=None)
            else:                         # leave the blend on the side nearest the motion asked for
                q = self.g.parametric[self.param["pair"]]
                self.param.update(target=1.0 if target == q["fast"] else 0.0,
                                  leave="fast" if target == q["fast"] else "slow")
                self.after_blend = (target, entry)          # planned once the blend is left
                if pair is not None:
                    self.want = (pair, self.blends[pair].beta_for(r.speed))
        else:
            if pair is not None:
                self.want = (pair, self.blends[pair].beta_for(r.speed))
            self.plan_to(target, entry)
        self.plan_ms.append(round(1000 * (time.perf_counter() - t0), 3))
        self.check_reached()

    def plan_to(self, target: int, entry: dict) -> None:
        if self.s == target:
            self.plan = []
        else:
            self.plan, cost = self.planner.path(self.node(), lambda x, target=target: x[0] == target)
            entry["cost"] = round(float(cost), 6)

    def check_reached(self) -> None:
        if self.pending is None:
            return
        k, r = self.pending
        if r.speed is None:
            done = self.param is None and self.s == self.g.index(r.motion)
        else:
            done = self.param is not None and self.want is None and self.param["leave"] is None and \
                abs(self.param["beta"] - self.param["target"]) < 1e-9
        if done:
            self.resolved[k]["reached"] = len(self.sources) - 1
            self.pending = None

    # -- one more frame ---------------------------------------------------------------------------------
    def step(self, t: int, room: int = 1) -> None:
        """Lay out the next frame, or up to ``room`` frames of a run of natural frames."""
        if self.param is not None:
            self.blend_step(t)
        elif self.want is not None and not self.plan and self.enter_blend():
            self.blend_step(t)
        elif room > 1 and self.natural_run(t, room):
            pass
        else:
            self.graph_step(t)
        self.check_reached()

    def natural_run(self, t: int, room: int) -> bool:
        """Up to ``room`` natural frames at once where nothing can happen in between: no plan, no blend to
        enter or leave, before the motion's last node (where the idle loop decides).  False: none laid out."""
        s, f = self.s, self.f
        seq = self.seqs[s]
        if self.plan or self.want is not None or self.after_blend is not None or f >= seq.core_end:
            return False
        n = min(room, seq.core_end - f)
        if n < 2:
            return False
        fr = np.arange(f + 1, f + 1 + n, dtype=np.float64)
        rows = np.empty((n, 7))
        rows[:, 0] = rows[:, 2] = s
        rows[:, 1] = rows[:, 3] = fr
        rows[:, 4] = 0.0
        rows[:, 5] = rows[:, 6] = fr - 1
        self.sources.extend_rows(rows)
        self.f = f + n
        _segment(self.segments, "natural", t + 1, seq.name, n)
        return True

    def graph_step(self, t: int) -> None:
        s, f, seqs = self.s, self.f, self.seqs
        node = self.node()
        if self.after_blend is not None and node is not None:      # a request that came during a blend
            self.plan_to(*self.after_blend)
            self.after_blend = None
        if not self.plan and node is not None and f == seqs[s].core_end:       # idle: loop the motion
            loop = seqs[s].loop
            if loop >= 0 and int(self.g.transitions["source_frame"][loop]) == f:
                self.plan = [("transition", loop)]
            else:
                self.plan, _ = self.planner.path(node, lambda x, s=s: x == (s, seqs[s].core_start) or
                                                 (x[0] == s and x[1] < f - self.g.settings.get("b_min", 2)))
        kind, what = self.plan.pop(0) if self.plan else ("natural", (s, f + 1))
        if kind == "natural":
            if f + 1 >= seqs[s].frames:
                raise Deep4DError(f"motion {seqs[s].name!r} ended at frame {f} with nowhere to go; build the "
                                  "motion graph again")
            self.f = f + 1
            self.sources.append((s, self.f, s, self.f, 0.0, f, f))
            _segment(self.segments, "natural", t + 1, seqs[s].name)
        else:
            b, v, added = _transition(self.g, what, self.sources)
            self.segments.append({"kind": "transition", "start": t + 1, "frames": added, "edge": int(what),
                                  "from": seqs[s].name, "from_frame": int(f), "to": seqs[b].name,
                                  "to_frame": int(v)})
            self.s, self.f = b, v

    def enter_blend(self) -> bool:
        """Start the parametric blend asked for if the character is in one of its motions, inside its cycle."""
        pair, target = self.want
        q = self.g.parametric[pair]
        side = "slow" if self.s == q["slow"] else ("fast" if self.s == q["fast"] else None)
        if side is None:
            return False
        tau = self.blends[pair].phase_of(side, self.f)
        if tau is None:
            return False
        self.param = dict(pair=pair, tau=tau, beta=0.0 if side == "slow" else 1.0, target=target, leave=None)
        self.want = None
        return True

    def blend_step(self, t: int) -> None:
        P = self.param
        blend = self.blends[P["pair"]]
        q = self.g.parametric[P["pair"]]
        ramp = 1.0 / max(2.0, self.g.fps)          # beta moves by at most this a frame (a second end to end)
        P["beta"] += float(np.clip(P["target"] - P["beta"], -ramp, ramp))
        before = blend.at(P["tau"])
        tau = blend.advance(P["tau"], P["beta"])
        if tau >= 1.0:
            tau -= 1.0
            before = blend.at(P["tau"] - 1.0)
        P["tau"] = tau
        a, b = blend.at(tau)
        self.sources.append((q["slow"], a, q["fast"], b, P["beta"], before[0], before[1]))
        _segment(self.segments, "blend", t + 1, f"{self.seqs[q['slow']].name}+{self.seqs[q['fast']].name}")
        if P["leave"] is not None and abs(P["beta"] - P["target"]) < 1e-9:
            side = P["leave"]
            self.s = q[side]
            self.f = int(round(a if side == "slow" else b))
            self.param = None


def _what(r: Request) -> str:
    if r.speed is None:
        return r.motion
    return f"{r.motion} at {r.speed:g} m/s" if isinstance(r.speed, float) else f"{r.motion} at {r.speed!r} m/s"


def _pair_for(graph, motion: int, speed: float | None = None):
    """The stored parametric pair of a motion whose speeds hold ``speed`` (else its first pair), or None."""
    mine = [k for k, q in enumerate(graph.parametric) if motion in (q["slow"], q["fast"])]
    for k in mine:
        q = graph.parametric[k]
        if speed is not None and q["slow_speed"] * 0.999 <= speed <= q["fast_speed"] * 1.001:
            return k
    return mine[0] if mine else None


def _segment(segments, kind, start, motion, n: int = 1):
    if segments and segments[-1]["kind"] == kind and segments[-1].get("motion") == motion and \
            segments[-1]["start"] + segments[-1]["frames"] == start:
        segments[-1]["frames"] += n
    else:
        segments.append({"kind": kind, "start": start, "frames": n, "motion": motion})


def _transition(graph, e, sources):
    """Append transition ``e``'s frames after its first (the node already shown); return (motion, frame) where
    it lands and how many frames were added."""
    t = graph.transitions
    a, u = int(t["source_sequence"][e]), int(t["source_frame"][e])
    b, v, lb = int(t["target_sequence"][e]), int(t["target_frame"][e]), int(t["lb"][e])
    cells = mg.warp_cells(graph.warp(e))
    fa, fb = u + cells[:, 0], v - lb + 1 + cells[:, 1]
    L = len(cells)
    for k in range(1, L):
        sources.append((a, int(fa[k]), b, int(fb[k]), k / (L - 1), int(fa[k - 1]), int(fb[k - 1])))
    return b, v, L - 1


def _gather(arrays: list, motion: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Row t: ``arrays[motion[t]]`` at ``frame[t]``, linearly between frames where it is fractional (a
    parametric blend plays motions at fractional frames)."""
    out = np.empty((len(motion),) + arrays[0].shape[1:])
    frame = np.asarray(frame, dtype=np.float64)
    for m in np.unique(motion):
        rows = motion == m
        arr, x = arrays[int(m)], frame[rows]
        i0 = np.clip(np.floor(x).astype(np.int64), 0, len(arr) - 1)
        t = np.clip(x - i0, 0.0, 1.0)
        if not t.any():
            out[rows] = arr[i0]
            continue
        i1 = np.minimum(i0 + 1, len(arr) - 1)
        t = t.reshape((-1,) + (1,) * (arr.ndim - 1))
        out[rows] = (1.0 - t) * arr[i0] + t * arr[i1]
    return out


def _render(tr: _Tracks, sources: np.ndarray, chunk: int | None = None, progress=None):
    """Codes and root of every output frame; ``sources`` rows are (a, fa, b, fb, w, fa_prev, fb_prev): the
    frames of both sides and where each side was on the frame before.  Rendered ``chunk`` rows at a time into
    the float32 outputs; the running sums of turn and ground step are carried from one chunk to the next, so
    the result is the same to the bit whatever the chunk."""
    from ..core import cancel
    chunk = chunk or RENDER_CHUNK
    N = len(sources)
    codes = np.empty((N, tr.codes[0].shape[1]), np.float32)
    pos = np.empty((N, 3), np.float32)
    rot = np.zeros((N, 4), np.float32)
    a0 = sources[:1, 0].astype(np.int64)
    yaw0 = float(_gather(tr.yaw, a0, sources[:1, 1])[0])
    xy0 = _gather(tr.pos, a0, sources[:1, 1])[0, :2]
    carry = dict(turn=0.0, step=np.zeros(2), heading=yaw0, yaw0=yaw0)
    for i0 in range(0, N, chunk):
        i1 = min(N, i0 + chunk)
        rows = sources[i0:i1]
        codes[i0:i1] = _render_codes(tr, rows)
        yaw, xy = _render_root(tr, rows, carry, first=i0 == 0)
        pos[i0:i1, :2] = xy0 + xy
        pos[i0:i1, 2] = _height(tr, rows)
        yaw = yaw0 + yaw
        rot[i0:i1, 0] = np.cos(0.5 * yaw)
        rot[i0:i1, 3] = np.sin(0.5 * yaw)
        cancel.check_active(at=f"rendering frame {i1}")
        if progress is not None:
            progress("render", i1, N)
    return codes, pos, rot


def _render_codes(tr: _Tracks, sources: np.ndarray) -> np.ndarray:
    """The codes of the rows: side a's where the weight is 0 (natural frames, most of a performance), else
    the blend of both sides (linear, the joint rotations by slerp)."""
    a, fa, w = sources[:, 0].astype(np.int64), sources[:, 1], sources[:, 4]
    codes = _gather(tr.codes, a, fa)
    rows = np.flatnonzero(w != 0.0)
    if len(rows):
        wb = w[rows]
        za = codes[rows]
        zb = _gather(tr.codes, sources[rows, 2].astype(np.int64), sources[rows, 3])
        z = (1.0 - wb)[:, None] * za + wb[:, None] * zb
        q = tr.quats
        if q.stop > q.start:
            n = len(rows)
            qa, qb = za[:, q].reshape(n, -1, 4), zb[:, q].reshape(n, -1, 4)
            z[:, q] = quat.slerp(qa, qb, np.broadcast_to(wb[:, None], qa.shape[:2])).reshape(n, -1)
        codes[rows] = z
    return codes


def _render_root(tr: _Tracks, sources: np.ndarray, carry: dict, *, first: bool):
    """One chunk's running turn (to add to the first heading) and ground step (to add to the first position),
    ``carry`` holding the sums, the first heading and the heading the chunk starts from (updated).  The first row of the
    performance turns and moves by nothing."""
    a, b = sources[:, 0].astype(np.int64), sources[:, 2].astype(np.int64)
    fa, fb, w, pa, pb = (sources[:, k] for k in (1, 3, 4, 5, 6))
    turn = (1.0 - w) * (_gather(tr.yaw, a, fa) - _gather(tr.yaw, a, pa)) + \
        w * (_gather(tr.yaw, b, fb) - _gather(tr.yaw, b, pb))
    d = (1.0 - w)[:, None] * _local_step(tr, a, pa, fa) + w[:, None] * _local_step(tr, b, pb, fb)
    if first:
        turn[0] = 0.0
    cum = np.cumsum(np.concatenate([[carry["turn"]], turn]))[1:]
    yaw = carry["yaw0"] + cum
    before = np.concatenate([[carry["heading"]], yaw[:-1]])  # each step turns by the heading it starts from
    c, sn = np.cos(before), np.sin(before)
    step = np.stack([c * d[:, 0] - sn * d[:, 1], sn * d[:, 0] + c * d[:, 1]], axis=1)
    if first:
        step[0] = 0.0
    xy = np.cumsum(np.concatenate([carry["step"][None], step]), axis=0)[1:]
    carry.update(turn=float(cum[-1]), step=xy[-1].copy(), heading=float(yaw[-1]))
    return cum, xy


def _height(tr: _Tracks, sources: np.ndarray) -> np.ndarray:
    a, b = sources[:, 0].astype(np.int64), sources[:, 2].astype(np.int64)
    w = sources[:, 4]
    return (1.0 - w) * _gather(tr.pos, a, sources[:, 1])[:, 2] + w * _gather(tr.pos, b, sources[:, 3])[:, 2]


def _local_step(tr: _Tracks, motion, f0, f1) -> np.ndarray:
    """(N, 2) ground-plane root displacement from frame f0 to f1 of each row's motion, in f0's heading."""
    d = _gather(tr.pos, motion, f1)[:, :2] - _gather(tr.pos, motion, f0)[:, :2]
    y = _gather(tr.yaw, motion, f0)
    c, sn = np.cos(y), np.sin(y)
    return np.stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]], axis=1)
