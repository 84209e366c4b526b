"""What the frame handler is told, below every other glue module (they all import this one, it imports none).

The frame handler (:mod:`.handlers`) does only the work of the frame: it does not rebuild what a character
plays, nor look for characters in the scene, unless it was told that something changed.  It is told here:

* :func:`mark_stale` (one character): its settings changed (a property's ``update=``, an operator's
  :func:`refresh_object`, :func:`.sources.changed` after a script edited its baked ID properties);
* :func:`mark_all_stale` (every character, and which objects are characters): a file was loaded, an undo or
  redo, a scene or collection changed (depsgraph updates), a character made or removed.

What is not an event (files on disk, ID properties a script replaced without saying so) is looked at by a
check at most once every :data:`~.deep4d_addon.playback.frames.CHECK_EVERY` seconds of
:func:`~.deep4d_addon.playback.frames.clock` (tests replace that clock instead of sleeping), or when a read fails.

:func:`paused` stops the characters from playing while an operator steps the scene (sampling an armature), and
:func:`refresh_object` shows one character now: it calls what :mod:`.handlers` registered
(:func:`set_refresher`), so the modules below the handler (``character``, ``sources``, ``mocap``, the
operators) show a character without importing it.
"""
from __future__ import annotations

import contextlib

_paused = 0
_epoch = 0                          # bumped when every character is stale
_versions: dict[int, int] = {}      # session_uid -> bumps of one character
_refresher = None


@contextlib.contextmanager
def paused():
    """No character is played inside this block: frame changes write nothing (an operator stepping the scene
    through an armature's action to sample it).  The caller sets the scene's frame back afterwards, which
    shows the characters that frame again."""
    global _paused
    _paused += 1
    try:
        yield
    finally:
        _paused -= 1


def is_paused() -> bool:
    return _paused > 0


def mark_stale(obj) -> None:
    """The character's settings or data changed: what it plays is looked at again before its next frame."""
    key = obj.session_uid
    _versions[key] = _versions.get(key, 0) + 1


def mark_all_stale() -> None:
    """Every character is looked at again, and which objects are characters (load, undo, a scene edit)."""
    global _epoch
    _epoch += 1


def epoch() -> int:
    """Changes whenever :func:`mark_all_stale` is called (the handler's list of characters is made again)."""
    return _epoch


def stamp(obj) -> tuple:
    """What the handler was told about this character so far: equal stamps, nothing was told in between."""
    return (_epoch, _versions.get(obj.session_uid, 0))


def set_refresher(fn) -> None:
    """``fn(scene, obj, depsgraph=None)`` shows one character's current frame (the handler registers it)."""
    global _refresher
    _refresher = fn


def refresh_object(scene, obj, depsgraph=None) -> None:
    """Show what the character plays now (its settings changed): it is marked stale, then written.  Never
    raises (the handler's rule); does nothing before the handler is registered."""
    try:
        mark_stale(obj)
    except (ReferenceError, AttributeError):        # a removed object: the refresher says so once
        pass
    if _refresher is not None:
        _refresher(scene, obj, depsgraph)
