"""The frames of a planned performance: from rows (motion a, frame a, motion b, frame b, weight of b, and where
each side was the frame before) to codes (linear blends, the joint rotations by slerp) and the root (its height
blended, its turn and ground step summed from the two motions' per-frame root motion), rendered in chunks into
float32 outputs, bit-identical whatever the chunk.  numpy only: this runs inside Blender at play time.
"""
from __future__ import annotations

import numpy as np

from ..core.errors import Deep4DError
from ..rig import quat
from . import graph as mg

RENDER_CHUNK = 16384            # output frames rendered at a time (float64 intermediates stay ~40 MB)


def _yaw(q: np.ndarray) -> np.ndarray:
    return 2.0 * np.arctan2(q[..., 3], q[..., 0])


def quat_slice(graph: mg.MotionGraph) -> slice:
    q0, qn = (int(x) for x in graph.model.get("quaternions", [0, 0]))
    return slice(q0, q0 + qn)


class Tracks:
    """The captured motions' codes and root motion, indexed by motion number."""

    def __init__(self, codes, positions, rotations, quats: slice):
        self.codes = [np.asarray(c, dtype=np.float64) for c in codes]
        self.pos = [np.asarray(p, dtype=np.float64) for p in positions]
        self.yaw = [np.unwrap(_yaw(np.asarray(r, dtype=np.float64))) for r in rotations]
        self.quats = quats

    @classmethod
    def for_graph(cls, graph: mg.MotionGraph, tracks: dict) -> "Tracks":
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


def render(tr: Tracks, sources: np.ndarray, chunk: int | None = None, progress=None):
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


def _render_codes(tr: Tracks, sources: np.ndarray) -> np.ndarray:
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


def _render_root(tr: Tracks, sources: np.ndarray, carry: dict, *, first: bool):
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


def _height(tr: Tracks, sources: np.ndarray) -> np.ndarray:
    a, b = sources[:, 0].astype(np.int64), sources[:, 2].astype(np.int64)
    w = sources[:, 4]
    return (1.0 - w) * _gather(tr.pos, a, sources[:, 1])[:, 2] + w * _gather(tr.pos, b, sources[:, 3])[:, 2]


def _local_step(tr: Tracks, motion, f0, f1) -> np.ndarray:
    """(N, 2) ground-plane root displacement from frame f0 to f1 of each row's motion, in f0's heading."""
    d = _gather(tr.pos, motion, f1)[:, :2] - _gather(tr.pos, motion, f0)[:, :2]
    y = _gather(tr.yaw, motion, f0)
    c, sn = np.cos(y), np.sin(y)
    return np.stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]], axis=1)
