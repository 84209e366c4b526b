"""The motion graph as data: its dict form (JSON file, a character's ID property), checks and the adjacency
the planner walks.  See the package docstring for what nodes and edges mean."""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import checks
from ..core.errors import Deep4DError
from . import FORMAT, VERSION

TRANSITION_INT = ("source_sequence", "source_frame", "target_sequence", "target_frame", "la", "lb", "frames",
                  "warp_start")
TRANSITION_FLOAT = ("cost", "dissimilarity")
STEP_A, STEP_B = 1, 2            # warp steps: 0 both advance, 1 A only, 2 B only


def warp_cells(steps) -> np.ndarray:
    """The (i, j) cells a warp visits from (0, 0): (steps + 1, 2) int64."""
    steps = np.asarray(steps, dtype=np.int64)
    di = np.concatenate([[0], (steps != STEP_B).astype(np.int64)])
    dj = np.concatenate([[0], (steps != STEP_A).astype(np.int64)])
    return np.stack([np.cumsum(di), np.cumsum(dj)], axis=1)


def model_digest(model) -> str:
    """What a graph was built from: the model's baked codes and its decoders (sha256 over their bytes)."""
    from ..model.checksums import _hash_file
    from ..model.modelfile import ModelFolder
    if not hasattr(model, "file"):
        model = ModelFolder.open(model)
    h = hashlib.sha256()
    keys = ["latents", "decoder"] + (["appearance_decoder"] if model.has_appearance else [])
    for key in keys:
        _hash_file(h, Path(model.file(key)))
    return h.hexdigest()[:32]


@dataclass
class Sequence:
    name: str
    frames: int
    core_start: int
    core_end: int          # inclusive
    loop: int = -1         # index of this motion's loop transition (-1: none)


@dataclass
class MotionGraph:
    model: dict
    settings: dict
    sequences: list
    transitions: dict                      # name -> np.ndarray (see TRANSITION_INT/FLOAT, "warp")
    stats: dict = field(default_factory=dict)
    parametric: list = field(default_factory=list)   # pairs of motions blended by speed (parametric.py)

    # -- the dict form --------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        t = {k: [int(x) for x in self.transitions[k]] for k in TRANSITION_INT + ("warp",)}
        t.update({k: [float(x) for x in self.transitions[k]] for k in TRANSITION_FLOAT})
        return {"format": FORMAT, "version": VERSION, "model": dict(self.model), "settings": dict(self.settings),
                "sequences": [dict(name=s.name, frames=s.frames, core_start=s.core_start, core_end=s.core_end,
                                   loop=s.loop) for s in self.sequences],
                "transitions": t, "stats": dict(self.stats),
                "parametric": [dict(q, warp=[int(x) for x in q["warp"]]) for q in self.parametric]}

    @classmethod
    def from_dict(cls, d, *, where: str = "motion graph") -> "MotionGraph":
        """Check a graph read from JSON or ID properties; a Deep4DError names the field that is wrong."""
        d = _plain(d)
        if not isinstance(d, dict):
            raise Deep4DError(f"{where}: not a motion graph (a table is expected)")
        if d.get("format") != FORMAT:
            raise Deep4DError(f"{where}: format is {d.get('format')!r}, expected {FORMAT!r}")
        if d.get("version") != VERSION:
            raise Deep4DError(f"{where}: version {d.get('version')!r}; this Deep4D reads version {VERSION} "
                              "(build the graph again)")
        for key in ("model", "settings", "transitions"):
            if not isinstance(d.get(key), dict):
                raise Deep4DError(f"{where}: {key!r} is missing or not a table")
        seqs = d.get("sequences")
        if not isinstance(seqs, list) or not seqs:
            raise Deep4DError(f"{where}: 'sequences' is missing or empty")
        sequences = []
        for i, s in enumerate(seqs):
            try:
                seq = Sequence(str(s["name"]), int(s["frames"]), int(s["core_start"]), int(s["core_end"]),
                               int(s.get("loop", -1)))
            except (KeyError, TypeError, ValueError):
                raise Deep4DError(f"{where}: sequences[{i}] lacks name, frames, core_start or core_end") from None
            if not 0 <= seq.core_start <= seq.core_end < seq.frames:
                raise Deep4DError(f"{where}: sequences[{i}] ({seq.name!r}): core frames {seq.core_start}-"
                                  f"{seq.core_end} do not lie inside its {seq.frames} frames")
            sequences.append(seq)
        t = _transitions(d["transitions"], sequences, where)
        g = cls(dict(d["model"]), dict(d["settings"]), sequences, t, dict(d.get("stats") or {}),
                _parametric(d.get("parametric") or [], sequences, where))
        for i, s in enumerate(sequences):
            if s.loop >= g.num_transitions or s.loop < -1:
                raise Deep4DError(f"{where}: sequences[{i}] ({s.name!r}): loop {s.loop} is not a transition")
        if not isinstance(g.model.get("code_dim"), int) or g.model["code_dim"] < 1:
            raise Deep4DError(f"{where}: model.code_dim is missing")
        if not (isinstance(g.fps, float) and math.isfinite(g.fps) and g.fps > 0):
            raise Deep4DError(f"{where}: model.fps is not a positive number")
        _check_settings(g.settings, where)
        _check_quaternions(g.model, where)
        return g

    # -- what the planner reads -----------------------------------------------------------------------
    @property
    def sequence_names(self) -> list:
        return [s.name for s in self.sequences]

    @property
    def model_digest(self) -> str:
        return str(self.model.get("digest", ""))

    @property
    def fps(self) -> float:
        try:
            return float(self.model.get("fps"))
        except (TypeError, ValueError):
            return float("nan")

    @property
    def num_transitions(self) -> int:
        return len(self.transitions["cost"])

    @property
    def alpha(self) -> float:
        return float(self.settings.get("alpha", 1.0))

    def index(self, name: str) -> int:
        for i, s in enumerate(self.sequences):
            if s.name == name:
                return i
        raise Deep4DError(f"no motion {name!r} in the motion graph (it has {', '.join(self.sequence_names)})")

    def warp(self, e: int) -> np.ndarray:
        """The steps of transition ``e`` (0 both advance, 1 A only, 2 B only)."""
        w = self.transitions["warp"]
        start = int(self.transitions["warp_start"][e])
        end = int(self.transitions["warp_start"][e + 1]) if e + 1 < self.num_transitions else len(w)
        return w[start:end]

    def check_model(self, model) -> None:
        """Refuse a graph built for another model (its codes or decoders changed)."""
        digest = model_digest(model)
        if self.model_digest != digest:
            raise Deep4DError("the motion graph was built for another model (or this one was trained again); "
                              "build the motion graph again")

    def out_edges(self):
        """{(seq, frame): [(transition index, ...)]} of every core node with transitions leaving it."""
        t = self.transitions
        out = {}
        for e in range(self.num_transitions):
            out.setdefault((int(t["source_sequence"][e]), int(t["source_frame"][e])), []).append(e)
        return out


# What the planner reads from ``settings``, checked wherever a graph is read (a file or the deep4d_graph ID
# property): a negative alpha or cost made Dijkstra run forever, a text alpha raised deep in the planner.
POSITIVE_SETTINGS = ("alpha", "b_min_s", "b_max_s")
FRAME_SETTINGS = ("b_min", "b_max")


def _check_settings(settings: dict, where: str) -> None:
    """Each planner setting present is a real number (not text, a bool or a list), finite and in its range:
    alpha, b_min_s and b_max_s > 0, theta in [0, 1], b_min and b_max whole frames of at least 1."""
    for key in POSITIVE_SETTINGS + ("theta",) + FRAME_SETTINGS:
        if key not in settings:
            continue
        v = settings[key]
        if key in FRAME_SETTINGS:
            problem = checks.number_problem(v, integer=True, minimum=1)
        elif key == "theta":
            problem = checks.number_problem(v)
            if problem or not 0 <= float(v) <= 1:
                problem = "must be a number from 0 to 1"
        else:
            problem = checks.number_problem(v, positive=True)
        if problem:
            raise Deep4DError(f"{where}: settings.{key} {problem}, got {v!r}")


def _check_quaternions(model: dict, where: str) -> None:
    """``model.quaternions`` [start, count]: whole numbers, count a multiple of 4, inside the code."""
    if "quaternions" not in model:
        return
    q = model["quaternions"]
    dim = model["code_dim"]
    ok = isinstance(q, (list, tuple)) and len(q) == 2 and \
        all(checks.number_problem(x, integer=True, minimum=0) is None for x in q)
    if ok:
        q0, qn = int(q[0]), int(q[1])
        ok = qn % 4 == 0 and q0 + qn <= dim
    if not ok:
        raise Deep4DError(f"{where}: model.quaternions is {q!r}, expected [start, count]: whole numbers, the count "
                          f"a multiple of 4, inside the code's {dim} values")


def _plain(value):
    """ID-property values (IDPropertyGroup, IDPropertyArray) as dicts and lists."""
    if hasattr(value, "to_dict"):
        return value.to_dict()
    if hasattr(value, "keys") and not isinstance(value, dict):
        return {k: _plain(value[k]) for k in value.keys()}
    return value


INT_LIMIT = 2**31 - 1            # the largest frame, count or index a graph field may hold


def _transitions(t: dict, sequences: list, where: str) -> dict:
    out = {}
    n = None
    for key in TRANSITION_INT + TRANSITION_FLOAT + ("warp",):
        value = t.get(key)
        if value is None:
            raise Deep4DError(f"{where}: transitions.{key} is missing")
        try:
            a = np.asarray(list(value), dtype=np.float64)
        except (TypeError, ValueError):
            raise Deep4DError(f"{where}: transitions.{key} holds something other than numbers") from None
        if a.ndim != 1 or not np.isfinite(a).all():
            raise Deep4DError(f"{where}: transitions.{key} is not a list of finite numbers")
        if key in TRANSITION_FLOAT:
            if (a < 0).any():
                e = int(np.argmax(a < 0))
                raise Deep4DError(f"{where}: transition {e}: its {key} is {a[e]!r}, expected a finite number of at "
                                  "least 0")
            out[key] = a
        else:
            if (a != np.round(a)).any():
                raise Deep4DError(f"{where}: transitions.{key} holds numbers that are not whole")
            if (np.abs(a) > INT_LIMIT).any():       # cast as is, 1e20 became -9223372036854775808 in messages
                e = int(np.argmax(np.abs(a) > INT_LIMIT))
                raise Deep4DError(f"{where}: transition {e}: its {key.replace('_', ' ')} is {a[e]:.6g}, out of "
                                  f"range (-{INT_LIMIT:,} to {INT_LIMIT:,})")
            out[key] = a.astype(np.int64)
        if key != "warp":
            if n is not None and len(a) != n:
                raise Deep4DError(f"{where}: transitions.{key} has {len(a)} entries, the others {n}")
            n = len(a)
    S = len(sequences)
    for side in ("source", "target"):
        s, f = out[f"{side}_sequence"], out[f"{side}_frame"]
        if ((s < 0) | (s >= S)).any():
            raise Deep4DError(f"{where}: transitions.{side}_sequence names a sequence the graph lacks")
        core_lo = np.array([q.core_start for q in sequences])[s]
        core_hi = np.array([q.core_end for q in sequences])[s]
        bad = (f < core_lo) | (f > core_hi)
        if bad.any():
            e = int(np.argmax(bad))
            raise Deep4DError(f"{where}: transition {e}: {side} frame {int(f[e])} is not a node of "
                              f"{sequences[int(s[e])].name!r}")
    w, start = out["warp"], out["warp_start"]
    if ((w < 0) | (w > 2)).any() or (np.diff(start) < 0).any() or (len(start) and (start[0] != 0 or
                                                                                   start[-1] > len(w))):
        raise Deep4DError(f"{where}: transitions.warp / warp_start are not valid warps")
    ends = np.append(start[1:], len(w))
    for e in range(n):
        steps = w[start[e]:ends[e]]
        la = 1 + int(np.count_nonzero(steps != STEP_B))
        lb = 1 + int(np.count_nonzero(steps != STEP_A))
        if la != out["la"][e] or lb != out["lb"][e] or len(steps) + 1 != out["frames"][e]:
            raise Deep4DError(f"{where}: transition {e}: its warp does not match la, lb and frames")
        a = sequences[out["source_sequence"][e]]
        if out["source_frame"][e] + la > a.frames or out["target_frame"][e] - lb + 1 < 0:
            raise Deep4DError(f"{where}: transition {e}: its blend window runs past the ends of its motions")
    return out


PAIR_INT = ("slow", "fast", "slow_start", "slow_period", "fast_start", "fast_period")
PAIR_FLOAT = ("slow_length", "fast_length", "slow_speed", "fast_speed", "dissimilarity", "unaligned")


def _parametric(pairs, sequences: list, where: str) -> list:
    """The stored parametric pairs, checked (optional: graphs built before them have none)."""
    out = []
    for k, q in enumerate(pairs):
        at = f"{where}: parametric[{k}]"
        try:
            p = {key: int(q[key]) for key in PAIR_INT}
            p.update({key: float(q[key]) for key in PAIR_FLOAT})
            p["warp"] = [int(x) for x in q["warp"]]
        except (KeyError, TypeError, ValueError):
            raise Deep4DError(f"{at}: lacks {', '.join(PAIR_INT + PAIR_FLOAT)} or warp, or holds a non-number") \
                from None
        for side in ("slow", "fast"):
            if not 0 <= p[side] < len(sequences):
                raise Deep4DError(f"{at}: {side} names a motion the graph lacks")
            seq = sequences[p[side]]
            if p[f"{side}_period"] < 1 or not 2 <= p[f"{side}_start"] <= seq.frames - 1 - p[f"{side}_period"]:
                raise Deep4DError(f"{at}: the {side} cycle does not lie inside {seq.name!r}")
        w = np.asarray(p["warp"])
        if ((w < 0) | (w > 2)).any() or 1 + np.count_nonzero(w != STEP_B) != p["slow_period"] + 1 or \
                1 + np.count_nonzero(w != STEP_A) != p["fast_period"] + 1:
            raise Deep4DError(f"{at}: its warp does not span both cycles")
        if not all(np.isfinite(p[key]) and p[key] > 0 for key in PAIR_FLOAT[:4]):
            raise Deep4DError(f"{at}: lengths and speeds must be positive numbers")
        out.append(p)
    return out


def read_graph(path) -> MotionGraph:
    from ..core.fileio import read_json
    return MotionGraph.from_dict(read_json(path, what="motion graph JSON file", kind="graph"), where=str(path))


def write_graph(path, graph: MotionGraph) -> None:
    from ..core.fileio import write_json_atomic
    write_json_atomic(Path(path), graph.to_dict())
