"""Run the engine's command line with writes failing, as on a full disk or a read-only file system.

    python tests/fault_writes.py ERRNO PLACE [GLOB ...] -- COMMAND ARGS...

``ERRNO`` is ENOSPC, EROFS or EACCES.  Every write into a file whose path lies under PLACE (and whose name
matches one of the GLOBs, default all) fails with that error: ENOSPC on the first ``write`` (the file opens,
as on a full disk), EROFS/EACCES when the file is opened or created, and for EROFS/EACCES also creating
folders and renaming under PLACE.  Files the engine opens through Python (``open``/``io.open``/``os.open``)
are covered; that is every file it writes (torch, numpy and onnx all write through a Python file object).

Tests run as root here, so ``chmod`` would not stop a write: this is how the fault corpus makes writes fail.
"""
from __future__ import annotations

import builtins
import errno
import fnmatch
import io
import os
import sys
from pathlib import Path

_WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC


def install(code: str, place, globs=("*",)) -> None:
    err = getattr(errno, code)
    place = os.path.realpath(os.fspath(place))
    message = os.strerror(err)

    def hit(path) -> bool:
        try:
            p = os.path.realpath(os.fspath(path))
        except TypeError:             # a file descriptor
            return False
        return (p == place or p.startswith(place + os.sep)) and any(
            fnmatch.fnmatch(os.path.basename(p), g) for g in globs)

    def fail(path):
        raise OSError(err, message, os.fspath(path))

    class FullFile(io.RawIOBase):
        """A file on a full disk: it opens, every write fails."""

        def __init__(self, path):
            self.path = path

        def writable(self):
            return True

        def write(self, b):
            fail(self.path)

    real_open, real_os_open = builtins.open, os.open
    real_mkdir, real_rename, real_replace = os.mkdir, os.rename, os.replace

    def fake_open(file, mode="r", *args, **kwargs):
        if isinstance(file, (str, bytes, os.PathLike)) and any(c in mode for c in "wax+") and hit(file):
            if code != "ENOSPC":
                fail(file)
            real_open(file, mode, *args, **kwargs).close()        # the name exists, as on a full disk
            raw = FullFile(file)
            return raw if "b" in mode else io.TextIOWrapper(io.BufferedWriter(raw), encoding="utf-8")
        return real_open(file, mode, *args, **kwargs)

    def fake_os_open(path, flags, *args, **kwargs):
        if flags & _WRITE_FLAGS and hit(path):
            if code != "ENOSPC":
                fail(path)
        fd = real_os_open(path, flags, *args, **kwargs)
        if code == "ENOSPC" and flags & _WRITE_FLAGS and hit(path):
            _full_fds.add(fd)
        return fd

    _full_fds = set()
    real_write = os.write

    def fake_write(fd, data):
        if fd in _full_fds:
            raise OSError(err, message)
        return real_write(fd, data)

    real_close = os.close

    def fake_close(fd):
        _full_fds.discard(fd)
        return real_close(fd)

    def guarded(real):
        def f(*paths, **kwargs):
            if code != "ENOSPC" and any(hit(p) for p in paths if isinstance(p, (str, os.PathLike))):
                fail(paths[0])
            return real(*paths, **kwargs)
        return f

    builtins.open = io.open = fake_open
    os.open, os.write, os.close = fake_os_open, fake_write, fake_close
    os.mkdir, os.rename, os.replace = guarded(real_mkdir), guarded(real_rename), guarded(real_replace)


def main(argv) -> int:
    sep = argv.index("--")
    code, place, *globs = argv[:sep]
    install(code, place, globs or ("*",))
    root = str(Path(__file__).resolve().parents[1])
    if root not in sys.path:
        sys.path.insert(0, root)
    from deep4d_addon.cli import main as cli_main
    return cli_main(argv[sep + 1:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
