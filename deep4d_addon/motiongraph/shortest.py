"""Least-cost paths (Dijkstra) over a digraph given by its neighbours: the one implementation behind the
build's pruning (all-pairs shortest-path trees, where scipy is missing) and the planner's paths to a requested
motion.  numpy-free: this runs inside Blender at play time.

Weights must be finite and at least 0 (the callers check: a negative one on a cycle would push onto the heap
forever).
"""
from __future__ import annotations

import heapq
import math


def dijkstra(start, neighbours, goal=None, *, ties_by_node: bool = False):
    """Least costs from node ``start``; ``neighbours(x)`` gives ``(y, weight, label)`` for each edge out of
    ``x`` (the label names the edge in the result).  With ``goal``, the search stops at the first node other
    than ``start`` taken off the heap for which ``goal(node)`` is true.

    Among equal costs the node pushed first is taken first, or with ``ties_by_node`` the smaller node; a node's
    predecessor changes only on a strictly lower cost.  Returns ``(dist, back, reached)``: ``dist`` {node:
    cost}, ``back`` {node: (predecessor, label)} and the goal node reached (None: no goal, or none reachable)."""
    dist = {start: 0.0}
    back = {}
    heap = [(0.0, start if ties_by_node else 0, start)]
    tie = 1
    while heap:
        d, _, x = heapq.heappop(heap)
        if d > dist.get(x, math.inf):
            continue
        if goal is not None and x != start and goal(x):
            return dist, back, x
        for y, w, label in neighbours(x):
            nd = d + w
            if nd < dist.get(y, math.inf):
                dist[y] = nd
                back[y] = (x, label)
                heapq.heappush(heap, (nd, y if ties_by_node else tie, y))
                tie += 1
    return dist, back, None


def moves(back: dict, start, x) -> list:
    """The labels of the edges from ``start`` to ``x``, in order, from ``back`` of :func:`dijkstra`."""
    out = []
    while x != start:
        x, label = back[x]
        out.append(label)
    return out[::-1]
