"""Files and folders, the one way the engine reads and writes them.

* :func:`atomic_open` - a file written under a temporary name beside the target and renamed over it only once
  complete: a reader never sees half a file, a failed write leaves the previous file (or none) in place.
* :func:`write_json_atomic` / :func:`read_json` - JSON manifests (``capture.json``, ``model.json``).  Writing
  refuses NaN and infinities (they are not JSON; a reader would refuse them), reading names the file and
  what is wrong with it.
* :func:`save_npy_atomic` - a numpy array through the same temporary-then-rename path.
* :func:`build_dir_beside` / :func:`replace_folder` - a folder built under a hidden temporary name beside its
  target, then swapped into place by two renames (the previous folder is kept until the new one is in place);
  :func:`merge_into` moves a built folder's contents into an existing one (appending to a capture).
* :func:`check_output_folder` - the rule an output folder passes before anything is written: it does not
  overlap an input (links resolved, either direction), and ``--overwrite`` only replaces a Deep4D capture
  or model folder.
* :func:`inside_folder` / :func:`manifest_member` - the rule for reading a folder's files: a manifest names
  files inside its folder (no absolute path, no ``..``), and no file of the folder resolves, links followed,
  outside it.

Every OSError becomes a :class:`Deep4DError` that names the path.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import uuid
from pathlib import Path

from .errors import Deep4DError


def _reason(e: OSError) -> str:
    return e.strerror or str(e) or type(e).__name__


@contextlib.contextmanager
def atomic_open(path, mode: str = "wb", *, fsync: bool = False, **kwargs):
    """``with atomic_open(path, "w", encoding="utf-8") as f: ...`` writes ``path`` atomically.

    The temporary file (``.<name>.<pid>.<random>.tmp`` in the same folder, so the rename stays on one file
    system) is removed when the block raises; an OSError becomes a Deep4DError naming ``path``.
    ``fsync`` flushes the data to disk before the rename (for small files that describe others).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, mode, **kwargs) as f:
            yield f
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(e, OSError):
            raise Deep4DError(f"{path}: cannot write ({_reason(e)})") from None
        raise


def _first_nonfinite(obj, where: str = ""):
    """The JSON path of the first NaN or infinite float in ``obj``, or None."""
    if isinstance(obj, float):
        return where or "(value)" if not math.isfinite(obj) else None
    if isinstance(obj, dict):
        for k, v in obj.items():
            found = _first_nonfinite(v, f"{where}.{k}" if where else str(k))
            if found:
                return found
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            found = _first_nonfinite(v, f"{where}[{i}]")
            if found:
                return found
    return None


def first_nonfinite_field(data) -> str | None:
    """The field (``"fps"``, ``"a.b[2]"``) of the first NaN or infinity in JSON-able ``data``, or None: what
    :func:`write_json_atomic` would refuse, for a writer to check before it writes anything else."""
    return _first_nonfinite(data)


def write_json_atomic(path, data) -> None:
    """Write JSON to ``path`` through a temporary file and a rename; NaN or infinity is refused by field."""
    path = Path(path)
    bad = _first_nonfinite(data)
    if bad:
        raise Deep4DError(f"{path}: field {bad!r} is not a finite number; nothing was written")
    with atomic_open(path, "w", encoding="utf-8", fsync=True) as f:
        json.dump(data, f, indent=1, allow_nan=False)
        f.write("\n")


def _refuse_constant(name):
    raise ValueError(f"{name} is not a JSON number")


def read_json(path, *, what: str = "JSON file") -> dict:
    """The object in a JSON manifest.  Missing, unreadable, non-UTF-8, malformed, not an object or holding
    NaN/Infinity: a Deep4DError naming the file and the reason (``what`` says what the file should be)."""
    path = Path(path)
    if not path.is_file():
        raise Deep4DError(f"{path}: missing ({what})")
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except OSError as e:
        raise Deep4DError(f"{path}: unreadable ({_reason(e)})") from None
    except UnicodeDecodeError as e:
        raise Deep4DError(f"{path}: not UTF-8 text (byte {e.start}); not a {what}") from None
    try:
        data = json.loads(text, parse_constant=_refuse_constant)
    except json.JSONDecodeError as e:
        raise Deep4DError(f"{path}: unreadable JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except ValueError as e:
        raise Deep4DError(f"{path}: unreadable JSON ({e})") from None
    if not isinstance(data, dict):
        raise Deep4DError(f"{path}: not a {what} (the JSON is a {type(data).__name__}, not an object)")
    return data


def save_npy_atomic(path, array) -> None:
    import numpy as np
    with atomic_open(path, "wb") as f:
        np.save(f, array)


# -- files inside a folder ------------------------------------------------------------------------------

def inside_folder(path, folder, kind: str, *, real_folder: str | None = None) -> Path:
    """``path``, a file of ``folder``, refused where it resolves (links followed) outside the folder:
    "<path>: a link to <target>, outside the <kind> folder; a <kind> folder holds its own files".

    The folder itself may be reached through a link; ``real_folder`` is its resolved path, when known."""
    real_folder = real_folder or os.path.realpath(folder)
    real = os.path.realpath(path)
    if real != real_folder and not real.startswith(real_folder.rstrip(os.sep) + os.sep):
        raise Deep4DError(f"{path}: a link to {real}, outside the {kind} folder; a {kind} folder holds its own "
                          "files")
    return Path(path)


def manifest_member(folder, name, *, manifest, field: str, kind: str, real_folder: str | None = None) -> Path:
    """The file a manifest's entry ``name`` names inside ``folder``.  Refused: anything but a non-empty relative
    name without ``..`` (on either kind of path syntax, so a folder made on one system reads the same on
    another), and a file that resolves outside the folder (:func:`inside_folder`)."""
    from pathlib import PurePosixPath, PureWindowsPath
    ok = isinstance(name, str) and name.strip() != "" and "\0" not in name
    if ok:
        for pure in (PurePosixPath(name), PureWindowsPath(name)):
            if pure.anchor or ".." in pure.parts:
                ok = False
    if not ok:
        raise Deep4DError(f"{manifest}: field {field!r} is {name!r}; a manifest names files inside its folder "
                          "(no absolute path, no '..')")
    return inside_folder(Path(folder) / name, folder, kind, real_folder=real_folder)


# -- output folders ------------------------------------------------------------------------------------

# The manifests that make a folder recognisably Deep4D's (capture.FORMAT and modelfile.FORMAT).
DEEP4D_MANIFESTS = {"capture.json": "deep4d-capture", "model.json": "deep4d-model"}


def deep4d_folder_kind(path) -> str | None:
    """``"deep4d-capture"`` or ``"deep4d-model"`` where ``path`` holds a readable manifest of that format."""
    for name, fmt in DEEP4D_MANIFESTS.items():
        manifest = Path(path) / name
        if manifest.is_file():
            try:
                if read_json(manifest).get("format") == fmt:
                    return fmt
            except Deep4DError:
                pass
    return None


def _inside(path: Path, folder: Path) -> bool:
    return path != folder and folder in path.parents


def check_output_folder(target, inputs=(), *, overwrite: bool = False, adding: bool = False) -> Path:
    """The rule every writer of an output folder follows before it touches anything; returns the folder's
    real path (links and ``..`` resolved), which is where the writer then builds and swaps.

    1. The output must not overlap an input (the files and folders the writer reads), after resolving links,
       in either direction: not the same folder, not inside an input folder, not holding an input.
    2. Unless ``adding`` (appending into an existing capture): an existing folder must be empty, or
       ``overwrite`` is given and it is recognisably a Deep4D capture or model folder (see
       :func:`deep4d_folder_kind`).  A folder of anyone else's files is never replaced.
    """
    real = Path(os.path.realpath(os.fspath(target)))
    for given in inputs:
        if given is None or os.fspath(given) == "":
            continue
        inp = Path(os.path.realpath(os.fspath(given)))
        if inp == real:
            raise Deep4DError(f"{target}: is the input {given} (the same folder); choose another output folder")
        if _inside(real, inp):
            raise Deep4DError(f"{target}: is inside the input folder {given}; choose an output folder outside it")
        if _inside(inp, real):
            raise Deep4DError(f"{target}: holds the input {given}; choose an output folder that does not")
    if adding or not os.path.lexists(real):
        return real
    if not real.is_dir():
        raise Deep4DError(f"{target}: exists and is not a folder; choose another output folder")
    try:
        empty = not any(real.iterdir())
    except OSError as e:
        raise Deep4DError(f"{target}: unreadable ({_reason(e)})") from None
    if empty:
        return real
    if not overwrite:
        raise Deep4DError(f"{target}: already exists (choose another folder, append to a capture, or overwrite)")
    if deep4d_folder_kind(real) is None:
        raise Deep4DError(f"{target}: not a Deep4D capture or model folder; --overwrite only replaces those "
                          "(move its files away or choose another folder)")
    return real


def build_dir_beside(target, tag: str = "build") -> Path:
    """A new empty hidden folder ``.<name>.<tag>-<random>`` beside ``target`` (created with its parents)."""
    target = Path(target).absolute()
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        build = target.parent / f".{target.name}.{tag}-{uuid.uuid4().hex[:8]}"
        build.mkdir()
    except OSError as e:
        raise Deep4DError(f"{target.parent}: cannot write ({_reason(e)})") from None
    return build


def replace_folder(build, target) -> None:
    """Put the finished folder ``build`` at ``target``: renamed into place, or swapped with the folder there
    (two renames; the old folder is moved aside first and deleted only once the new one is in place)."""
    build, target = Path(build), Path(target)
    try:
        if target.exists():
            trash = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(target, trash)
            try:
                os.rename(build, target)
            except OSError:
                os.rename(trash, target)       # put the previous folder back
                raise
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.rename(build, target)
    except OSError as e:
        raise Deep4DError(f"{target}: cannot replace the folder ({_reason(e)})") from None


def merge_into(build, target) -> None:
    """Move everything in the folder ``build`` into the existing folder ``target`` and remove ``build``:
    a folder ``target`` lacks is renamed in whole, one it has is merged, a file replaces its namesake."""
    build, target = Path(build), Path(target)
    try:
        for item in sorted(build.iterdir()):
            dst = target / item.name
            if item.is_dir() and dst.is_dir():
                merge_into(item, dst)
            else:
                os.replace(item, dst)
        build.rmdir()
    except OSError as e:
        raise Deep4DError(f"{target}: cannot move the new files in ({_reason(e)})") from None


def remove_tree(path) -> None:
    """Delete a folder this program made (temporary or superseded), ignoring what is already gone."""
    shutil.rmtree(path, ignore_errors=True)
