"""Files and folders, the one way the engine reads and writes them.

* :func:`atomic_open` - a file written under a temporary name beside the target and renamed over it only once
  complete: a reader never sees half a file, a failed write leaves the previous file (or none) in place.
* :func:`write_json_atomic` / :func:`read_json` - JSON manifests (``capture.json``, ``model.json``).  Writing
  refuses NaN and infinities (they are not JSON; a reader would refuse them), reading names the file and
  what is wrong with it.
* :func:`save_npy_atomic` - a numpy array through the same temporary-then-rename path.
* :func:`read_bytes` - a whole input file (a mesh, an image), a failed read named with its path.
* :func:`build_dir_beside` / :func:`replace_folder` - a folder built under a hidden temporary name beside its
  target, then swapped into place by two renames (the previous folder is kept until the new one is in place);
  :func:`merge_into` moves a built folder's contents into an existing one (appending to a capture).
* :func:`check_output_folder` - the rule an output folder passes before anything is written: it does not
  overlap an input (links resolved, either direction), and ``--overwrite`` only replaces a Deep4D capture
  or model folder, recognised by its manifest (:data:`DEEP4D_MANIFESTS`) and nothing else.
* :func:`check_output_files` - the same for output files, all of a command's at once: never an input, never
  inside a capture or model folder it reads, never over a folder, device or FIFO, never two outputs one path.
* :func:`inside_folder` / :func:`manifest_member` - the rule for reading a folder's files: a manifest names
  files inside its folder (no absolute path, no ``..``), and no file of the folder resolves, links followed,
  outside it.
* :func:`check_writable` - a folder can take new files (checked before a long job, not after it).

Every OSError becomes a :class:`Deep4DError` that names the path; a failed write raises :class:`WriteError`
(a Deep4DError that also carries the path and the reason, for a caller to name what it was writing).
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import uuid
from pathlib import Path

from .errors import Deep4DError


def _reason(e: OSError) -> str:
    return e.strerror or str(e) or type(e).__name__


class WriteError(Deep4DError):
    """A write that failed (disk full, read-only, no permission, ...): ``path`` and ``reason`` as well."""

    def __init__(self, message: str, path=None, reason: str = ""):
        super().__init__(message)
        self.path, self.reason = path, reason


def _write_error(path, e: OSError, what: str = "cannot write") -> WriteError:
    return WriteError(f"{path}: {what} ({_reason(e)})", path, _reason(e))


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
            raise _write_error(path, e) from None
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


def cache_dir() -> Path | None:
    """Deep4D's folder in the user's cache (``DEEP4D_CACHE_DIR``, else ``%LOCALAPPDATA%\\deep4d`` on Windows,
    ``$XDG_CACHE_HOME/deep4d`` or ``~/.cache/deep4d``): what may be thrown away at any time (the stamps of
    captures already checked).  None where no such place is known."""
    env = os.environ.get("DEEP4D_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("LOCALAPPDATA") if _ON_WINDOWS else os.environ.get("XDG_CACHE_HOME")
    if not base:
        try:
            base = os.path.join(os.path.expanduser("~"), ".cache")
        except (KeyError, RuntimeError):
            return None
        if base.startswith("~"):
            return None
    return Path(base) / "deep4d"


def _refuse_constant(name):
    raise ValueError(f"{name} is not a JSON number")


MiB = 1 << 20
# The largest JSON file of each kind read (refused from the file's size, before any byte is read: the parsed
# objects take ~11x the text, so a 200 MB graph peaked at 2.25 GB).  Paper scale stays far below each (a demo
# model.json: 40 KB; a capture manifest lists its sequences; a graph its clips, transitions and blends).
JSON_LIMITS = {"capture": 16 * MiB, "model": 64 * MiB, "graph": 64 * MiB, "joint map": 1 * MiB,
               "other": 16 * MiB}
# No Deep4D file nests deeper than a few levels; deeper input (100k '[' make Python's parser raise
# RecursionError, and every walker after it would too) is refused with one line.
JSON_MAX_DEPTH = 64


def _depth_beyond(obj, limit: int) -> bool:
    """Whether ``obj`` nests deeper than ``limit`` containers (iterative: no recursion on hostile input)."""
    stack = [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if isinstance(o, dict):
            o = o.values()
        elif not isinstance(o, list):
            continue
        if d > limit:
            return True
        stack.extend((v, d + 1) for v in o if isinstance(v, (dict, list)))
    return False


def json_too_deep(path, what: str) -> Deep4DError:
    return Deep4DError(f"{path}: JSON nested deeper than {JSON_MAX_DEPTH} levels; not a {what}")


def check_json_size(path, kind: str, what: str, size: int | None = None) -> None:
    """Refuse a ``kind`` JSON file (see :data:`JSON_LIMITS`) larger than its limit, from its size alone."""
    limit = JSON_LIMITS[kind]
    if size is None:
        size = os.stat(path).st_size
    if size > limit:
        raise Deep4DError(f"{path}: {size:,} bytes, larger than a {what} may be ({limit // MiB} MiB); not read")


def read_json(path, *, what: str = "JSON file", kind: str = "other") -> dict:
    """The object in a JSON manifest.  Missing, unreadable, larger than its kind's limit (:data:`JSON_LIMITS`,
    refused from the file size), non-UTF-8, malformed, nested deeper than :data:`JSON_MAX_DEPTH`, not an
    object or holding NaN/Infinity (written as such, or a number too large for a float, such as 1e999): a
    Deep4DError naming the file and the reason (``what`` says what the file should be)."""
    path = Path(path)
    if not path.is_file():
        raise Deep4DError(f"{path}: missing ({what})")
    try:
        with open(path, "rb") as f:
            check_json_size(path, kind, what, os.fstat(f.fileno()).st_size)
            raw = f.read(JSON_LIMITS[kind] + 1)          # grown since the stat: still bounded
        check_json_size(path, kind, what, len(raw))
        text = raw.decode("utf-8-sig")
    except OSError as e:
        raise Deep4DError(f"{path}: unreadable ({_reason(e)})") from None
    except UnicodeDecodeError as e:
        raise Deep4DError(f"{path}: not UTF-8 text (byte {e.start}); not a {what}") from None
    del raw
    try:
        data = json.loads(text, parse_constant=_refuse_constant)
    except json.JSONDecodeError as e:
        raise Deep4DError(f"{path}: unreadable JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except RecursionError:
        raise json_too_deep(path, what) from None
    except ValueError as e:
        raise Deep4DError(f"{path}: unreadable JSON ({e})") from None
    if not isinstance(data, dict):
        raise Deep4DError(f"{path}: not a {what} (the JSON is a {type(data).__name__}, not an object)")
    if _depth_beyond(data, JSON_MAX_DEPTH):
        raise json_too_deep(path, what)
    bad = _first_nonfinite(data)
    if bad:
        raise Deep4DError(f"{path}: field {bad!r} is not a finite number")
    return data


def read_bytes(path) -> bytes:
    """The whole file at ``path``; an OSError becomes ``"<path>: cannot read (<reason>)"``."""
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError as e:
        raise Deep4DError(f"{path}: cannot read ({e.strerror or e})") from None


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

# The manifests that make a folder recognisably Deep4D's (capture_format.FORMAT, modelfile.FORMAT and
# modelfile.TRAINING_FORMAT: a model folder whose first training has not finished yet).  Nothing else does:
# a folder holding a file named like a checkpoint is not a model folder.
DEEP4D_MANIFESTS = {"capture.json": "deep4d-capture", "model.json": "deep4d-model",
                    "training.json": "deep4d-training", "report.json": "deep4d-report"}
FOLDER_NOUNS = {"deep4d-capture": "capture", "deep4d-model": "model", "deep4d-training": "model",
                "deep4d-report": "report"}


def deep4d_folder_kind(path) -> str | None:
    """The format of the first readable manifest ``path`` holds (``"deep4d-capture"``, ``"deep4d-model"``,
    ``"deep4d-training"`` or ``"deep4d-report"``), else None."""
    for name, fmt in DEEP4D_MANIFESTS.items():
        manifest = Path(path) / name
        if manifest.is_file():
            try:
                if read_json(manifest, kind="model").get("format") == fmt:
                    return fmt
            except Deep4DError:
                pass
    return None


def _inside(path: Path, folder: Path) -> bool:
    return path != folder and folder in path.parents


class Output:
    """One output file of a command: its path, what it is ("latent track"), and ``keep_kind`` (a test of an
    existing file that may be replaced without ``overwrite``: a motion graph Deep4D wrote)."""

    def __init__(self, path, what: str, keep_kind=None):
        self.path, self.what, self.keep_kind = Path(os.fspath(path)), what, keep_kind


def _same_file(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_output_files(outputs, *, input_files=(), input_folders=(), overwrite: bool = False,
                       overwrite_hint: str = "--overwrite") -> list:
    """The one rule for every output file of a command or operator, checked for all its outputs before any is
    written (issue 23): returns their paths.  An output may never be

    1. an input file of the same command (links resolved, hard links too),
    2. a file inside a capture or model folder the command reads (``input_folders``),
    3. an existing path that is not a regular file (a folder, a FIFO, a device: ``OUT=/dev/null`` as root would
       replace the system's), nor an existing file unless ``overwrite`` or its ``keep_kind`` says it is ours,
    4. in a folder that does not exist, or
    5. the same path as another output of the command (one would replace the other).

    ``overwrite_hint`` is how the caller's user asks to overwrite (a flag, an operator's option).
    """
    outputs = [o for o in outputs if o is not None]
    seen = {}
    for o in outputs:
        out, what = o.path, o.what
        real = os.path.realpath(out)
        for given in input_files:
            if given is not None and os.fspath(given) != "" and (
                    os.path.realpath(os.fspath(given)) == real or _same_file(os.fspath(given), real)):
                raise Deep4DError(f"{out}: is the input {given} of this command; choose another path for the {what}")
        for folder in input_folders:
            if folder is None or os.fspath(folder) == "":
                continue
            f = Path(os.path.realpath(os.fspath(folder)))
            if Path(real) == f or _inside(Path(real), f):
                raise Deep4DError(f"{out}: {what} may not be written inside {folder}; choose a path outside it")
        if os.path.isdir(real):
            raise Deep4DError(f"{out}: is a folder; give a file name for the {what}")
        if os.path.lexists(out) and os.path.exists(real) and not os.path.isfile(real):
            raise Deep4DError(f"{out}: exists and is not a regular file (a device, FIFO or socket); choose another "
                              f"path for the {what}")
        if os.path.lexists(out) and not overwrite and not (o.keep_kind and o.keep_kind(out)):
            raise Deep4DError(f"{out}: exists and is not a {what} written by Deep4D; give another name or "
                              f"{overwrite_hint}")
        if not out.parent.is_dir():
            raise Deep4DError(f"{out.parent}: folder not found (for the {what})")
        if real in seen:
            raise Deep4DError(f"{out}: is also the {seen[real]}; give each output its own path")
        seen[real] = what
    return [o.path for o in outputs]


def check_output_folder(target, inputs=(), *, overwrite: bool = False, adding: bool = False,
                        kinds=None) -> Path:
    """The rule every writer of an output folder follows before it touches anything; returns the folder's
    real path (links and ``..`` resolved), which is where the writer then builds and swaps.

    1. The output must not overlap an input (the files and folders the writer reads), after resolving links,
       in either direction: not the same folder, not inside an input folder, not holding an input.
    2. Unless ``adding`` (appending into an existing capture): an existing folder must be empty, or
       ``overwrite`` is given and it is recognisably a Deep4D capture or model folder (see
       :func:`deep4d_folder_kind`).  A folder of anyone else's files is never replaced.
       ``kinds`` (formats, e.g. ``{"deep4d-model", "deep4d-training"}`` for a model writer) narrows what may be
       replaced; the default is any Deep4D folder.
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
    kind = deep4d_folder_kind(real)
    if kinds is None:
        if kind is None:
            raise Deep4DError(f"{target}: not a Deep4D capture or model folder; --overwrite only replaces those "
                              "(move its files away or choose another folder)")
        return real
    wanted = sorted({FOLDER_NOUNS[k] for k in kinds})
    noun = " or ".join(wanted)
    manifests = " or ".join(n for n, f in DEEP4D_MANIFESTS.items() if f in kinds)
    if kind is None:
        raise Deep4DError(f"{target}: not a Deep4D {noun} folder (no {manifests}); it would be replaced (move its "
                          "files away or choose another folder)")
    if kind not in kinds:
        raise Deep4DError(f"{target}: a Deep4D {FOLDER_NOUNS[kind]} folder, not a {noun} folder; it would be "
                          "replaced (choose another folder)")
    return real


def check_writable(folder) -> None:
    """``folder`` (which exists) takes a new file: one is created and removed again, or a WriteError names
    the folder and the reason (read-only file system, no permission, not a folder, ...)."""
    probe = Path(folder) / f".deep4d-write-check-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        fd = os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
    except OSError as e:
        raise _write_error(folder, e) from None
    try:
        os.write(fd, b"deep4d")
    except OSError as e:
        raise _write_error(folder, e) from None
    finally:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(probe)


def _host_tag() -> str:
    import platform
    return re.sub(r"[^A-Za-z0-9]", "", platform.node())[:16] or "host"


def _temp_name(target: Path, tag: str) -> str:
    """``.<name>.<tag>-<host>-p<pid>-<random>``: whose it is, so a later run can tell a leftover from work."""
    return f".{target.name}.{tag}-{_host_tag()}-p{os.getpid()}-{uuid.uuid4().hex[:8]}"


# Windows: OpenProcess access right, GetExitCodeProcess's "still running" and OpenProcess's errors.
_PROCESS_QUERY_LIMITED_INFORMATION = 0x1000
_STILL_ACTIVE = 259
_ERROR_ACCESS_DENIED = 5
_ON_WINDOWS = os.name == "nt"          # tests set it to run the Windows probe with kernel32 mocked


def _kernel32():
    """kernel32 and ctypes.get_last_error, where the add-on runs on Windows (tests replace this)."""
    import ctypes
    from ctypes import wintypes
    k = ctypes.WinDLL("kernel32", use_last_error=True)
    k.OpenProcess.restype = wintypes.HANDLE
    k.OpenProcess.argtypes = (wintypes.DWORD, wintypes.BOOL, wintypes.DWORD)
    k.GetExitCodeProcess.argtypes = (wintypes.HANDLE, ctypes.POINTER(wintypes.DWORD))
    k.CloseHandle.argtypes = (wintypes.HANDLE,)
    return k, ctypes.get_last_error


def _pid_alive_windows(pid: int) -> bool:
    """OpenProcess + GetExitCodeProcess: a query that sends nothing.  ``os.kill(pid, 0)`` is no probe there:
    signal 0 is CTRL_C_EVENT (Ctrl+C to a console process group, perhaps the caller's own), and any other
    number terminates the process."""
    import ctypes
    k32, last_error = _kernel32()
    handle = k32.OpenProcess(_PROCESS_QUERY_LIMITED_INFORMATION, False, pid)
    if not handle:
        return last_error() == _ERROR_ACCESS_DENIED      # someone else's process; else no such process
    try:
        code = ctypes.c_ulong(0)
        if not k32.GetExitCodeProcess(handle, ctypes.pointer(code)):
            return True                                  # cannot tell: keep what it owns
        return code.value == _STILL_ACTIVE
    finally:
        k32.CloseHandle(handle)


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` of this host is running, without signalling it, on every shipped platform: the
    one liveness probe of the engine (leftover sweeps, training locks)."""
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return False
    if _ON_WINDOWS:
        return _pid_alive_windows(pid)
    try:
        os.kill(pid, 0)                                  # POSIX: signal 0 only checks
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True          # it exists (someone else's), or we cannot tell: keep its folder
    return True


_pid_alive = pid_alive


def sweep_leftovers(target) -> list:
    """Remove the temporary folders beside ``target`` that a process of this host left when it was killed
    outright (SIGKILL, a power cut: no clean-up ran): names this module gives (:func:`_temp_name`) whose pid is
    no longer running here.  Another host's folders, and running processes', are never touched.  Returns
    what was removed."""
    target = Path(target).absolute()
    pattern = re.compile(r"^\." + re.escape(target.name) + r"\.[a-z0-9]+-" + re.escape(_host_tag()) +
                         r"-p(\d+)-[0-9a-f]{8}$")
    removed = []
    try:
        entries = list(target.parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        m = pattern.match(entry.name)
        if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))) and entry.is_dir() \
                and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
    return removed


def build_dir_beside(target, tag: str = "build") -> Path:
    """A new empty hidden folder ``.<name>.<tag>-<host>-p<pid>-<random>`` beside ``target`` (created with its
    parents), after removing what killed runs of this host left there (:func:`sweep_leftovers`)."""
    target = Path(target).absolute()
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        sweep_leftovers(target)
        build = target.parent / _temp_name(target, tag)
        build.mkdir()
    except OSError as e:
        raise _write_error(target.parent, e) from None
    return build


def replace_folder(build, target) -> None:
    """Put the finished folder ``build`` at ``target``: renamed into place, or swapped with the folder there
    (two renames; the old folder is moved aside first and deleted only once the new one is in place)."""
    build, target = Path(build), Path(target)
    try:
        if target.exists():
            trash = target.parent / _temp_name(target, "old")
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
        raise _write_error(target, e, "cannot replace the folder") from None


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
        raise _write_error(target, e, "cannot move the new files in") from None


def remove_tree(path) -> None:
    """Delete a folder this program made (temporary or superseded), ignoring what is already gone."""
    shutil.rmtree(path, ignore_errors=True)
