"""The one way the add-on writes an ID property that holds arrays (issue 23, item 1).

Blender 5.0.1 corrupts its heap when an existing ID-property array is replaced in place by a longer array
given as a numpy array (``o["x"] = np.zeros(11280, np.float32); o["x"] = np.ones(20000, np.float32)``
aborts with "double free or corruption"), and likewise for an array inside a group (``o["g"]["warp"] = ...``).
Deleting the old property first, then assigning, never reuses the old buffer.  Every write of a baked
array, a table of arrays or the motion graph goes through :func:`store` (a test reads the add-on's source
for any other subscript assignment).
"""


def store(owner, key: str, value) -> None:
    """``owner[key] = value`` on an ID (an object) or an ID-property group, the old property deleted first."""
    if key in owner:
        del owner[key]
    owner[key] = value
