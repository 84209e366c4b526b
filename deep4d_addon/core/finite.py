"""The numbers training and evaluation read from a capture: finite, and within a ceiling.

A capture can open (its shapes and types agree) and still hold numbers no model can be trained or measured
on: NaN or infinite values, or values so large that their squares overflow (a joint at 3e38 m); they ended
deep inside the maths ("SVD did not converge") or as NaN in eval's figures.  They are refused where they
enter, before anything is computed or written, in a message naming the file, the sequence, the frame, the
item and the value:

* ``vertices.npy`` and ``joints.npy``: every coordinate finite and within +-:data:`CEILING` (metres: 10 km
  from the origin is no capture volume; a value beyond it is a unit or export error);
* ``rotations.npy``: every quaternion component finite and within +-:data:`CEILING` (quaternions are
  normalised where they are used, so their length is free);
* the pose input built from them (:func:`check_features`: joint velocities scale with the frame rate).

``capture.json``'s fps is checked when the capture opens (finite and positive, ``capture._check_meta``; a
number too large for a float, such as 1e999, is refused by ``fileio.read_json``).
"""
from __future__ import annotations

import numpy as np

from .errors import Deep4DError

CEILING = 1e4           # the largest |value| accepted in vertices, joints and rotations (metres for positions)
KINDS = ("vertices", "joints", "rotations")
_ITEM = {"vertices": "vertex", "joints": "joint", "rotations": "the rotation of joint"}
_AXES = {"vertices": "xyz", "joints": "xyz", "rotations": "wxyz"}
RULE = f"every value must be a finite number within +-{CEILING:g} (metres for positions)"


def check_array(arr, path, sequence: str, kind: str, names=None, chunk: int = 256) -> None:
    """Refuse the first value of ``arr`` ((T, N, C), memory-mapped or not) that is not finite or beyond the
    ceiling: a Deep4DError naming ``path``, the sequence, the frame, the item (``names``: joint names) and the
    value."""
    for start in range(0, arr.shape[0], chunk):
        block = np.asarray(arr[start:start + chunk])
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(block) | (np.abs(block) > CEILING)
        if bad.any():
            t, i, c = (int(v) for v in np.argwhere(bad)[0])
            value = float(block[t, i, c])
            item = f"{_ITEM[kind]} {i}"
            if names is not None and kind != "vertices" and i < len(names):
                item += f" ({names[i]})"
            raise Deep4DError(f"{path}: sequence {sequence!r}, frame {start + t}: {item} has "
                              f"{_AXES[kind][c]} = {value:g}; {RULE}")


def check_sequence(capture, sequence: str) -> None:
    """Every array of one sequence that training and evaluation read (vertices, joints, rotations)."""
    for kind in KINDS:
        arr = capture.rotations(sequence) if kind == "rotations" else getattr(capture, kind)(sequence)
        if arr is not None:
            check_array(arr, capture.root / sequence / f"{kind}.npy", sequence, kind, capture.joint_names)


def check_capture(capture) -> None:
    """Every sequence of the capture (see :func:`check_sequence`)."""
    for s in capture.sequences:
        check_sequence(capture, s.name)


def check_features(features: np.ndarray, capture, sequence: str, fps: float) -> None:
    """The pose input of one sequence (raw features, (T, D)) is finite; else a Deep4DError naming the frame
    (joint velocities are displacements times the frame rate, so a huge fps can overflow them)."""
    ok = np.isfinite(features).all(axis=1)
    if not ok.all():
        t = int(np.argmin(ok))
        raise Deep4DError(f"{capture.root}: sequence {sequence!r}, frame {t}: the pose input is not finite "
                          f"(joint velocities at {fps:g} fps overflow); check capture.json's fps")
