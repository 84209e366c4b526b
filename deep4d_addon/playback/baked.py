"""What a character's baked ID properties hold, checked as numbers: latent tracks and root motion per
sequence, one clear line naming the property, the sequence and the frame (numpy only)."""
from __future__ import annotations

import numbers

import numpy as np

from ..core import checks
from ..core.errors import Deep4DError


def track_arrays(name, latents, root_position, root_rotation, latent_dim):
    """The three arrays of a latent track as C-contiguous float32, or a Deep4DError naming the track."""
    what = f"track {name!r}" if name else "latent track"
    mu = np.ascontiguousarray(latents, dtype=np.float32)
    if mu.ndim != 2 or mu.shape[1] != latent_dim:
        raise Deep4DError(f"{what}: latents have shape {mu.shape}, expected (frames, {latent_dim})")
    T = len(mu)
    if T == 0:
        raise Deep4DError(f"{what}: no frames")
    if root_position is None:
        pos = np.zeros((T, 3), np.float32)
    else:
        pos = np.ascontiguousarray(root_position, dtype=np.float32)
    if root_rotation is None:
        rot = np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (T, 1))
    else:
        rot = np.ascontiguousarray(root_rotation, dtype=np.float32)
    for label, a, width in (("root positions", pos, 3), ("root rotations", rot, 4)):
        if a.shape != (T, width):
            raise Deep4DError(f"{what}: {label} have shape {a.shape}, expected ({T}, {width}) for its {T} "
                              "frames")
    for label, a in (("latents", mu), ("root positions", pos), ("root rotations", rot)):
        if not np.isfinite(a).all():
            raise Deep4DError(f"{what}: {label} hold NaN or infinite values")
    if (np.abs(np.linalg.norm(rot, axis=1) - 1.0) > 1e-3).any():
        raise Deep4DError(f"{what}: root rotations are not unit quaternions (w, x, y, z)")
    return mu, pos, rot


AGAIN = "; load the model again"
BAKED_PROPERTIES = ("deep4d_latents", "deep4d_root_position", "deep4d_root_rotation")
_FLOAT32_MAX = float(np.finfo(np.float32).max)


def describe_value(value) -> str:
    """What a value that should have been something else is, in words ("text", "a table", "the number 3")."""
    if value is None:
        return "missing"
    if isinstance(value, (str, bytes)):
        return "text"
    if isinstance(value, (bool, np.bool_)):
        return f"{bool(value)} (true/false)"
    if isinstance(value, numbers.Number):
        return f"the single number {value!r}"
    if hasattr(value, "keys"):
        return "a table"
    try:
        return f"a list of {len(value):,} items"
    except TypeError:
        return f"a {type(value).__name__}"


def baked_numbers(value, where: str, width: int, frames: int | None, unit: str, again: str = AGAIN) -> np.ndarray:
    """One baked array as float32 (T, width), or a Deep4DError naming ``where`` (property and sequence) and
    ending with ``again`` (what to do about it)."""
    if value is None:
        raise Deep4DError(f"{where} is missing{again}")
    a = None
    if not isinstance(value, (str, bytes, numbers.Number)) and not hasattr(value, "keys"):
        try:
            a = np.asarray(value)
        except (TypeError, ValueError):
            a = None
    if a is None or a.ndim == 0:
        raise Deep4DError(f"{where} is {describe_value(value)}, not an array of numbers{again}")
    if a.dtype.kind not in "fiu":
        what = "mixed items" if a.dtype.kind == "O" else ("true/false values" if a.dtype.kind == "b" else
                                                          f"{a.dtype} values")
        raise Deep4DError(f"{where} holds {what}, not numbers{again}")
    if a.ndim == 2 and a.shape[1] == width:
        a = a.reshape(-1)
    if a.ndim != 1:
        raise Deep4DError(f"{where} is an array of shape {a.shape}, expected {width} numbers per frame{again}")
    n = a.size
    if frames is not None and n != frames * width:
        raise Deep4DError(f"{where} holds {n:,} numbers; the character's sequence has {frames:,} frames of "
                          f"{width}{unit}, {frames * width:,} numbers{again}")
    if n % width:
        raise Deep4DError(f"{where} holds {n:,} numbers, not whole frames of {width}{unit}{again}")
    if n == 0:
        raise Deep4DError(f"{where} holds no frames{again}")
    rows = a.reshape(-1, width)
    wide = rows.astype(np.float64, copy=False)
    bad = ~np.isfinite(wide) | (np.abs(wide) > _FLOAT32_MAX)
    if bad.any():
        k, j = divmod(int(np.argmax(bad.reshape(-1))), width)
        raise Deep4DError(f"{where}: frame {k} holds {float(wide[k, j])!r} (number {j}), not a finite float32"
                          f"{again}")
    return np.ascontiguousarray(rows, dtype=np.float32)


def baked_tracks(latents, root_position, root_rotation, latent_dim, *, frames: dict | None = None) -> dict:
    """Check the baked state read from a character's ID properties and return {sequence: (mu (T, D),
    root_position (T, 3), root_rotation (T, 4))} as float32 arrays.

    ``latents``, ``root_position`` and ``root_rotation`` are {sequence: flat array} (None where the property
    is missing; any other value is described in the message); ``latent_dim`` the stored latent size;
    ``frames`` {sequence: frame count} of the character's sequence table.  Every mismatch is a Deep4DError
    that names the property and sequence (``deep4d_root_rotation['walk']``) and the reason, never a numpy
    message: the values come from ID properties a person or a script may have changed.
    """
    if latents is None:
        raise Deep4DError("no latents baked on this character (no deep4d_latents); train or load a model")
    tables = dict(zip(BAKED_PROPERTIES, (latents, root_position, root_rotation)))
    for prop, table in tables.items():
        if table is None:
            raise Deep4DError(f"{prop} is missing (the character has deep4d_latents){AGAIN}")
        if not isinstance(table, dict):
            raise Deep4DError(f"{prop} is {describe_value(table)}, not a table of sequences{AGAIN}")
    if not latents:
        raise Deep4DError(f"deep4d_latents holds no sequence{AGAIN}")
    if latent_dim is None:
        raise Deep4DError(f"deep4d_latent_dim is missing (the character has deep4d_latents){AGAIN}")
    problem = checks.number_problem(latent_dim, integer=True, minimum=1)
    if problem:
        shown = repr(latent_dim) if isinstance(latent_dim, (numbers.Number, str)) else describe_value(latent_dim)
        raise Deep4DError(f"deep4d_latent_dim {problem}, got {shown}{AGAIN}")
    dim = int(latent_dim)
    out = {}
    for seq in latents:
        T = (frames or {}).get(seq)
        T = int(T) if T is not None else None
        mu, pos, rot = (baked_numbers(tables[prop].get(seq), f"{prop}[{seq!r}]", width, T, unit)
                        for prop, width, unit in (("deep4d_latents", dim, " (deep4d_latent_dim)"),
                                                  ("deep4d_root_position", 3, ""),
                                                  ("deep4d_root_rotation", 4, "")))
        if not (len(mu) == len(pos) == len(rot)):
            raise Deep4DError(f"sequence {seq!r}: {len(mu)} frames in deep4d_latents, {len(pos)} in "
                              f"deep4d_root_position and {len(rot)} in deep4d_root_rotation{AGAIN}")
        off = np.abs(np.linalg.norm(rot.astype(np.float64), axis=1) - 1.0) > 1e-3
        if off.any():
            raise Deep4DError(f"deep4d_root_rotation[{seq!r}]: frame {int(np.argmax(off))} is not a unit "
                              f"quaternion (w, x, y, z){AGAIN}")
        out[seq] = (mu, pos, rot)
    return out
