"""Deep4D motion graphs (the paper's section 4): which captured frames can follow which, and performances
planned through them.  numpy only at play time; the build uses scipy where it is installed.

Modules
-------
``similarity``  frame-to-frame dissimilarity of every pair of captured frames, from the decoded meshes and
                textures (eq. 6-9).
``build``       candidate transitions, their DTW blend windows and costs (eq. 10-11), the digraph pruned to
                the union of all-pairs shortest-path trees, loops; :func:`build.build_graph`.
``graph``       :class:`graph.MotionGraph`, its dict / JSON / ID-property form and its checks.
``plan``        performances: requests, least-cost paths to requested motions, the frames laid out;
                :func:`plan.performance`.
``render``      a planned performance's codes (latent blending, eq. 5) and root motion, frame by frame.
``shortest``    Dijkstra, the one implementation the build's pruning and the planner share.
``parametric``  two cyclic motions (a walk and a run) blended by a speed parameter, aligned by DTW.
``picture``     the graph and the similarity matrix drawn as PNG pictures (matplotlib, imported only there).

Nodes, edges, timing
--------------------
Every captured frame ``(sequence, frame)`` may be played, but only the *core* frames of a sequence are
graph nodes: frames ``[b_min - 1, T - b_min]`` (a transition's blend needs ``b_min`` frames of the motion it
leaves after its start and of the motion it enters before its end; frames outside the core are played
inside blends or as the lead-in of a performance that starts at frame 0).  Edges:

* natural: ``(A, i) -> (A, i + 1)`` inside the core, duration 1 frame, cost ``alpha / fps``;
* transition ``(A, u) -> (B, v)``: ``L`` output frames ``k = 0 .. L - 1`` blend ``A[u + a_k]`` into
  ``B[v - lb + 1 + b_k]`` with weight ``w_k = k / (L - 1)`` along a monotone DTW warp ``(a_k, b_k)`` from
  ``(0, 0)`` to ``(la - 1, lb - 1)``; output frame 0 is ``A[u]`` and frame ``L - 1`` is ``B[v]``, so the
  edge lasts ``L - 1`` frames and the performance goes on at ``B[v + 1]``.  Cost
  ``D'(u, v) = D(u, v) + alpha * (L - 1) / fps`` with ``D`` the mean frame dissimilarity along the warp.
  The paper's ``min[alpha (v - u), ...]`` within a sequence is the chain of natural edges.

The dict form (what ``graph`` writes as JSON and what a character stores as the ID property
``deep4d_graph``; only strings, numbers, lists of numbers and dicts, so it survives ID properties):

    {"format": "deep4d-motion-graph", "version": 1,
     "model": {"digest": str, "code_dim": int, "latent_dim": int, "quaternions": [start, count], "fps": f},
     "settings": {"theta", "alpha", "b_min_s", "b_max_s", "b_min", "b_max", "appearance_size", "candidates"},
     "sequences": [{"name", "frames", "core_start", "core_end", "loop": edge index or -1}, ...],
     "transitions": {"source_sequence": [int], "source_frame": [int], "target_sequence": [int],
                     "target_frame": [int], "la": [int], "lb": [int], "frames": [int] (L),
                     "cost": [float] (D'), "dissimilarity": [float] (D), "warp_start": [int],
                     "warp": [int] (all warps' steps concatenated: 0 both advance, 1 A only, 2 B only)},
     "stats": {"nodes", "edges", "transitions", "candidates", "build_seconds", "strongly_connected", ...},
     "parametric": [{"slow", "fast" (motion indices), "slow_start", "slow_period", "fast_start", "fast_period",
                     "slow_length", "fast_length" (m of root path a cycle), "slow_speed", "fast_speed" (m/s),
                     "dissimilarity" (mean along the warp), "unaligned" (mean over the two cycles' frames),
                     "warp": [int] (steps from both cycles' first frame to one period on)}]}

``parametric`` is optional (graphs without it have no speed blends).
"""
from __future__ import annotations

FORMAT = "deep4d-motion-graph"
VERSION = 1
ID_PROPERTY = "deep4d_graph"        # a character's stored graph
