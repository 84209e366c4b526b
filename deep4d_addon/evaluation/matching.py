"""Which capture eval was given and which of its frames are measured as what: ``capture_match`` (the model's own
capture, the same character with other frames, or another character, refused), the frame groups (the model's
split for the sequences it was trained on, ``novel`` for the rest) and the body parts capture.json names.

The report's keys are described in :mod:`deep4d_addon.evaluation.evaluate`.
"""
from __future__ import annotations

import math

import numpy as np

from ..core.errors import Deep4DError
from ..io.capture import Capture
from ..model.checksums import capture_checksum, sequence_digests
from ..model.modelfile import ModelFolder


def capture_match(model: ModelFolder, capture: Capture) -> dict:
    """The ``capture_match`` section (see the module docstring); refuses another character, and another frame
    rate for a model with joint velocities in its pose input."""
    _check_joint_names(model, capture)
    model.check_capture(capture)
    c, inp = model.manifest["capture"], model.manifest["input"]
    fps = inp.get("fps")
    if inp.get("velocity_lags") and fps is not None and not math.isclose(float(fps), capture.fps, rel_tol=1e-6):
        raise Deep4DError(f"{capture.root}: the capture is {capture.fps:g} fps, the model's pose input (joint "
                          f"velocities) was trained at {float(fps):g} fps")
    same = c.get("checksum") == capture_checksum(capture)
    trained = {t["name"]: t for t in c["sequences"]}
    digests = {} if same else sequence_digests(capture)
    out = {"same_capture": same, "trained_on": c.get("path"), "sequences": {},
           "missing": [n for n in trained if n not in capture.sequence_names], "warnings": []}
    if not same:
        out["warnings"].append(f"the capture is not the one the model was trained on ({c.get('path')}; the "
                               "checksums differ): only sequences holding exactly the frames it was trained on "
                               "are grouped by its split")
    for s in capture.sequences:
        t = trained.get(s.name)
        entry = {"frames": s.frames, "trained_frames": None if t is None else int(t["frames"]),
                 "evaluated_as": "split"}
        reason = None
        if same and s.name in model.split:
            pass
        elif t is None or s.name not in model.split:
            reason = "the model was not trained on a sequence of this name"
        elif int(t["frames"]) != s.frames:
            reason = f"{s.frames} frames; the model was trained on {int(t['frames'])} frames of a sequence of this name"
        elif t.get("digest") is None:
            reason = "the model records no digest of the sequences it was trained on, and the capture changed"
        elif t["digest"] != digests[s.name]:
            reason = "other frames than the sequence of this name the model was trained on"
        if reason is not None:
            entry.update(evaluated_as="novel", reason=reason)
            out["warnings"].append(f"sequence {s.name!r}: {reason}; all {s.frames} frames are evaluated as novel "
                                   "motion ('novel')")
        out["sequences"][s.name] = entry
    for name in out["missing"]:
        out["warnings"].append(f"sequence {name!r}, which the model was trained on, is not in this capture")
    return out


def _check_joint_names(model: ModelFolder, capture: Capture) -> None:
    """Another character by its joint names, with the first joint that differs named (``check_capture`` names
    the first four joints only, which may be the same)."""
    names = [str(n) for n in model.manifest["capture"]["joint_names"]]
    have = list(capture.joint_names)
    if len(names) != len(have) or names == have:
        return                                          # another count: check_capture says so
    i = next(i for i, (a, b) in enumerate(zip(names, have)) if a != b)
    more = sum(a != b for a, b in zip(names, have)) - 1
    raise Deep4DError(f"{capture.root}: another character: the capture's joint {i} is {have[i]!r}, the model's is "
                      f"{names[i]!r}" + (f" ({more} more joint name(s) differ)" if more else ""))


def frame_groups(model: ModelFolder, capture: Capture, match: dict | None = None) -> dict:
    """sequence -> {split: frame indices}: the model's split for a sequence of the frames it was trained on,
    every frame under "novel" for any other (``match``: :func:`capture_match`; None: judged by name alone)."""
    groups = {}
    for s in capture.sequences:
        sp = model.split.get(s.name)
        if match is not None and match["sequences"][s.name]["evaluated_as"] == "novel":
            sp = None
        if sp is None:
            groups[s.name] = {"novel": np.arange(s.frames)}
            continue
        g = {}
        for key in ("train", "val", "test"):
            idx = np.asarray(sp.get(key, []), dtype=np.int64)
            if len(idx) and int(idx.max()) >= s.frames:
                raise Deep4DError(f"{capture.root}: sequence {s.name!r} has {s.frames} frames, the model was "
                                  f"trained on more ({int(idx.max()) + 1})")
            if len(idx):
                g[key] = idx
        groups[s.name] = g
    return groups


def capture_parts(capture: Capture) -> tuple[dict, dict, str | None]:
    """The body parts capture.json names: ({part: (first, end)}, {part: {"vertices", "cloth"}}, problem).

    Read from ``"parts"`` or, as the synthetic captures store them, ``"source": {"parts", "cloth_parts"}``;
    ``problem`` is a sentence (and the parts empty) where the entry is not a map of vertex ranges within the
    mesh; ({}, {}, None) where the capture names none."""
    meta = capture.meta
    source = meta.get("source") if isinstance(meta.get("source"), dict) else {}
    raw = meta["parts"] if "parts" in meta else source.get("parts")
    if raw is None:
        return {}, {}, None
    V = capture.num_vertices
    where = f"{capture.root / 'capture.json'}: 'parts'"
    if not isinstance(raw, dict) or not raw:
        return {}, {}, f"{where} is not a map of part names to [first vertex, end vertex]"
    cloth = meta.get("cloth_parts", source.get("cloth_parts"))
    cloth = set(cloth) if isinstance(cloth, list) and all(isinstance(c, str) for c in cloth) else None
    ranges, info = {}, {}
    for name, r in raw.items():
        ok = (isinstance(r, list) and len(r) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in r)
              and 0 <= r[0] < r[1] <= V)
        if not ok:
            return {}, {}, (f"{where}: part {str(name)[:40]!r} is {str(r)[:40]}, not [first vertex, end vertex] "
                            f"within the {V:,} vertices")
        ranges[name] = (r[0], r[1])
        info[name] = {"vertices": [r[0], r[1]]}
        if cloth is not None:
            info[name]["cloth"] = name in cloth
    return ranges, info, None
