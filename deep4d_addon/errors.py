"""The one exception type of the engine.

Every error a person can act on is a :class:`Deep4DError` whose message names the file, frame or field at
fault.  The Blender side turns it into ``self.report({'ERROR'}, str(e))``; the CLI prints it as one line and
exits non-zero.
"""


class Deep4DError(Exception):
    """A problem with the user's input or environment, explained in the message."""
