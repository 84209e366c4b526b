"""BVH motion capture files read, and loaded into Blender space.

* :func:`read_bvh` returns the skeleton and motion exactly as the file states them (its own units and axes):
  the HIERARCHY is parsed by :mod:`.bvh_hierarchy`, the MOTION rows are streamed here into the arrays.
* :func:`load_bvh` reads and converts to Blender space: Z up, metres (see :func:`guess_scale`).
* Writing: :func:`.bvh_write.write_bvh`.

BVH semantics used throughout: a joint's rotation channels are intrinsic Euler angles in the order the
channels are listed (``Zrotation Xrotation Yrotation`` means ``R = Rz @ Rx @ Ry``); position channels on the
root are absolute (its OFFSET is ignored), position channels on any other joint replace its OFFSET for that
frame.  Joint names that contain spaces are joined with ``_`` and duplicate names get ``.001``, ``.002`` ...,
as Blender's importer does, so names match the bones Blender makes.  Error messages count lines from 1 and
frames from 0 (the first MOTION row is frame 0).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..rig import quat
from ..core.errors import Deep4DError
from .bvh_hierarchy import Tokens, parse_hierarchy
from ..rig.skeleton import Motion, Skeleton, convert_y_up_to_z_up, forward_kinematics

__all__ = ["BvhInfo", "read_bvh", "load_bvh", "figure_height", "guess_scale", "CMU_UNIT"]

# One CMU (cgspeed) unit is 1/0.45 inch.
CMU_UNIT = 0.0254 / 0.45
MIN_FIGURE_M, MAX_FIGURE_M = 0.01, 1000.0      # a figure's height in metres at a given scale
MAX_FRAME_TIME = 60.0         # seconds a frame at most (a Frame Time of 1e308 made the resampler overflow)


@dataclass
class BvhInfo:
    """What a file said besides the skeleton and motion.

    ``channels[j]`` lists joint ``j``'s channel names as written (normalised case, e.g. ``"Zrotation"``),
    ``columns[j]`` is the index of its first channel in a MOTION row, ``rotation_orders[j]`` the axes of its
    rotation channels in file order (``"ZYX"``; ``""`` if it has none).
    """
    path: str
    channels: list[list[str]]
    columns: list[int]
    rotation_orders: list[str]
    frame_time: float
    num_frames: int
    num_channels: int = 0
    joint_lines: list[int] = field(default_factory=list)   # line of each ROOT/JOINT keyword (1-based)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time


# --------------------------------------------------------------------------------------------------------
# Reading

_FRAMES_RE = re.compile(r"^\s*frames\s*:?\s*(\S*)\s*$", re.IGNORECASE)
_FTIME_RE = re.compile(r"^\s*frame\s*time\s*:?\s*(\S*)\s*$", re.IGNORECASE)


BLOCK = 4 << 20                 # bytes of text read and parsed at a time
MAX_HEAD = 64 << 20             # bytes of HIERARCHY at most (10,000 joints take ~1 MB)
MAX_LINE = 64 << 20             # bytes a line at most
MAX_POSES = 100_000_000         # frames x joints a file may hold (10^6 frames of 100 joints: 3 GiB of rotations)
_MOTION_RE = re.compile(rb"^[ \t\x0b\x0c]*motion[ \t\x0b\x0c]*$", re.IGNORECASE | re.MULTILINE)
NL = b"\n"
_SPACE = np.zeros(256, dtype=bool)
_SPACE[[9, 10, 11, 12, 13, 32]] = True


def _blocks(f, label):
    """The file's bytes in blocks that end at a line's end (but the last), CRLF and lone CR made LF, each
    with the number of lines before it; a NUL byte is refused naming its line."""
    before, carry = 0, b""
    while True:
        chunk = f.read(BLOCK)
        if chunk.endswith(b"\r"):
            chunk += f.read(1)                              # a CRLF split between two reads
        data = carry + chunk
        if not chunk:
            if data:
                yield data, before
            return
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
        cut = data.rfind(b"\n") + 1
        block, carry = data[:cut], data[cut:]
        if len(carry) > MAX_LINE:
            at = before + block.count(NL) + 1
            raise Deep4DError(f"{label} line {at}: longer than {MAX_LINE >> 20} MiB; not a BVH text file")
        if block:
            _check_nul(block, before + 1, label)
            yield block, before
            before += block.count(NL)
    # (the last block, without a final line end, is checked for NUL by its reader)


class _Lines:
    """The lines after MOTION, one at a time (the header), then the rest as blocks (the rows)."""

    def __init__(self, rest: bytes, line: int, blocks):
        self.buf, self.line, self.blocks = rest, line, blocks     # ``line``: 1-based line of buf's first line

    def next(self):
        """(1-based line number, text) of the next line; (line, None) at the end of the file."""
        while b"\n" not in self.buf:
            more = next(self.blocks, None)
            if more is None:
                if not self.buf:
                    return self.line, None
                text, self.buf = self.buf, b""
                return self.line, _text(text)
            self.buf += more[0]
        k = self.buf.index(b"\n")
        text, self.buf = self.buf[:k], self.buf[k + 1:]
        self.line += 1
        return self.line - 1, _text(text)

    def rest(self):
        if self.buf:
            yield self.buf, self.line
        for block, before in self.blocks:
            yield block, before + 1


def _text(b: bytes) -> str:
    return b.decode("utf-8", errors="replace")


def _check_nul(data: bytes, first_line: int, label: str) -> None:
    nul = data.find(b"\0")
    if nul >= 0:
        at = first_line + data.count(NL, 0, nul)
        raise Deep4DError(f"{label} line {at}: binary data (a NUL byte), not a BVH text file")


def _open_text(path: Path, label: str):
    """The file as a binary stream of UTF-8 (a UTF-16 file with its byte-order mark, from some Windows tools,
    is converted whole: rare, and small)."""
    import io
    try:
        f = open(path, "rb")
        first = f.read(2)
    except OSError as e:
        raise Deep4DError(f"{path}: cannot read ({e.strerror or e})") from None
    if first in (b"\xff\xfe", b"\xfe\xff"):
        with f:
            text = (first + f.read()).decode("utf-16", errors="replace")
        return io.BytesIO(text.encode("utf-8"))
    f.seek(0)
    return f


def _header_line(stream, regex, expected: str, label: str):
    """(line number, match) of the MOTION header's next non-blank line, or one line saying what was expected."""
    n, line = stream.next()
    while line is not None and not line.strip():
        n, line = stream.next()
    m = regex.match(line) if line is not None else None
    if m is None:
        raise Deep4DError(f"{label} line {n}: expected {expected}")
    return n, m


def read_bvh(path) -> tuple[Skeleton, Motion, BvhInfo]:
    """Read a BVH file as it is: the file's own units and axes (usually Y up).

    Returns the skeleton (End Sites in ``end_sites``), the motion (``local_translations`` filled when any
    non-root joint has position channels) and a :class:`BvhInfo`.  Any problem raises :class:`Deep4DError`
    naming the file and the line (hierarchy) or the frame, counted from 0, and line (motion).

    In one pass and bounded memory: the MOTION rows are parsed :data:`BLOCK` bytes at a time by numpy
    straight into the motion's arrays (no Python list of the values), with a cancel point for each block; the
    limits (:data:`.bvh_hierarchy.MAX_JOINTS`, :data:`MAX_POSES`, :data:`MAX_HEAD`, :data:`MAX_LINE`) are refused with one
    line before the rows are read.
    """
    path = Path(path)
    label = path.name
    with _open_text(path, label) as f:
        try:
            return _read(f, path, label)
        except OSError as e:
            raise Deep4DError(f"{path}: cannot read ({e.strerror or e})") from None


def _read(f, path: Path, label: str):
    blocks = _blocks(f, label)
    head, found, size = [], None, 0
    for block, before in blocks:
        m = _MOTION_RE.search(block)
        if m is not None:
            head.append(block[:m.start()])
            found = (before + block.count(b"\n", 0, m.start()) + 1, block[m.end() + 1:])
            break
        head.append(block)
        size += len(block)
        if size > MAX_HEAD:
            raise Deep4DError(f"{label}: no MOTION line in the first {MAX_HEAD >> 20} MiB; the HIERARCHY is longer "
                              "than a BVH file's may be")
    head = b"".join(head)
    if found is None:
        _check_nul(head, 1, label)
    text = _text(head).lstrip("\ufeff")
    if found is None and not text.strip():
        raise Deep4DError(f"{label}: the file is empty")
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()                         # the head ends at a line's end (the MOTION line's start)
    names, parents, offsets, end_sites, channels, joint_lines = parse_hierarchy(Tokens(lines, 1, label))
    if found is None:
        raise Deep4DError(f"{label}: no MOTION section after the HIERARCHY")
    motion_line, rest = found
    stream = _Lines(rest, motion_line + 1, blocks)

    # --- MOTION header
    n, m = _header_line(stream, _FRAMES_RE, "'Frames: N' after MOTION", label)
    try:
        num_frames = int(m.group(1))
    except ValueError:
        raise Deep4DError(f"{label} line {n}: frame count {m.group(1)!r} is not a whole number") from None
    if num_frames < 0:
        raise Deep4DError(f"{label} line {n}: negative frame count {num_frames}")
    J = len(names)
    if num_frames * J > MAX_POSES:
        raise Deep4DError(f"{label} line {n}: {num_frames:,} frames of {J:,} joints are more than {MAX_POSES:,} "
                          f"joint poses (their rotations would take {num_frames * J * 32 / 2**30:.1f} GiB); split the "
                          "clip")
    frames_line = n
    n, m = _header_line(stream, _FTIME_RE, "'Frame Time: seconds' after Frames", label)
    try:
        frame_time = float(m.group(1))
    except ValueError:
        raise Deep4DError(f"{label} line {n}: Frame Time {m.group(1)!r} is not a number") from None
    if not (np.isfinite(frame_time) and frame_time > 0.0):
        raise Deep4DError(f"{label} line {n}: Frame Time must be positive, got {m.group(1)}")
    if not np.isfinite(1.0 / frame_time):
        raise Deep4DError(f"{label} line {n}: Frame Time {m.group(1)} is too small (the frame rate would be "
                          "infinite)")
    if frame_time > MAX_FRAME_TIME:
        raise Deep4DError(f"{label} line {n}: Frame Time {m.group(1)} is too long (at most {MAX_FRAME_TIME:g} s "
                          "a frame)")
    time_line = n

    # --- MOTION rows, block by block, into the motion's arrays
    columns, c = [], 0
    for ch in channels:
        columns.append(c)
        c += len(ch)
    num_channels = c
    out = _MotionArrays(offsets, parents, channels, columns, num_frames)
    _read_rows(stream.rest(), out, label, num_frames, num_channels, frames_line, time_line)
    skeleton = Skeleton(names, parents, offsets, end_sites)
    motion = Motion(out.root_pos, out.rot, 1.0 / frame_time, out.trans)
    info = BvhInfo(str(path), channels, columns, out.orders, frame_time, num_frames, num_channels, joint_lines)
    return skeleton, motion, info


class _MotionArrays:
    """The motion's arrays, allocated once, filled a run of frames at a time from MOTION values."""

    def __init__(self, offsets, parents, channels, columns, T):
        J = len(parents)
        self.rot = quat.identity((T, J))
        self.root_pos = np.repeat(offsets[:1], T, axis=0)
        self.trans = None
        self.orders, rot_cols, self.pos = [], [], []
        for j, chs in enumerate(channels):
            self.orders.append("".join(ch[0] for ch in chs if ch.endswith("rotation")))
            rot_cols.append([columns[j] + k for k, ch in enumerate(chs) if ch.endswith("rotation")])
            pos_cols = {ch[0]: columns[j] + k for k, ch in enumerate(chs) if ch.endswith("position")}
            if not pos_cols:
                continue
            if parents[j] >= 0 and self.trans is None:
                self.trans = np.repeat(offsets[None], T, axis=0)
            target = self.root_pos if parents[j] < 0 else None
            self.pos.append((j, target, [(a, pos_cols[axis]) for a, axis in enumerate("XYZ") if axis in pos_cols]))
        # One from_euler call per distinct rotation order, over the frames and joints that use it.
        self.by_order = []
        for order in sorted(set(self.orders) - {""}):
            js = [j for j in range(J) if self.orders[j] == order]
            self.by_order.append((order, np.array(js), np.array([rot_cols[j] for j in js])))

    def fill(self, r0: int, data: np.ndarray) -> None:
        r1 = r0 + len(data)
        for j, target, cols in self.pos:
            dest = self.root_pos if target is not None else self.trans[:, j]
            for a, col in cols:
                dest[r0:r1, a] = data[:, col]
        for order, js, cols in self.by_order:
            self.rot[r0:r1, js] = quat.from_euler(data[:, cols], order, degrees=True)

    def finish(self) -> None:
        if self.trans is not None:
            self.trans[:, 0] = self.root_pos


def _first_bad_value(block: bytes, line0: int, row0: int, label: str) -> Deep4DError | None:
    """The message for the first value of ``block`` that is not a finite number (the slow path: a block that
    numpy could not read whole)."""
    row = row0
    for k, line in enumerate(_text(block).split("\n")):
        values = line.split()
        if not values:
            continue
        for v in values:
            try:
                ok = np.isfinite(float(v))
            except ValueError:
                ok = False
            if not ok:
                return Deep4DError(f"{label} frame {row} (line {line0 + k}): {v!r} is not a number")
        row += 1
    return None


def _read_rows(blocks, out: _MotionArrays, label: str, T: int, C: int, frames_line: int, time_line: int) -> None:
    """Parse the MOTION rows into ``out``; the checks and messages of a whole-file read, in its order: the
    row count (truncated, or rows past Frames), a row of another length, then a value that is not a number."""
    import warnings
    from ..core import cancel
    rows = 0
    last = None                 # (line, values) of the last non-blank row
    extra_line = None           # line of frame T (one row past the count)
    bad_count = None            # (frame, line, values) of the first row of another length
    bad_value = None            # the message for the first value that is not a number
    for block, line0 in blocks:
        cancel.check_active(at=f"reading {label} frame {rows}")
        _check_nul(block, line0, label)
        a = np.frombuffer(block, dtype=np.uint8)
        space = _SPACE[a]
        starts = np.flatnonzero(~space & np.concatenate(([True], space[:-1])))
        newlines = np.flatnonzero(a == 10)
        n_lines = len(newlines) + (0 if block.endswith(b"\n") else 1)
        counts = np.bincount(np.searchsorted(newlines, starts), minlength=n_lines)
        del space, starts
        filled = np.flatnonzero(counts)
        n = len(filled)
        if not n:
            continue
        row_counts = counts[filled]
        if extra_line is None and rows + n > T:
            extra_line = line0 + int(filled[T - rows])
        if bad_count is None:
            wrong = np.flatnonzero(row_counts[:max(T - rows, 0)] != C)
            if len(wrong):
                w = int(wrong[0])
                bad_count = (rows + w, line0 + int(filled[w]), int(row_counts[w]))
        last = (line0 + int(filled[-1]), int(row_counts[-1]))
        if bad_count is None and bad_value is None and rows + n <= T:
            with warnings.catch_warnings():
                warnings.simplefilter("error", DeprecationWarning)
                try:
                    values = np.fromstring(block.decode("latin-1"), dtype=np.float64, sep=" ")
                except (DeprecationWarning, ValueError):
                    values = None
            if values is None or len(values) != n * C or not np.isfinite(values).all():
                bad_value = _first_bad_value(block, line0, rows, label)
                if bad_value is None:               # numpy stopped where Python's float reads on ("1_0")
                    try:
                        values = np.array(_text(block).split(), dtype=np.float64)
                    except ValueError:
                        values = None
                    if values is None or len(values) != n * C:
                        bad_value = Deep4DError(f"{label}: MOTION values near frame {rows} could not be read")
            if bad_value is None:
                out.fill(rows, values.reshape(n, C))
            del values
        rows += n
    if rows != T:
        header = f"line {frames_line} says {T} frames"
        if rows < T:
            where = f"line {last[0]}" if last else f"line {time_line}"
            short = last is not None and last[1] < C
            end = f"{where} (frame {rows - 1}) has {last[1]} of {C} values" if short else f"the rows end at {where}"
            raise Deep4DError(f"{label}: the file is truncated: {header}, MOTION has {rows} rows and {end}")
        raise Deep4DError(f"{label}: {header}, MOTION has {rows} rows (frame {T} is on line {extra_line})")
    if bad_count is not None:
        f, line, got = bad_count
        raise Deep4DError(f"{label} frame {f} (line {line}): {got} values, expected {C}")
    if bad_value is not None:
        raise bad_value
    out.finish()


# --------------------------------------------------------------------------------------------------------
# Units

def _points_with_end_sites(skeleton: Skeleton, pos: np.ndarray, rot: np.ndarray | None) -> np.ndarray:
    """Joint positions (J, 3) plus End Site positions; ``rot`` (J, 4) world rotations or None for rest."""
    ends = []
    for j, off in skeleton.end_sites.items():
        off = np.asarray(off, dtype=np.float64)
        ends.append(pos[j] + (off if rot is None else quat.rotate(rot[j], off)))
    return np.concatenate([pos, np.array(ends).reshape(-1, 3)], axis=0)


def figure_height(skeleton: Skeleton, motion: Motion | None = None, up: int = 1) -> float:
    """Height of the figure along axis ``up`` (1 = the file's Y), in the skeleton's units.

    The vertical extent of the joints and End Sites, taken as the larger of the rest pose and the first frame.
    Both are needed: most files stand upright in the rest pose, but some only do once the motion's rotations
    are applied (Reallusion CC rigs: the root ``RL_BoneRoot`` is turned -90 degrees about X, and the offsets
    below it point every which way), and some first frames crouch or lie while the rest pose stands.
    """
    rest = _points_with_end_sites(skeleton, skeleton.rest_positions(), None)
    h = float(np.ptp(rest[:, up]))
    if motion is not None and motion.num_frames:
        first = Motion(motion.root_positions[:1], motion.local_rotations[:1], motion.fps,
                       None if motion.local_translations is None else motion.local_translations[:1])
        pos, rot = forward_kinematics(skeleton, first)
        h = max(h, float(np.ptp(_points_with_end_sites(skeleton, pos[0], rot[0])[:, up])))
    return h


def guess_scale(height: float) -> float:
    """Metres per file unit for a human figure ``height`` units tall.

    About 1.4-2.1 -> metres (1); 15-28 -> CMU units (1/0.45 inch); 55-80 -> inches; 120-220 -> centimetres;
    anything else is scaled so the figure is 1.75 m tall.
    """
    if 1.4 <= height <= 2.1:
        return 1.0
    if 15.0 <= height <= 28.0:
        return CMU_UNIT
    if 55.0 <= height <= 80.0:
        return 0.0254
    if 120.0 <= height <= 220.0:
        return 0.01
    if not (np.isfinite(height) and height > 0.0):
        raise Deep4DError(f"cannot infer units: the figure has height {height}")
    return 1.75 / height


def load_bvh(path, scale="auto") -> tuple[Skeleton, Motion, float]:
    """Read a BVH and convert it to Blender space (Z up, metres).

    ``scale`` is metres per file unit, or ``"auto"`` to infer it from :func:`figure_height` with
    :func:`guess_scale`.  Returns the skeleton, the motion and the scale applied.
    """
    skeleton, motion, _info = read_bvh(path)
    if isinstance(scale, str):
        if scale != "auto":
            raise Deep4DError(f"{Path(path).name}: scale must be a number or 'auto', got {scale!r}")
        height = figure_height(skeleton, motion)
        try:
            s = guess_scale(height)
        except Deep4DError as e:
            raise Deep4DError(f"{Path(path).name}: {e}") from None
    else:
        s = float(scale)
        if not (np.isfinite(s) and s > 0.0):
            raise Deep4DError(f"{Path(path).name}: scale must be positive, got {scale!r}")
        with np.errstate(over="ignore", under="ignore"):
            metres = figure_height(skeleton, motion) * s
        if not MIN_FIGURE_M <= metres <= MAX_FIGURE_M:      # else every bone is "zero-length" (1e-308)
            raise Deep4DError(f"{Path(path).name}: at scale {s:g} metres a file unit the figure is {metres:.3g} m "
                              f"tall, not from {MIN_FIGURE_M:g} to {MAX_FIGURE_M:g} m; check the scale")
    sk, mo = convert_y_up_to_z_up(skeleton, motion, s)
    return sk, mo, s
