"""The checks a number, an array or an index goes through where it enters the engine.

One rule each, used by every reader and writer (and by the command line's flag types), so the writer of a
capture refuses exactly what its reader would:

* :func:`number_problem` / :func:`positive_number` / :func:`whole_number` - a scalar from a flag, a file or a
  caller: a real number (bool, str, complex and None are not), finite, in range.
* :func:`check_real_array` - an array's dtype holds real numbers: float or integer, never bool, complex,
  object or text (numpy would cast those silently: complex drops its imaginary part, bool becomes 0/1).
* :func:`first_outside` / :func:`check_index_range` - indices are checked on both sides, ``0 <= i < count``
  (a negative index would silently count from the end in numpy).
"""
from __future__ import annotations

import math
import numbers

import numpy as np

from .errors import Deep4DError


# -- scalars ------------------------------------------------------------------------------------------

def _as_real(value):
    """``value`` as a float when it is a real number (not bool, str, complex or None), else None."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        return None
    return float(value)


def number_problem(value, *, positive: bool = False, integer: bool = False, minimum=None,
                   text: bool = False) -> str | None:
    """Why ``value`` is not an acceptable number, or None.  With ``text`` (a command-line flag) a str is
    parsed first; otherwise a str is not a number."""
    if text and isinstance(value, str):
        try:
            value = int(value) if integer else float(value)
        except ValueError:
            value = None
    x = None if value is None else _as_real(value)
    if integer:
        if x is None or not math.isfinite(x) or x != int(x) or (minimum is not None and x < minimum):
            return f"must be a whole number of at least {minimum}" if minimum is not None else "must be a whole number"
        return None
    if x is None or not math.isfinite(x) or (positive and not x > 0) or (minimum is not None and x < minimum):
        if positive:
            return "must be a positive finite number"
        return f"must be a finite number of at least {minimum}" if minimum is not None else "must be a finite number"
    return None


def positive_number(value, what: str) -> float:
    """``value`` as a float, or a Deep4DError "<what> must be a positive finite number, got <value>"."""
    problem = number_problem(value, positive=True)
    if problem:
        raise Deep4DError(f"{what} {problem}, got {value!r}")
    return float(value)


def whole_number(value, what: str, minimum: int = 1) -> int:
    """``value`` as an int of at least ``minimum`` (bool is not a number), else a Deep4DError."""
    problem = number_problem(value, integer=True, minimum=minimum)
    if problem:
        raise Deep4DError(f"{what} {problem}, got {value!r}")
    return int(value)


# -- arrays -------------------------------------------------------------------------------------------

def check_real_array(array, where: str, what: str, *, integer: bool = False) -> np.ndarray:
    """``array`` as an ndarray whose values are real numbers (integers only, with ``integer``), or a
    Deep4DError "<where>: <what> hold complex128 values; expected real numbers"."""
    arr = np.asarray(array)
    if arr.dtype.kind not in ("iu" if integer else "fiu"):
        raise Deep4DError(f"{where}: {what} hold {arr.dtype} values; expected {'integers' if integer else 'real numbers'}")
    return arr


# -- indices ------------------------------------------------------------------------------------------

def first_outside(indices, count: int | None) -> int | None:
    """Flat position of the first index outside ``0 <= i < count`` (below 0 only, when ``count`` is None),
    or None where every index is in range."""
    idx = np.asarray(indices)
    if idx.size == 0:
        return None
    bad = idx < 0
    if count is not None:
        bad |= idx >= count
    if not bad.any():
        return None
    return int(np.argmax(bad.reshape(-1)))


def check_index_range(indices, count: int | None, where: str, item: str = "face", target: str = "vertex") -> None:
    """Refuse an index outside ``0..count - 1``: "<where>: <item> <row> refers to <target> <i>, outside 0..N".

    ``indices`` is (N,) (one index per item) or (N, k) (k per item, e.g. a triangle's corners)."""
    idx = np.asarray(indices)
    pos = first_outside(idx, count)
    if pos is None:
        return
    row = pos // idx.shape[1] if idx.ndim == 2 and idx.shape[1] else pos
    value = int(idx.reshape(-1)[pos])
    if count is None:
        span = "indices start at 0"
    elif count < 1:
        span = f"there is no {target}"
    else:
        span = f"outside 0..{count - 1}"
    raise Deep4DError(f"{where}: {item} {row} refers to {target} {value}, {span}")


def check_format(meta, path, *, format: str, version: int, what: str, newer_where=None) -> int:
    """A Deep4D manifest's ``format`` and schema ``version`` (a capture.json, a model.json): one line naming
    ``path`` when it is not one, or written by a newer Deep4D; returns its version.  ``newer_where``: how the
    newer-version line names the file (default ``path``)."""
    if not isinstance(meta, dict) or meta.get("format") != format:
        raise Deep4DError(f"{path}: not a Deep4D {what} (format is "
                          f"{meta.get('format') if isinstance(meta, dict) else None!r})")
    v = meta.get("version")
    if not isinstance(v, int):
        raise Deep4DError(f"{path}: 'version' missing or not an integer")
    if v > version:
        raise Deep4DError(f"{path if newer_where is None else newer_where}: {what} schema version {v} is newer "
                          f"than this Deep4D understands ({version}); update the add-on")
    return v
