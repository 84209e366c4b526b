"""BVH motion capture files: read, write, and load into Blender space.

* :func:`read_bvh` returns the skeleton and motion exactly as the file states them (its own units and axes).
* :func:`load_bvh` reads and converts to Blender space: Z up, metres (see :func:`guess_scale`).
* :func:`write_bvh` takes a Blender-space skeleton and motion and writes the conventional Y-up, metres file,
  so Blender's own importer with its default settings gives the same Z-up pose back.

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
from itertools import chain
from pathlib import Path

import numpy as np

from . import quat
from .fileio import atomic_open
from .errors import Deep4DError
from .skeleton import Motion, Skeleton, convert_y_up_to_z_up, forward_kinematics

__all__ = ["BvhInfo", "read_bvh", "write_bvh", "load_bvh", "figure_height", "guess_scale", "CMU_UNIT"]

# One CMU (cgspeed) unit is 1/0.45 inch.
CMU_UNIT = 0.0254 / 0.45

_CHANNELS = {
    "xposition": "Xposition", "yposition": "Yposition", "zposition": "Zposition",
    "xrotation": "Xrotation", "yrotation": "Yrotation", "zrotation": "Zrotation",
}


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

class _Tokens:
    """The hierarchy as (token, line number) pairs, with braces split off into tokens of their own."""

    def __init__(self, lines: list[str], first_line: int, label: str):
        self.label = label
        self.items: list[tuple[str, int]] = []
        for n, line in enumerate(lines, start=first_line):
            for tok in line.replace("{", " { ").replace("}", " } ").split():
                self.items.append((tok, n))
        self.i = 0
        self.last_line = first_line + max(len(lines) - 1, 0)

    def peek(self):
        return self.items[self.i] if self.i < len(self.items) else (None, self.last_line)

    def take(self):
        item = self.peek()
        self.i += 1
        return item

    def rest_of_line(self, line: int) -> list[str]:
        out = []
        while self.i < len(self.items) and self.items[self.i][1] == line and self.items[self.i][0] != "{":
            out.append(self.items[self.i][0])
            self.i += 1
        return out

    def error(self, line: int, msg: str) -> Deep4DError:
        return Deep4DError(f"{self.label} line {line}: {msg}")


def _parse_floats(tok: _Tokens, count: int, what: str, line: int) -> np.ndarray:
    vals = []
    for _ in range(count):
        t, n = tok.peek()
        if t is None or n != line:
            raise tok.error(line, f"{what} needs {count} numbers, found {len(vals)}")
        try:
            vals.append(float(t))
        except ValueError:
            raise tok.error(n, f"{what}: {t!r} is not a number") from None
        tok.take()
    v = np.array(vals)
    if not np.all(np.isfinite(v)):
        raise tok.error(line, f"{what} is not finite")
    return v


def _parse_hierarchy(tok: _Tokens):
    """Parse ``HIERARCHY ROOT ... }``; returns names, parents, offsets, end sites, channels, lines."""
    t, n = tok.take()
    if t is None:
        raise Deep4DError(f"{tok.label}: the file is empty")
    if t.upper() != "HIERARCHY":
        raise tok.error(n, f"expected HIERARCHY, found {t!r}")

    names: list[str] = []
    parents: list[int] = []
    offsets: list[np.ndarray | None] = []
    channels: list[list[str]] = []
    joint_lines: list[int] = []
    end_sites: dict[int, np.ndarray] = {}
    # Stack of open blocks: (kind, joint index or parent index for End Site, line of the keyword).
    stack: list[tuple[str, int, int]] = []

    def open_joint(kind: str, line: int, parent: int):
        parts = tok.rest_of_line(line)
        if not parts:
            raise tok.error(line, f"{kind} without a name")
        name = "_".join(parts)
        if name in names:
            base, k = name, 1
            while (name := f"{base}.{k:03d}") in names:
                k += 1
        b, bn = tok.take()
        if b != "{":
            raise tok.error(bn, f"expected '{{' after {kind} {name}" + ("" if b is None else f", found {b!r}"))
        names.append(name)
        parents.append(parent)
        offsets.append(None)
        channels.append([])
        joint_lines.append(line)
        stack.append(("joint", len(names) - 1, line))

    t, n = tok.take()
    if t is None:
        raise tok.error(n, "HIERARCHY has no ROOT")
    if t.upper() != "ROOT":
        raise tok.error(n, f"expected ROOT, found {t!r}")
    open_joint("ROOT", n, -1)

    while stack:
        t, n = tok.take()
        kind, j, kw_line = stack[-1]
        if t is None:
            what = f"JOINT {names[j]}" if kind == "joint" else f"End Site of {names[j]}"
            raise Deep4DError(f"{tok.label}: HIERARCHY ends at line {n} with {len(stack)} unclosed '{{' "
                              f"(the innermost opened by {what} on line {kw_line})")
        u = t.upper()
        if u == "OFFSET":
            off = _parse_floats(tok, 3, "OFFSET", n)
            if kind == "end":
                end_sites.setdefault(j, off)
            else:
                offsets[j] = off
        elif u == "CHANNELS":
            if kind == "end":
                raise tok.error(n, f"End Site of {names[j]} cannot have CHANNELS")
            c, cn = tok.take()
            try:
                count = int(c)
            except (TypeError, ValueError):
                raise tok.error(n, f"CHANNELS of {names[j]}: expected a channel count, found {c!r}") from None
            listed = tok.rest_of_line(n)
            if len(listed) != count:
                raise tok.error(n, f"CHANNELS of {names[j]} says {count} but lists {len(listed)}")
            norm = []
            for ch in listed:
                if ch.lower() not in _CHANNELS:
                    raise tok.error(n, f"unknown channel {ch!r} on {names[j]}")
                norm.append(_CHANNELS[ch.lower()])
            if len(set(norm)) != len(norm):
                raise tok.error(n, f"CHANNELS of {names[j]} repeats a channel")
            channels[j] = norm
        elif u == "JOINT":
            if kind == "end":
                raise tok.error(n, f"JOINT inside the End Site of {names[j]}")
            open_joint("JOINT", n, j)
        elif u == "END":
            if kind == "end":
                raise tok.error(n, f"End Site inside the End Site of {names[j]}")
            s, sn = tok.take()
            if s is None or s.upper() != "SITE":
                raise tok.error(n, f"expected 'End Site', found 'End {s}'")
            tok.rest_of_line(n)          # some exporters name their end sites; ignore the name
            b, bn = tok.take()
            if b != "{":
                raise tok.error(bn, f"expected '{{' after End Site of {names[j]}")
            stack.append(("end", j, n))
        elif t == "}":
            stack.pop()
            if kind == "joint" and offsets[j] is None:
                raise tok.error(kw_line, f"JOINT {names[j]} has no OFFSET")
            if kind == "end" and j not in end_sites:
                raise tok.error(kw_line, f"End Site of {names[j]} has no OFFSET")
        elif t == "{":
            raise tok.error(n, "unexpected '{'")
        else:
            raise tok.error(n, f"unexpected {t!r} in {'JOINT ' + names[j] if kind == 'joint' else 'End Site'}")

    t, n = tok.peek()
    if t is not None:
        if t.upper() == "ROOT":
            raise tok.error(n, "a second ROOT; files with several skeletons are not supported")
        if t == "}":
            raise tok.error(n, "'}' without matching '{'")
        raise tok.error(n, f"unexpected {t!r} after the hierarchy (is the MOTION line missing?)")
    return names, parents, np.array(offsets), end_sites, channels, joint_lines


_FRAMES_RE = re.compile(r"^\s*frames\s*:?\s*(\S*)\s*$", re.IGNORECASE)
_FTIME_RE = re.compile(r"^\s*frame\s*time\s*:?\s*(\S*)\s*$", re.IGNORECASE)


def _next_nonblank(lines: list[str], i: int) -> int:
    while i < len(lines) and not lines[i].strip():
        i += 1
    return i


def read_bvh(path) -> tuple[Skeleton, Motion, BvhInfo]:
    """Read a BVH file as it is: the file's own units and axes (usually Y up).

    Returns the skeleton (End Sites in ``end_sites``), the motion (``local_translations`` filled when any
    non-root joint has position channels) and a :class:`BvhInfo`.  Any problem raises :class:`Deep4DError`
    naming the file and the line (hierarchy) or the frame, counted from 0, and line (motion).
    """
    path = Path(path)
    label = path.name
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise Deep4DError(f"{path}: cannot read ({e.strerror or e})") from None
    if raw[:2] in (b"\xff\xfe", b"\xfe\xff"):          # UTF-16 with its byte-order mark (some Windows tools)
        text = raw.decode("utf-16", errors="replace")
    else:
        text = raw.decode("utf-8", errors="replace")
    text = text.lstrip("\ufeff")
    if not text.strip():
        raise Deep4DError(f"{label}: the file is empty")
    nul = text.find("\0")
    if nul >= 0:                       # text files never hold NUL: an image, an archive, an FBX, a .blend ...
        line = len((text[:nul] + "x").splitlines())
        raise Deep4DError(f"{label} line {line}: binary data (a NUL byte), not a BVH text file")
    lines = text.splitlines()          # CRLF, LF and lone CR alike

    motion_line = next((i for i, l in enumerate(lines) if l.strip().upper() == "MOTION"), None)
    head = lines if motion_line is None else lines[:motion_line]
    names, parents, offsets, end_sites, channels, joint_lines = _parse_hierarchy(_Tokens(head, 1, label))
    if motion_line is None:
        raise Deep4DError(f"{label}: no MOTION section after the HIERARCHY")

    # --- MOTION header
    i = _next_nonblank(lines, motion_line + 1)
    m = _FRAMES_RE.match(lines[i]) if i < len(lines) else None
    if m is None:
        raise Deep4DError(f"{label} line {min(i, len(lines)) + 1}: expected 'Frames: N' after MOTION")
    try:
        num_frames = int(m.group(1))
    except ValueError:
        raise Deep4DError(f"{label} line {i + 1}: frame count {m.group(1)!r} is not a whole number") from None
    if num_frames < 0:
        raise Deep4DError(f"{label} line {i + 1}: negative frame count {num_frames}")
    frames_line = i + 1
    i = _next_nonblank(lines, i + 1)
    m = _FTIME_RE.match(lines[i]) if i < len(lines) else None
    if m is None:
        raise Deep4DError(f"{label} line {min(i, len(lines)) + 1}: expected 'Frame Time: seconds' after Frames")
    try:
        frame_time = float(m.group(1))
    except ValueError:
        raise Deep4DError(f"{label} line {i + 1}: Frame Time {m.group(1)!r} is not a number") from None
    if not (np.isfinite(frame_time) and frame_time > 0.0):
        raise Deep4DError(f"{label} line {i + 1}: Frame Time must be positive, got {m.group(1)}")
    if not np.isfinite(1.0 / frame_time):
        raise Deep4DError(f"{label} line {i + 1}: Frame Time {m.group(1)} is too small (the frame rate would be "
                          "infinite)")
    first_data = i + 1

    # --- MOTION rows
    columns, c = [], 0
    for ch in channels:
        columns.append(c)
        c += len(ch)
    num_channels = c
    rows = [l.split() for l in lines[first_data:]]
    counts = np.fromiter(map(len, rows), dtype=np.int64, count=len(rows))
    row_lines = np.flatnonzero(counts > 0)            # offsets from first_data of the non-blank rows
    if len(row_lines) != num_frames:
        header = f"line {frames_line} says {num_frames} frames"
        if len(row_lines) < num_frames:
            last = f"line {first_data + row_lines[-1] + 1}" if len(row_lines) else f"line {first_data}"
            short = len(row_lines) and counts[row_lines[-1]] < num_channels
            end = (f"{last} (frame {len(row_lines) - 1}) has {counts[row_lines[-1]]} of {num_channels} values"
                   if short else f"the rows end at {last}")
            raise Deep4DError(f"{label}: the file is truncated: {header}, MOTION has {len(row_lines)} rows and "
                              f"{end}")
        raise Deep4DError(f"{label}: {header}, MOTION has {len(row_lines)} rows (frame {num_frames} is on "
                          f"line {first_data + row_lines[num_frames] + 1})")
    bad = np.flatnonzero(counts[row_lines] != num_channels)
    if len(bad):
        f = int(bad[0])
        raise Deep4DError(f"{label} frame {f} (line {first_data + row_lines[f] + 1}): "
                          f"{counts[row_lines[f]]} values, expected {num_channels}")
    try:
        data = np.array(list(chain.from_iterable(rows)), dtype=np.float64)
    except ValueError:
        data = None
    if data is None or not np.all(np.isfinite(data)):
        for f, r in enumerate(row_lines):
            for v in rows[r]:
                try:
                    ok = np.isfinite(float(v))
                except ValueError:
                    ok = False
                if not ok:
                    raise Deep4DError(f"{label} frame {f} (line {first_data + r + 1}): {v!r} is not a number")
        raise Deep4DError(f"{label}: MOTION values could not be read")      # not reached: a value failed above
    data = data.reshape(num_frames, num_channels)

    # --- Channels to motion arrays
    J = len(names)
    T = num_frames
    rot = quat.identity((T, J))
    orders, rot_cols = [], []
    root_pos = np.repeat(offsets[:1], T, axis=0)
    trans = None
    for j, chs in enumerate(channels):
        order = "".join(ch[0] for ch in chs if ch.endswith("rotation"))
        orders.append(order)
        rot_cols.append([columns[j] + k for k, ch in enumerate(chs) if ch.endswith("rotation")])
        pos_cols = {ch[0]: columns[j] + k for k, ch in enumerate(chs) if ch.endswith("position")}
        if not pos_cols:
            continue
        p = np.repeat(offsets[j][None], T, axis=0)     # missing position axes keep the OFFSET value
        for a, axis in enumerate("XYZ"):
            if axis in pos_cols:
                p[:, a] = data[:, pos_cols[axis]]
        if parents[j] < 0:
            root_pos = p
        else:
            if trans is None:
                trans = np.repeat(offsets[None], T, axis=0)
            trans[:, j] = p
    if trans is not None:
        trans[:, 0] = root_pos
    # One from_euler call per distinct rotation order, over all frames and joints that use it.
    for order in set(orders) - {""}:
        js = [j for j in range(J) if orders[j] == order]
        angles = data[:, np.array([rot_cols[j] for j in js])]        # (T, len(js), len(order))
        rot[:, js] = quat.from_euler(angles, order, degrees=True)

    skeleton = Skeleton(names, parents, offsets, end_sites)
    motion = Motion(root_pos, rot, 1.0 / frame_time, trans)
    info = BvhInfo(str(path), channels, columns, orders, frame_time, num_frames, num_channels, joint_lines)
    return skeleton, motion, info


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
    sk, mo = convert_y_up_to_z_up(skeleton, motion, s)
    return sk, mo, s


# --------------------------------------------------------------------------------------------------------
# Writing

def _to_euler(q: np.ndarray, order: str) -> np.ndarray:
    """Inverse of ``quat.from_euler`` for three distinct axes: angles (..., 3) in radians, ``order`` order."""
    i, j, k = ("XYZ".index(a) for a in order)
    sign = 1.0 if (j - i) % 3 == 1 else -1.0            # even permutation of XYZ
    m = quat.to_matrix(q)
    sb = np.clip(sign * m[..., i, k], -1.0, 1.0)
    b = np.arcsin(sb)
    a = np.arctan2(-sign * m[..., j, k], m[..., k, k])
    c = np.arctan2(-sign * m[..., i, j], m[..., i, i])
    # Gimbal lock: the first and last axes coincide; put the whole turn on the first.
    lock = np.abs(sb) > 1.0 - 1e-10
    if np.any(lock):
        a_lock = np.arctan2(sign * m[..., k, j], m[..., j, j])
        a = np.where(lock, a_lock, a)
        c = np.where(lock, 0.0, c)
    return np.stack([a, b, c], axis=-1)


def _fmt(v) -> str:
    return " ".join(f"{x:.6f}" for x in v)


def write_bvh(path, skeleton: Skeleton, motion: Motion, *, order: str = "ZXY") -> None:
    """Write a Blender-space (Z up, metres) skeleton and motion as a Y-up, metres BVH file.

    The root gets 6 channels; other joints 3 rotations, plus 3 positions where ``motion.local_translations``
    moves them away from their offset.  ``order`` is the Euler order of every joint's rotation channels.
    End Sites come from ``skeleton.end_sites``; a leaf joint without one gets a short End Site along its
    bone.  The file is written to a temporary file beside ``path`` and then renamed over it.
    """
    path = str(path)
    label = Path(path).name
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise Deep4DError(f"{label}: rotation order must be a permutation of XYZ, got {order!r}")
    J = skeleton.num_joints
    roots = [j for j, p in enumerate(skeleton.parents) if p < 0]
    if roots != [0]:
        raise Deep4DError(f"{label}: a BVH needs exactly one root joint, first in the list; the skeleton has "
                          f"{len(roots)} roots")
    if motion.local_rotations.shape[1] != J:
        raise Deep4DError(f"{label}: motion has {motion.local_rotations.shape[1]} joints, skeleton has {J}")
    if not (np.isfinite(motion.fps) and motion.fps > 0):
        raise Deep4DError(f"{label}: frame rate must be positive, got {motion.fps}")
    names = [re.sub(r"\s+", "_", n.strip()) or f"joint{j}" for j, n in enumerate(skeleton.names)]
    if len(set(names)) != J:
        raise Deep4DError(f"{label}: joint names clash once spaces become '_'")

    # Blender space -> Y up: the inverse of the change of basis in convert_y_up_to_z_up.
    c = quat.Y_UP_TO_Z_UP
    ci = quat.conjugate(c)
    offsets = quat.rotate(ci, skeleton.offsets)
    ends = {j: quat.rotate(ci, np.asarray(o, dtype=np.float64)) for j, o in skeleton.end_sites.items()}
    rots = quat.multiply(quat.multiply(ci, motion.local_rotations), c)
    root = quat.rotate(ci, motion.root_positions)
    trans = None if motion.local_translations is None else quat.rotate(ci, motion.local_translations)
    moving = set()
    if trans is not None:
        moving = {j for j in range(1, J) if np.any(np.abs(trans[:, j] - offsets[j]) > 1e-9)}

    children = [[] for _ in range(J)]
    for j, p in enumerate(skeleton.parents):
        if p >= 0:
            children[p].append(j)

    out = ["HIERARCHY"]
    dfs: list[int] = []
    rot_axes = " ".join(f"{a}rotation" for a in order)

    def emit(j: int, depth: int):
        ind = "\t" * depth
        out.append(f"{ind}{'ROOT' if j == 0 else 'JOINT'} {names[j]}")
        out.append(ind + "{")
        out.append(f"{ind}\tOFFSET {_fmt(offsets[j])}")
        if j == 0 or j in moving:
            out.append(f"{ind}\tCHANNELS 6 Xposition Yposition Zposition {rot_axes}")
        else:
            out.append(f"{ind}\tCHANNELS 3 {rot_axes}")
        dfs.append(j)
        for k in children[j]:
            emit(k, depth + 1)
        end = ends.get(j)
        if end is None and not children[j]:
            n = np.linalg.norm(offsets[j])
            end = 0.25 * offsets[j] if n > 1e-6 else np.array([0.0, 0.05, 0.0])
        if end is not None:
            out.extend([f"{ind}\tEnd Site", f"{ind}\t{{", f"{ind}\t\tOFFSET {_fmt(end)}", f"{ind}\t}}"])
        out.append(ind + "}")

    emit(0, 0)

    T = motion.num_frames
    cols = []
    for j in dfs:
        if j == 0:
            cols.append(root)
        elif j in moving:
            cols.append(trans[:, j])
        deg = np.degrees(_to_euler(rots[:, j], order))
        if T > 1:
            deg = np.unwrap(deg, period=360.0, axis=0)
        cols.append(deg)
    table = np.concatenate(cols, axis=1) if T else np.zeros((0, 0))
    out += ["MOTION", f"Frames: {T}", f"Frame Time: {1.0 / motion.fps:.10g}"]
    body = "\n".join(out) + "\n"
    rows = "\n".join(" ".join(f"{x:.6f}" for x in row) for row in table)

    with atomic_open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(body)
        if rows:
            f.write(rows + "\n")
