"""A motion's timing: resampled to another frame rate, and the lead-in before the take proper (numpy only).

The mocap drive and the synthetic capture's BVH motions both resample a file's motion to the capture's frame
rate and may drop its lead-in (a reference pose glued before the take, as in the cgspeed CMU conversions), so
the two line up frame for frame.
"""
from __future__ import annotations

import numpy as np

from ..core.errors import Deep4DError
from . import quat
from .skeleton import Motion

def lead_in(motion: Motion) -> int:
    """How many leading frames to drop: a reference pose glued before the take (the cgspeed T-pose frame)
    or a lead-in that snaps into the motion, i.e. frames that jump far more than the take itself moves."""
    T = motion.num_frames
    if T < 4:
        return 0
    q = motion.local_rotations
    d = np.abs(np.sum(q[1:] * q[:-1], axis=-1))
    jump = np.degrees(2 * np.arccos(np.clip(d, 0.0, 1.0))).max(axis=1)      # (T-1,) worst joint per frame
    limit = max(10.0, 8.0 * float(np.median(jump)))
    skip = 0
    while skip < min(T // 10 + 1, T - 2) and jump[skip] > limit:
        skip += 1
    return skip


# The most frames a resampled motion may have (a drive's codes, like an animate performance's plan.MAX_FRAMES).
MAX_RESAMPLED_FRAMES = 2_000_000


def resample(motion: Motion, fps: float, name: str = "the motion") -> Motion:
    """The motion at ``fps`` (linear root, slerp rotations); same duration.  A Deep4DError naming ``name`` when
    that is more than :data:`MAX_RESAMPLED_FRAMES` frames (a Frame Time of 1e308 was an OverflowError)."""
    if abs(motion.fps - fps) < 1e-6 or motion.num_frames < 2:
        return Motion(motion.root_positions.copy(), motion.local_rotations.copy(), fps)
    T = motion.num_frames
    with np.errstate(over="ignore"):
        dur = (T - 1) / motion.fps
        frames = dur * fps
    if not (np.isfinite(frames) and frames < MAX_RESAMPLED_FRAMES):
        count = f"{frames:.3g}" if np.isfinite(frames) else "infinitely many"
        raise Deep4DError(f"{name}: {T:,} frames at {motion.fps:.6g} fps are {count} frames at {fps:.6g} fps, more "
                          f"than the {MAX_RESAMPLED_FRAMES:,} a drive makes")
    n = int(np.floor(frames + 1e-6)) + 1
    src = np.arange(n) * (motion.fps / fps)
    i0 = np.clip(np.floor(src).astype(int), 0, T - 1)
    i1 = np.clip(i0 + 1, 0, T - 1)
    w = src - i0
    root = (1 - w)[:, None] * motion.root_positions[i0] + w[:, None] * motion.root_positions[i1]
    rots = quat.slerp(motion.local_rotations[i0], motion.local_rotations[i1], w[:, None])
    return Motion(root, rots, fps)
