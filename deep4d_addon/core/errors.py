"""The one exception type of the engine, and how a path looks in its messages.

Every error a person can act on is a :class:`Deep4DError` whose message names the file, frame or field at
fault.  The Blender side turns it into ``self.report({'ERROR'}, str(e))``; the CLI prints it as one line and
exits non-zero.

A file name that is not valid UTF-8 reaches Python as a string with lone surrogates (``os.fsdecode``'s
surrogate escapes, or unpaired UTF-16 halves on Windows); such a string can be neither printed as UTF-8 nor
stored in a Blender string property.  :func:`shown` is the one rule for "a path as shown in messages": each
lone surrogate becomes U+FFFD, the replacement character.  Every Deep4DError message goes through it, so no
message needs to remember.  (Machine-readable output, such as the CLI's JSON results, keeps the path as it
is, so a program can still open it.)
"""
from __future__ import annotations

import os
import re

_LONE_SURROGATE = re.compile("[\ud800-\udfff]")


def shown(text) -> str:
    """``text`` (a str, a path or bytes) as shown to a person: what is not valid UTF-8 becomes U+FFFD."""
    if isinstance(text, os.PathLike):
        text = os.fspath(text)
    if isinstance(text, (bytes, bytearray)):
        return bytes(text).decode("utf-8", "replace")
    return _LONE_SURROGATE.sub("\ufffd", str(text))


class Deep4DError(Exception):
    """A problem with the user's input or environment, explained in the message."""

    def __init__(self, *args):
        super().__init__(*(shown(a) if isinstance(a, str) else a for a in args))
