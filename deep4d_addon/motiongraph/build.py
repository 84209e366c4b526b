"""Build a motion graph from a trained model (the paper's eq. 10-11 and its pruning).

1. Decode every captured frame and compute the frame dissimilarity ``S`` (``similarity``).
2. Candidate transitions.  The exact cost of a transition needs a dynamic-time-warping search over its blend
   windows, far too slow for every pair of 2,000 frames; so a cheap pre-cost is computed for every pair of
   nodes first (the mean of ``S`` along a straight, unwarped blend of ``b_min``, middle and ``b_max``
   frames, plus ``alpha`` times its duration, through cumulative sums along the diagonals), and the
   candidates are its local minima (no cheaper pair within ``b_min`` frames on either motion) for every
   ordered pair of motions, plus, for every ordered pair of motions (a motion and itself included), the best
   transition out of the first motion's last node and the best one into the second motion's first node.
   Those make the candidate digraph strongly connected: every node plays on to its motion's last node, which
   reaches every motion's first node, from which every node of it is played.  ``candidates="all"`` takes
   every pair instead (small captures, tests: the pruned graph then keeps the full digraph's costs).
   Transitions inside one motion go back at least ``b_min`` frames (loops); forward, playing on is the
   paper's ``alpha (v - u)`` and is the chain of natural edges.
3. DTW for every candidate, vectorised over the candidates: the blend leaves A at node u and reaches B's node
   v; the window on B (``lb`` frames, ending at v) takes four lengths from ``b_min`` to ``b_max`` and the
   window on A (``la`` frames from u) any length in that range; the warp is the least-sum monotone path and
   the transition's cost is ``D + alpha * duration`` with ``D`` the mean of ``S`` along it (duration
   ``L - 1`` frames, ``L`` the path's length, in seconds), minimised over the window lengths.
4. The digraph of natural edges (``alpha / fps`` a frame) and candidates, pruned to the union of the
   shortest-path trees rooted at every node (all-pairs Dijkstra: scipy's where installed, else a heap).  Its
   shortest-path costs are those of the candidate digraph.  All natural edges are kept (the captured frames
   play in order), and every motion keeps its cheapest loop: the cheapest transition back into itself.
5. The warps of the kept transitions (backtracked), stored with the graph.
"""
from __future__ import annotations

import heapq
import time

import numpy as np

from ..core.errors import Deep4DError
from . import graph as mg
from .parametric import find_pairs
from .similarity import decode_frames, dissimilarity

DEFAULTS = dict(theta=0.5, alpha=0.5, b_min_s=1.0 / 3.0, b_max_s=2.0, appearance_size=16, candidates="auto")
AUTO_ALL_NODES = 160          # "auto": every pair below this many nodes, local minima above
LB_STEPS = 4                  # window lengths tried on the motion entered


def blend_lengths(fps: float, b_min_s: float, b_max_s: float) -> tuple[int, int]:
    if not (b_min_s > 0 and b_max_s >= b_min_s):
        raise Deep4DError(f"blend windows: need 0 < b_min <= b_max seconds, got {b_min_s} and {b_max_s}")
    b_min = max(2, int(round(b_min_s * fps)))
    return b_min, max(b_min, int(round(b_max_s * fps)))


def cores(frames: list[dict], b_min: int) -> list[tuple[int, int]]:
    out = []
    for f in frames:
        T = len(f["codes"])
        lo, hi = b_min - 1, T - b_min
        if hi - lo < 1:
            raise Deep4DError(f"motion {f['name']!r} has {T} frames: blends of at least {b_min} frames into and "
                              f"out of it need {2 * b_min} or more; lower the shortest blend (b_min) or leave "
                              "the motion out")
        out.append((lo, hi))
    return out


# -- candidates ---------------------------------------------------------------------------------------------
def _min_filter(M: np.ndarray, r: int) -> np.ndarray:
    """Minimum over a (2r+1) square around every cell (inf outside)."""
    out = M.copy()
    for axis in (0, 1):
        src = out.copy()
        for s in range(1, r + 1):
            a = np.full_like(src, np.inf)
            b = np.full_like(src, np.inf)
            if axis == 0:
                a[s:] = src[:-s]
                b[:-s] = src[s:]
            else:
                a[:, s:] = src[:, :-s]
                b[:, :-s] = src[:, s:]
            np.minimum(out, a, out=out)
            np.minimum(out, b, out=out)
    return out


def precost(S_ab: np.ndarray, core_a, core_b, lengths, alpha_frame: float, same: bool, b_min: int) -> np.ndarray:
    """(nodes of A, nodes of B) straight-blend cost (inf where no blend fits or it is not a transition)."""
    Ta, Tb = S_ab.shape
    P = np.zeros((Ta + 1, Tb + 1))
    P[1:, 1:] = S_ab
    P = _diag_cumsum(P)
    u = np.arange(core_a[0], core_a[1] + 1)[:, None]
    v = np.arange(core_b[0], core_b[1] + 1)[None, :]
    best = np.full((u.shape[0], v.shape[1]), np.inf)
    for L in lengths:
        ok = (u + L <= Ta) & (v - L + 1 >= 0)
        uu, vv = np.broadcast_arrays(u, v)
        s = np.where(ok, P[np.minimum(uu + L, Ta), vv + 1] - P[uu, np.maximum(vv - L + 1, 0)], np.inf)
        np.minimum(best, s / L + alpha_frame * (L - 1), out=best)
    if same:
        best[v > u - b_min] = np.inf
    return best


def _diag_cumsum(P: np.ndarray) -> np.ndarray:
    """P[i, j] += P[i-1, j-1] cumulatively (P's first row and column are zero)."""
    out = P.copy()
    for i in range(1, out.shape[0]):
        out[i, 1:] += out[i - 1, :-1]
    return out


def candidates(S, frames, core, offsets, b_min, b_max, alpha_frame, mode: str) -> list[tuple]:
    """[(A, u, B, v)] candidate transitions."""
    lengths = sorted({b_min, (b_min + b_max) // 2, b_max})
    out = set()
    for A, fa in enumerate(frames):
        for B, fb in enumerate(frames):
            sa, sb = offsets[A], offsets[B]
            S_ab = S[sa:sa + len(fa["codes"]), sb:sb + len(fb["codes"])]
            M = precost(S_ab, core[A], core[B], lengths, alpha_frame, A == B, b_min)
            finite = np.isfinite(M)
            if not finite.any():
                continue
            if mode == "all":
                iu, iv = np.nonzero(finite)
            else:
                iu, iv = np.nonzero(finite & (M <= _min_filter(M, b_min)))
            pick = [(int(a), int(b)) for a, b in zip(iu, iv)]
            row, col = M[-1], M[:, 0]                  # out of A's last node, into B's first node
            if np.isfinite(row).any():
                pick.append((M.shape[0] - 1, int(np.argmin(row))))
            if np.isfinite(col).any():
                pick.append((int(np.argmin(col)), 0))
            out.update((A, a + core[A][0], B, b + core[B][0]) for a, b in pick)
    return sorted(out)


# -- DTW -------------------------------------------------------------------------------------------------
def dtw_costs(S, cands, frames, offsets, b_min, b_max, alpha_frame):
    """Per candidate: (cost, mean dissimilarity, la, lb, L), vectorised over the candidates."""
    C = len(cands)
    c = np.array(cands, dtype=np.int64).reshape(-1, 4)
    T = np.array([len(f["codes"]) for f in frames])
    off = np.array(offsets)
    ga, u, gb, v = off[c[:, 0]], c[:, 1], off[c[:, 2]], c[:, 3]
    la_max = np.minimum(b_max, T[c[:, 0]] - u)
    best = np.full(C, np.inf)
    res = np.zeros((C, 5))
    lbs = np.unique(np.linspace(b_min, b_max, LB_STEPS).round().astype(int))
    rows_n = int(la_max.max()) if C else 0
    for lb in lbs:
        valid = v - lb + 1 >= 0
        if not valid.any():
            continue
        col0 = gb + np.maximum(v - lb + 1, 0)
        D = np.full((C, lb), np.inf)
        N = np.zeros((C, lb))
        for i in range(rows_n):
            live = valid & (i < la_max)
            if not live.any():
                break
            cost = S[(ga + u + np.minimum(i, la_max - 1))[:, None], col0[:, None] + np.arange(lb)[None, :]]
            cost[~live] = np.inf
            Dn = np.empty_like(D)
            Nn = np.empty_like(N)
            for j in range(lb):
                if i == 0 and j == 0:
                    Dn[:, 0], Nn[:, 0] = cost[:, 0], 1.0
                    continue
                opts = []
                if i > 0 and j > 0:
                    opts.append((D[:, j - 1], N[:, j - 1]))
                if i > 0:
                    opts.append((D[:, j], N[:, j]))
                if j > 0:
                    opts.append((Dn[:, j - 1], Nn[:, j - 1]))
                dv = np.stack([o[0] for o in opts])
                k = np.argmin(dv, axis=0)
                Dn[:, j] = cost[:, j] + dv[k, np.arange(C)]
                Nn[:, j] = np.stack([o[1] for o in opts])[k, np.arange(C)] + 1.0
            D, N = Dn, Nn
            if i + 1 >= b_min:
                mean = D[:, -1] / N[:, -1]
                total = mean + alpha_frame * (N[:, -1] - 1)
                better = live & (total < best)
                best[better] = total[better]
                res[better] = np.stack([total, mean, np.full(C, i + 1), np.full(C, lb), N[:, -1]], axis=1)[better]
    return res


def dtw_path(cost: np.ndarray) -> np.ndarray:
    """The least-sum monotone path through ``cost`` (la, lb) from (0, 0) to its far corner, as steps."""
    la, lb = cost.shape
    D = np.full((la, lb), np.inf)
    step = np.zeros((la, lb), np.int8)
    D[0, 0] = cost[0, 0]
    for i in range(la):
        for j in range(lb):
            if i == 0 and j == 0:
                continue
            best, s = np.inf, 0
            if i > 0 and j > 0 and D[i - 1, j - 1] <= best:
                best, s = D[i - 1, j - 1], 0
            if i > 0 and D[i - 1, j] < best:
                best, s = D[i - 1, j], mg.STEP_A
            if j > 0 and D[i, j - 1] < best:
                best, s = D[i, j - 1], mg.STEP_B
            D[i, j] = cost[i, j] + best
            step[i, j] = s
    out = []
    i, j = la - 1, lb - 1
    while i or j:
        s = int(step[i, j])
        out.append(s)
        i, j = (i - 1, j - 1) if s == 0 else ((i - 1, j) if s == mg.STEP_A else (i, j - 1))
    return np.array(out[::-1], dtype=np.int64)


# -- pruning ---------------------------------------------------------------------------------------------
def shortest_path_edges(n: int, src: np.ndarray, dst: np.ndarray, cost: np.ndarray):
    """All-pairs shortest paths of a digraph: (edges on some shortest-path tree (bool per edge), dist (n, n))."""
    key = src * n + dst
    try:
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import dijkstra
    except ImportError:
        dist, pred = _dijkstra_all(n, src, dst, cost)
    else:
        # Costs are positive; a zero would vanish from the sparse matrix.
        G = csr_matrix((np.maximum(cost, 1e-12), (src, dst)), shape=(n, n))
        dist, pred = dijkstra(G, directed=True, return_predecessors=True)
    p = pred.reshape(-1)
    t = np.tile(np.arange(n), n)
    used = np.unique(p[p >= 0].astype(np.int64) * n + t[p >= 0])
    return np.isin(key, used), dist


def _dijkstra_all(n, src, dst, cost):
    adj = [[] for _ in range(n)]
    for a, b, w in zip(src.tolist(), dst.tolist(), cost.tolist()):
        adj[a].append((b, w))
    dist = np.full((n, n), np.inf)
    pred = np.full((n, n), -9999, np.int64)
    for s in range(n):
        d = dist[s]
        d[s] = 0.0
        heap = [(0.0, s)]
        while heap:
            du, a = heapq.heappop(heap)
            if du > d[a]:
                continue
            for b, w in adj[a]:
                nd = du + w
                if nd < d[b]:
                    d[b] = nd
                    pred[s, b] = a
                    heapq.heappush(heap, (nd, b))
    return dist, pred


# -- the whole build ---------------------------------------------------------------------------------------
def build_graph(model, *, theta=None, alpha=None, b_min_s=None, b_max_s=None, appearance_size=None,
                candidates_mode=None, progress=None, frames=None) -> tuple[mg.MotionGraph, np.ndarray]:
    """The motion graph of a model folder (a path or a ModelFolder) and the similarity matrix it used."""
    from ..model.modelfile import ModelFolder
    t0 = time.perf_counter()
    if not hasattr(model, "file"):
        model = ModelFolder.open(model)
    o = {k: (v if v is not None else DEFAULTS[k]) for k, v in dict(
        theta=theta, alpha=alpha, b_min_s=b_min_s, b_max_s=b_max_s, appearance_size=appearance_size,
        candidates=candidates_mode).items()}
    if not o["alpha"] > 0:
        raise Deep4DError(f"alpha must be a positive number, got {o['alpha']}")
    fps = float(model.manifest["capture"].get("fps") or 30.0)
    b_min, b_max = blend_lengths(fps, o["b_min_s"], o["b_max_s"])
    alpha_frame = o["alpha"] / fps
    frames = frames or decode_frames(model, appearance_size=int(o["appearance_size"]), progress=progress)
    core = cores(frames, b_min)
    lengths = [len(f["codes"]) for f in frames]
    offsets = list(np.cumsum([0] + lengths[:-1]))
    S, sim_info = dissimilarity(frames, o["theta"], progress=progress)
    node_count = sum(hi - lo + 1 for lo, hi in core)
    mode = o["candidates"]
    if mode == "auto":
        mode = "all" if node_count <= AUTO_ALL_NODES else "minima"
    if mode not in ("all", "minima"):
        raise Deep4DError(f"candidates must be auto, all or minima, got {mode!r}")
    if progress is not None:
        progress("candidates", 0, 1)
    cands = candidates(S, frames, core, offsets, b_min, b_max, alpha_frame, mode)
    if progress is not None:
        progress("transitions", 0, 1)
    res = dtw_costs(S, cands, frames, offsets, b_min, b_max, alpha_frame)
    keep_c = np.isfinite(res[:, 0]) & (res[:, 4] >= 2)
    cands = [c for c, k in zip(cands, keep_c) if k]
    res = res[keep_c]
    if progress is not None:
        progress("transitions", 1, 1)
    # Nodes: core frames, numbered motion by motion.
    node0 = np.cumsum([0] + [hi - lo + 1 for lo, hi in core])

    def node(s, f):
        return node0[s] + f - core[s][0]
    nat_src = np.concatenate([np.arange(node0[s], node0[s + 1] - 1) for s in range(len(core))])
    src = np.concatenate([nat_src, [node(c[0], c[1]) for c in cands]]).astype(np.int64)
    dst = np.concatenate([nat_src + 1, [node(c[2], c[3]) for c in cands]]).astype(np.int64)
    smooth = Smoothness(model, frames, offsets, S, b_max, alpha_frame)
    alive = np.ones(len(cands), bool)
    fitted = {}                      # candidate -> (la, lb, steps, mean, cost) or None (no smooth blend)
    rounds = 0
    while True:                      # prune, check the kept blends, drop or lengthen, until nothing changes
        rounds += 1
        if progress is not None:
            progress("pruning", rounds, 0)
        live = np.nonzero(alive)[0]
        cost = np.concatenate([np.full(len(nat_src), alpha_frame), res[live, 0]])
        idx = np.concatenate([np.arange(len(nat_src)), len(nat_src) + live])
        used, dist = shortest_path_edges(int(node0[-1]), src[idx], dst[idx], cost)
        kept = live[used[len(nat_src):]]
        loops = [_cheapest_loop(s, cands, res, alive) for s in range(len(frames))]
        todo = [k for k in list(kept) + [k for k in loops if k >= 0] if k not in fitted]
        if not todo:
            break
        for n, k in enumerate(todo):
            if progress is not None and n % 64 == 0:
                progress("checking blends", len(fitted), len(cands))      # also a cancel point
            fitted[k] = smooth.fit(cands[k], int(res[k, 2]), int(res[k, 3]))
            if fitted[k] is None:
                alive[k] = False
            else:
                res[k, 0], res[k, 1] = fitted[k][4], fitted[k][3]
    kept = sorted(set(kept.tolist()) | {k for k in loops if k >= 0})
    g = _assemble(model, frames, core, cands, fitted, kept, loops, o, fps, b_min, b_max)
    g.parametric = find_pairs(S, frames, offsets, b_min, fps, dtw_path)
    strongly = bool(np.isfinite(dist).all())
    g.stats.update({"nodes": int(node0[-1]), "edges": int(len(nat_src) + len(kept)), "natural_edges":
                    int(len(nat_src)), "transitions": len(kept), "candidates": len(cands),
                    "candidate_mode": mode, "strongly_connected": strongly,
                    "frames": int(sum(lengths)), "motions": len(frames),
                    "loops": sum(1 for k in loops if k >= 0), "similarity": sim_info,
                    "smoothness": smooth.report(fitted, kept), "pruning_rounds": rounds,
                    "parametric": [f"{frames[q['slow']]['name']} {q['slow_speed']:.2f} m/s + "
                                   f"{frames[q['fast']]['name']} {q['fast_speed']:.2f} m/s" for q in g.parametric],
                    "build_seconds": round(time.perf_counter() - t0, 3)})
    if len(frames) == 1:
        g.stats["warning"] = (f"one motion ({frames[0]['name']!r}): the graph can only loop it; import more "
                              "motions to transition between them")
    return g, S


def _cheapest_loop(s, cands, res, alive) -> int:
    own = [k for k, c in enumerate(cands) if c[0] == s and c[2] == s and alive[k]]
    return min(own, key=lambda k: res[k, 0]) if own else -1


class Smoothness:
    """Checks a transition's blend exactly, frame by frame: no step of the latent or of the decoded mesh
    (RMS over vertices, root frame) larger than the largest step between consecutive captured frames of its
    two motions.  A blend that fails is lengthened (equal windows, longer and longer up to ``b_max``); one
    that cannot be made smooth is dropped."""

    def __init__(self, model, frames, offsets, S, b_max, alpha_frame):
        from ..model.decoding import ShapeDecoder, to_world
        from . import plan
        self.decoder = ShapeDecoder(model)
        self.plan, self.to_world = plan, to_world
        self.L = int(model.latent_dim)
        pi = model.pose_input
        quats = slice(self.L, self.L + 4 * pi.num_joints) if pi.code_kind == "lbs" else slice(0, 0)
        self.tracks = plan._Tracks([f["codes"] for f in frames], [f["root_position"] for f in frames],
                                   [f["root_rotation"] for f in frames], quats)
        self.frames, self.offsets, self.S, self.b_max, self.alpha_frame = frames, offsets, S, b_max, alpha_frame
        self.bound_mu = [_max_step(f["codes"][:, :self.L]) for f in frames]
        self.bound_v = [_max_step(self._world(f["vertices"], f["root_position"], f["root_rotation"]))
                        for f in frames]
        self.worst = {}

    def _world(self, local, pos, rot) -> np.ndarray:
        out = self.to_world(local, pos, rot)
        return out.reshape(len(local), -1) / np.sqrt(local.shape[1])

    def ratio(self, cand, la, lb, steps) -> float:
        """The transition's largest step against its motions' (latent and world-space mesh, RMS)."""
        A, u, B, v = cand
        cells = mg.warp_cells(steps)
        fa, fb = u + cells[:, 0], v - lb + 1 + cells[:, 1]
        n = len(cells)
        rows = np.zeros((n, 7))
        rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3] = A, fa, B, fb
        rows[:, 4] = np.arange(n) / (n - 1)
        rows[1:, 5], rows[1:, 6] = fa[:-1], fb[:-1]
        rows[0, 5], rows[0, 6] = fa[0], fb[0]
        codes, pos, rot = self.plan._render(self.tracks, rows)
        verts = self._world(self.decoder.decode(codes), pos, rot)
        r_mu = _max_step(codes[:, :self.L]) / max(self.bound_mu[A], self.bound_mu[B], 1e-12)
        r_v = _max_step(verts) / max(self.bound_v[A], self.bound_v[B], 1e-12)
        return max(r_mu, r_v)

    def fit(self, cand, la, lb):
        A, u, B, v = cand
        ga, gb = self.offsets[A] + u, self.offsets[B] + v - lb + 1
        tries = [(la, lb)]
        longest = min(self.b_max, len(self.frames[A]["codes"]) - u, v + 1)
        L = max(la, lb)
        while L < longest:
            L = min(longest, L + max(2, L // 3))
            tries.append((L, L))
        for la, lb in tries:
            ga, gb = self.offsets[A] + u, self.offsets[B] + v - lb + 1
            sub = self.S[ga:ga + la, gb:gb + lb]
            steps = dtw_path(sub)
            r = self.ratio(cand, la, lb, steps)
            if r <= 1.0:
                mean = float(sub[tuple(mg.warp_cells(steps).T)].mean())
                self.worst[cand] = r
                return la, lb, steps, mean, mean + self.alpha_frame * len(steps)
        return None

    def report(self, fitted, kept) -> dict:
        ratios = [self.worst[c] for c in self.worst]
        return {"max_step_ratio": round(max(ratios), 4) if ratios else None,
                "dropped": int(sum(1 for f in fitted.values() if f is None)), "checked": len(fitted),
                "rule": "every blend step of the latent and of the decoded mesh in world space (RMS over vertices) "
                        "is at most the largest step between consecutive captured frames of its two motions"}


def _max_step(X: np.ndarray) -> float:
    """The largest Euclidean step between consecutive rows."""
    if len(X) < 2:
        return 0.0
    d = np.diff(np.asarray(X, dtype=np.float64).reshape(len(X), -1), axis=0)
    return float(np.sqrt((d * d).sum(axis=1)).max())


def _assemble(model, frames, core, cands, fitted, kept, loops, o, fps, b_min, b_max) -> mg.MotionGraph:
    from ..model import modelfile
    t = {k: [] for k in mg.TRANSITION_INT + mg.TRANSITION_FLOAT + ("warp",)}
    index = {}
    for k in kept:
        A, u, B, v = cands[k]
        la, lb, steps, mean, cost = fitted[k]
        index[k] = len(t["cost"])
        t["warp_start"].append(len(t["warp"]))
        t["warp"].extend(int(s) for s in steps)
        for key, val in (("source_sequence", A), ("source_frame", u), ("target_sequence", B), ("target_frame", v),
                         ("la", la), ("lb", lb), ("frames", len(steps) + 1)):
            t[key].append(int(val))
        t["dissimilarity"].append(mean)
        t["cost"].append(cost)
    seqs = [mg.Sequence(f["name"], len(f["codes"]), lo, hi, index.get(loops[s], -1))
            for s, (f, (lo, hi)) in enumerate(zip(frames, core))]
    pi = model.pose_input
    L = int(model.latent_dim)
    quats = [L, 4 * pi.num_joints] if pi.code_kind == "lbs" else [L, 0]
    meta = {"digest": mg.model_digest(model), "code_dim": int(model.code_dim), "latent_dim": L,
            "quaternions": quats, "fps": float(fps), "path": str(model.path), "format": modelfile.FORMAT}
    settings = {"theta": float(o["theta"]), "alpha": float(o["alpha"]), "b_min_s": float(o["b_min_s"]),
                "b_max_s": float(o["b_max_s"]), "b_min": int(b_min), "b_max": int(b_max),
                "appearance_size": int(o["appearance_size"]), "candidates": str(o["candidates"])}
    arrays = {k: np.asarray(t[k], dtype=np.float64 if k in mg.TRANSITION_FLOAT else np.int64) for k in t}
    return mg.MotionGraph(meta, settings, seqs, arrays, {})
