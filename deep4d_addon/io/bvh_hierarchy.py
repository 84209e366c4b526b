"""The HIERARCHY of a BVH file: joint names, parents, offsets, End Sites and channels, parsed from its tokens
(:func:`parse_hierarchy`).

Joint names that contain spaces are joined with ``_`` and duplicate names get ``.001``, ``.002`` ..., as
Blender's importer does, so names match the bones Blender makes.  Errors name the file's line (from 1).
Limits: :data:`MAX_JOINTS` joints, an OFFSET of at most :data:`MAX_OFFSET` file units.
"""
from __future__ import annotations

import numpy as np

from ..core.errors import Deep4DError

MAX_OFFSET = 1e6             # file units a bone at most (1 km in millimetres)
MAX_JOINTS = 20_000             # joints (ROOT and JOINT) a file may declare

_CHANNELS = {
    "xposition": "Xposition", "yposition": "Yposition", "zposition": "Zposition",
    "xrotation": "Xrotation", "yrotation": "Yrotation", "zrotation": "Zrotation",
}


class Tokens:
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


def _parse_floats(tok: Tokens, count: int, what: str, line: int) -> np.ndarray:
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


class _Hierarchy:
    """The joints read so far and the stack of open blocks, one statement at a time."""

    def __init__(self, tok: Tokens):
        self.tok = tok
        self.names: list[str] = []
        self.parents: list[int] = []
        self.offsets: list[np.ndarray | None] = []
        self.channels: list[list[str]] = []
        self.joint_lines: list[int] = []
        self.end_sites: dict[int, np.ndarray] = {}
        self.taken: set[str] = set()            # the names given so far
        self.suffix: dict[str, int] = {}        # a repeated name -> the next number to try
        # Stack of open blocks: (kind, joint index or parent index for End Site, line of the keyword).
        self.stack: list[tuple[str, int, int]] = []

    def _unique(self, name: str) -> str:
        """``name``, or ``name.001``, ``.002`` ... where it is taken, as Blender's importer names bones."""
        if name in self.taken:                          # dicts: 50,000 joints, or 3,000 all named x, at once
            base, k = name, self.suffix.get(name, 1)
            while (name := f"{base}.{k:03d}") in self.taken:
                k += 1
            self.suffix[base] = k + 1
        self.taken.add(name)
        return name

    def open_joint(self, kind: str, line: int, parent: int) -> None:
        tok = self.tok
        parts = tok.rest_of_line(line)
        if not parts:
            raise tok.error(line, f"{kind} without a name")
        if len(self.names) >= MAX_JOINTS:
            raise tok.error(line, f"more than {MAX_JOINTS:,} joints; not a figure's skeleton")
        name = self._unique("_".join(parts))
        b, bn = tok.take()
        if b != "{":
            raise tok.error(bn, f"expected '{{' after {kind} {name}" + ("" if b is None else f", found {b!r}"))
        self.names.append(name)
        self.parents.append(parent)
        self.offsets.append(None)
        self.channels.append([])
        self.joint_lines.append(line)
        self.stack.append(("joint", len(self.names) - 1, line))

    def offset(self, kind: str, j: int, n: int) -> None:
        off = _parse_floats(self.tok, 3, "OFFSET", n)
        if np.abs(off).max() > MAX_OFFSET:          # else the unit guess shrinks every other bone to nothing
            who = f"JOINT {self.names[j]}" if kind == "joint" else f"the End Site of {self.names[j]}"
            shown = " ".join(f"{x:g}" for x in off)
            raise self.tok.error(n, f"OFFSET of {who} is {shown}: more than {MAX_OFFSET:g} file units; not a "
                                    "figure's bone")
        if kind == "end":
            self.end_sites.setdefault(j, off)
        else:
            self.offsets[j] = off

    def channel_list(self, kind: str, j: int, n: int) -> None:
        tok, name = self.tok, self.names[j]
        if kind == "end":
            raise tok.error(n, f"End Site of {name} cannot have CHANNELS")
        c, cn = tok.take()
        try:
            count = int(c)
        except (TypeError, ValueError):
            raise tok.error(n, f"CHANNELS of {name}: expected a channel count, found {c!r}") from None
        listed = tok.rest_of_line(n)
        if len(listed) != count:
            raise tok.error(n, f"CHANNELS of {name} says {count} but lists {len(listed)}")
        norm = []
        for ch in listed:
            if ch.lower() not in _CHANNELS:
                raise tok.error(n, f"unknown channel {ch!r} on {name}")
            norm.append(_CHANNELS[ch.lower()])
        if len(set(norm)) != len(norm):
            raise tok.error(n, f"CHANNELS of {name} repeats a channel")
        self.channels[j] = norm

    def open_end_site(self, kind: str, j: int, n: int) -> None:
        tok = self.tok
        if kind == "end":
            raise tok.error(n, f"End Site inside the End Site of {self.names[j]}")
        s, sn = tok.take()
        if s is None or s.upper() != "SITE":
            raise tok.error(n, f"expected 'End Site', found 'End {s}'")
        tok.rest_of_line(n)          # some exporters name their end sites; ignore the name
        b, bn = tok.take()
        if b != "{":
            raise tok.error(bn, f"expected '{{' after End Site of {self.names[j]}")
        self.stack.append(("end", j, n))

    def close(self, kind: str, j: int, kw_line: int) -> None:
        self.stack.pop()
        if kind == "joint" and self.offsets[j] is None:
            raise self.tok.error(kw_line, f"JOINT {self.names[j]} has no OFFSET")
        if kind == "end" and j not in self.end_sites:
            raise self.tok.error(kw_line, f"End Site of {self.names[j]} has no OFFSET")

    def statement(self) -> None:
        """Read the next statement of the innermost open block."""
        tok = self.tok
        t, n = tok.take()
        kind, j, kw_line = self.stack[-1]
        if t is None:
            what = f"JOINT {self.names[j]}" if kind == "joint" else f"End Site of {self.names[j]}"
            raise Deep4DError(f"{tok.label}: HIERARCHY ends at line {n} with {len(self.stack)} unclosed '{{' "
                              f"(the innermost opened by {what} on line {kw_line})")
        u = t.upper()
        if u == "OFFSET":
            self.offset(kind, j, n)
        elif u == "CHANNELS":
            self.channel_list(kind, j, n)
        elif u == "JOINT":
            if kind == "end":
                raise tok.error(n, f"JOINT inside the End Site of {self.names[j]}")
            self.open_joint("JOINT", n, j)
        elif u == "END":
            self.open_end_site(kind, j, n)
        elif t == "}":
            self.close(kind, j, kw_line)
        elif t == "{":
            raise tok.error(n, "unexpected '{'")
        else:
            raise tok.error(n, f"unexpected {t!r} in {'JOINT ' + self.names[j] if kind == 'joint' else 'End Site'}")


def _expect(tok: Tokens, keyword: str, missing) -> int:
    """The line of the next token, which must be ``keyword`` (any case); ``missing(line)`` is the error where
    there is none."""
    t, n = tok.take()
    if t is None:
        raise missing(n)
    if t.upper() != keyword:
        raise tok.error(n, f"expected {keyword}, found {t!r}")
    return n


def _check_nothing_after(tok: Tokens) -> None:
    t, n = tok.peek()
    if t is not None:
        if t.upper() == "ROOT":
            raise tok.error(n, "a second ROOT; files with several skeletons are not supported")
        if t == "}":
            raise tok.error(n, "'}' without matching '{'")
        raise tok.error(n, f"unexpected {t!r} after the hierarchy (is the MOTION line missing?)")


def parse_hierarchy(tok: Tokens):
    """Parse ``HIERARCHY ROOT ... }``; returns names, parents, offsets, end sites, channels, lines."""
    _expect(tok, "HIERARCHY", lambda n: Deep4DError(f"{tok.label}: the file is empty"))
    h = _Hierarchy(tok)
    h.open_joint("ROOT", _expect(tok, "ROOT", lambda n: tok.error(n, "HIERARCHY has no ROOT")), -1)
    while h.stack:
        h.statement()
    _check_nothing_after(tok)
    return h.names, h.parents, np.array(h.offsets), h.end_sites, h.channels, h.joint_lines
