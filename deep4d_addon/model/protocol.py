"""The split protocol: which frames of a capture train a model, which validate it and which test it
(``random``, ``block`` or ``sequence``, near-duplicate frames kept in one set), and how model.json's
``protocol`` reproduces it.

numpy only.  The near-duplicate groups come from :func:`deep4d_addon.model.duplicates.duplicate_groups`.
"""
from __future__ import annotations

import math

import numpy as np

from ..core.errors import Deep4DError


SPLIT_KINDS = ("random", "block", "sequence")
VAL_FRACTION = 0.2       # the validation frames of a seed are the ones trainings before issue 12 used
TEST_FRACTION = 0.15


def parse_split(text) -> tuple[str, list]:
    """``--split`` -> (kind, held-out sequence names): ``random``, ``block``, ``sequence`` or
    ``sequence:NAME,NAME``."""
    text = "random" if text is None else str(text).strip()
    kind, colon, names = text.partition(":")
    if kind not in SPLIT_KINDS or (colon and kind != "sequence"):
        raise Deep4DError(f"--split {text!r}: choose random, block, sequence or sequence:NAME[,NAME...]")
    held = [n.strip() for n in names.split(",") if n.strip()]
    if colon and not held:
        raise Deep4DError(f"--split {text!r}: name the sequences to hold out after 'sequence:'")
    return kind, held


def _count(fraction: float, T: int, small: int) -> int:
    """Frames of a sequence of T frames for a set of ``fraction``; one below 5 frames from ``small`` up."""
    if T >= 5:
        return int(math.floor(fraction * T + 0.5)) if fraction > 0 else 0
    return 1 if fraction > 0 and T >= small else 0


def _blocks(rng, T: int, sizes, margin: int) -> list:
    """Non-overlapping [start, stop) blocks of ``sizes`` (in a seeded order and place) inside
    [margin, T - margin); the margin shrinks where the sequence is too short for it."""
    need = sum(sizes)
    margin = max(0, min(int(margin), (T - need) // 2))
    free = T - 2 * margin - need
    cuts = np.sort(rng.integers(0, free + 1, size=len(sizes)))
    gaps = np.diff(np.concatenate([[0], cuts]))
    order = rng.permutation(len(sizes))
    out, at = [None] * len(sizes), margin
    for g, j in zip(gaps, order):
        at += int(g)
        out[j] = (at, at + int(sizes[j]))
        at += int(sizes[j])
    return out


def make_split(names_frames, *, kind: str = "random", seed: int = 0, val_fraction: float = VAL_FRACTION,
               test_fraction: float = TEST_FRACTION, held_out=(), margin: int = 0,
               groups=()) -> tuple[dict, dict]:
    """(split, protocol): per sequence ``{"train", "val", "test"}`` frame lists (sorted, disjoint, covering
    the sequence), and the description that reproduces it (``make_split(..., **protocol_args(protocol))``).

    * ``random``: per sequence, a seeded permutation; its first ``val_fraction`` are validation (with the
      default 0.2 exactly the frames trainings before issue 12 validated on), the next ``test_fraction`` test.
    * ``block``: per sequence, one contiguous block for validation and another for test, seeded in place and
      order, kept ``margin`` frames (the longest velocity lag) away from both ends of the sequence, so no
      block holds the frames whose velocities lack history; the rest is training.  The honest test for unseen
      motion (neighbouring frames are near-identical, so a random split mostly tests interpolation).
    * ``sequence``: the sequences named in ``held_out`` (default: the last one) are test in full; every other
      sequence gives a validation block as ``block`` does, and no test frames.

    ``groups``: near-duplicate frames (``duplicates.duplicate_groups``; a replayed loop's frame and its twins),
    each a list of ``[sequence, frame]``.  A group is never split across sets by ``random`` and ``block``:
    ``random`` walks the permutation assigning each frame's whole group to the set being filled (validation,
    then test, then training; a group that would leave its sequence no training frame trains);
    ``block`` takes each block's frames' twins along: a block keeps its start and is cut to the shortest that
    holds, with its twins, as many frames as it held alone (``protocol.blocks`` are the cut blocks; the sets
    also hold the twins outside them); a group touching a test block is test, else one touching a validation
    block validation.  ``sequence`` is unchanged: whole sequences (``split_across`` counts the groups it
    splits).  Without groups (or with only single frames) every kind gives exactly the split it gave before
    groups existed; with them, ``protocol`` keeps ``groups`` (to reproduce the split) and
    ``duplicate_groups`` (how many, how many frames, ``moved``: frames whose set differs from the split
    without groups, by the set they went to, and ``split_across``).
    """
    if kind not in SPLIT_KINDS:
        raise Deep4DError(f"--split {kind!r}: choose random, block or sequence")
    for name, f in (("--val-fraction", val_fraction), ("--test-fraction", test_fraction)):
        if not (isinstance(f, (int, float)) and math.isfinite(f) and 0 <= f < 1):
            raise Deep4DError(f"{name} {f}: give a number from 0 to below 1")
    if val_fraction + test_fraction >= 0.9:
        raise Deep4DError(f"--val-fraction {val_fraction} + --test-fraction {test_fraction}: leave at least "
                          "10 % of the frames for training")
    names = [n for n, _ in names_frames]
    held = list(held_out)
    if kind == "sequence":
        if not held:
            held = names[-1:]
        missing = [n for n in held if n not in names]
        if missing:
            raise Deep4DError(f"--split sequence:{','.join(held)}: no sequence named {missing[0]!r} in the "
                              f"capture (has {', '.join(names)})")
        if len(set(held)) >= len(names):
            raise Deep4DError(f"--split sequence: the capture has {len(names)} sequence(s); hold out fewer than "
                              "all of them (the rest train the model)")
    elif held:
        raise Deep4DError("held-out sequences need --split sequence")
    groups = _check_groups(groups, names_frames)
    group_of = {m: g for g in groups for m in g}          # (name, frame) -> its group (tuple of members)
    rng = np.random.default_rng(seed)
    plain, blocks, perms = {}, {}, {}
    for name, T in names_frames:
        T = int(T)
        frames = np.arange(T)
        if kind == "random":
            perm = rng.permutation(T)
            n_val = _count(val_fraction, T, 2)
            n_test = min(_count(test_fraction, T, 3), max(T - n_val - 1, 0))
            val, test = perm[:n_val], perm[n_val:n_val + n_test]
            perms[name] = (perm, n_val, n_test)
        elif kind == "sequence" and name in held:
            val, test = frames[:0], frames
        else:
            n_val = _count(val_fraction, T, 2)
            n_test = 0 if kind == "sequence" else min(_count(test_fraction, T, 3), max(T - n_val - 1, 0))
            (v0, v1), (t0, t1) = _blocks(rng, T, [n_val, n_test], margin)
            val, test = frames[v0:v1], frames[t0:t1]
            blocks[name] = {"val": [v0, v1]} | ({"test": [t0, t1]} if n_test else {})
        rest = np.setdiff1d(frames, np.concatenate([val, test]))
        plain[name] = {"train": [int(i) for i in rest], "val": [int(i) for i in np.sort(val)],
                       "test": [int(i) for i in np.sort(test)]}
    split = plain
    if groups and kind == "random":
        split = _random_by_groups(names_frames, perms, group_of)
    elif groups and kind == "block":
        split = _block_by_groups(plain, blocks, group_of)
    counts = {k: int(sum(len(sp[k]) for sp in split.values())) for k in ("train", "val", "test")}
    protocol = {"kind": kind, "seed": int(seed), "val_fraction": float(val_fraction),
                "test_fraction": float(test_fraction), "margin": int(margin), "held_out": held,
                "frames": counts}
    if blocks:
        protocol["blocks"] = blocks         # [start, stop) per sequence
    if groups:
        protocol["groups"] = [[[n, int(t)] for n, t in g] for g in groups]
        protocol["duplicate_groups"] = _group_summary(groups, plain, split)
    return split, protocol


def _check_groups(groups, names_frames) -> list:
    """``groups`` as sorted tuples of (sequence, frame), singletons dropped; a member outside the capture (or
    in two groups) is refused."""
    lengths = {n: int(T) for n, T in names_frames}
    out, seen = [], set()
    for g in groups or ():
        members = []
        for m in g:
            if not (isinstance(m, (list, tuple)) and len(m) == 2):
                raise Deep4DError(f"split groups: {m!r} is not a [sequence, frame] pair")
            n, t = m
            if n not in lengths or isinstance(t, bool) or not isinstance(t, (int, np.integer)) \
                    or not 0 <= int(t) < lengths[n]:
                raise Deep4DError(f"split groups: frame {t!r} of sequence {n!r} is not in the capture")
            if (n, int(t)) in seen:
                raise Deep4DError(f"split groups: frame {int(t)} of sequence {n!r} is in two groups")
            seen.add((n, int(t)))
            members.append((n, int(t)))
        if len(members) > 1:
            out.append(tuple(sorted(members, key=lambda m: (list(lengths).index(m[0]), m[1]))))
    return out


def _random_by_groups(names_frames, perms, group_of) -> dict:
    """The random split with whole groups: per sequence (in order) its permutation is walked and each frame not
    yet placed takes its whole group (frames of other sequences too) into the set being filled."""
    where = {}                                  # (name, frame) -> "val" | "test" | "train"
    for name, T in names_frames:
        perm, n_val, n_test = perms[name]
        have = {"val": 0, "test": 0, "train": 0}
        for (n, _), key in where.items():
            if n == name:
                have[key] += 1
        free = int(T) - sum(have.values())
        for t in perm:
            t = int(t)
            if (name, t) in where:
                continue
            group = group_of.get((name, t), ((name, t),))
            own = sum(1 for n, _ in group if n == name)
            key = "val" if have["val"] < n_val else "test" if have["test"] < n_test else "train"
            if key != "train" and free - own < 1 and have["train"] == 0:
                key = "train"                   # leave the sequence a training frame
            for m in group:
                where[m] = key
                if m[0] == name:
                    have[key] += 1
                    free -= 1
    split = {}
    for name, T in names_frames:
        sets = {"train": [], "val": [], "test": []}
        for t in range(int(T)):
            sets[where[(name, t)]].append(t)
        split[name] = sets
    return split


def _block_by_groups(plain, blocks, group_of) -> dict:
    """The block split with whole groups.  Each block keeps its start and is cut to the shortest that holds, with
    its frames' twins, at least the frames it held alone (a replayed loop's block is then half as long, and the
    set as large as before); a group touching a (cut) test block goes to test, else one touching a validation
    block to validation, else training.  ``blocks`` is updated to the cut blocks."""
    where = {(n, t): "train" for n, sp in plain.items() for key in ("train", "val", "test") for t in sp[key]}
    chosen = {"test": set(), "val": set()}
    for key in ("test", "val"):
        for name, bl in blocks.items():
            if key not in bl:
                continue
            b0, b1 = bl[key]
            members, stop = set(), b0
            while stop < b1 and len(members) < b1 - b0:
                members.update(group_of.get((name, stop), ((name, stop),)))
                stop += 1
            bl[key] = [b0, stop]
            chosen[key].update(members)
    for m in chosen["val"]:
        where[m] = "val"
    for m in chosen["test"]:
        where[m] = "test"            # a validation frame's twin in a test block: test, so the group stays whole
    split = {n: {"train": [], "val": [], "test": []} for n in plain}
    for (n, t), key in sorted(where.items(), key=lambda kv: kv[0][1]):
        split[n][key].append(t)
    return split


def _group_summary(groups, plain, split) -> dict:
    """``protocol.duplicate_groups``: the groups, their frames, the frames moved from the split without
    groups (by the set they went to) and the groups still split across sets."""
    def where(sp):
        return {(n, t): key for n, s in sp.items() for key in ("train", "val", "test") for t in s[key]}
    before, after = where(plain), where(split)
    moved = {"train": 0, "val": 0, "test": 0}
    for m, key in after.items():
        if before[m] != key:
            moved[key] += 1
    return {"groups": len(groups), "frames": int(sum(len(g) for g in groups)),
            "largest": int(max(len(g) for g in groups)), "moved": moved,
            "split_across": int(sum(len({after[m] for m in g}) > 1 for g in groups))}


def protocol_args(protocol: dict) -> dict:
    """The keyword arguments of :func:`make_split` a stored protocol was made with."""
    return {"kind": protocol["kind"], "seed": int(protocol["seed"]), "val_fraction": protocol["val_fraction"],
            "test_fraction": protocol["test_fraction"], "held_out": list(protocol.get("held_out", [])),
            "margin": int(protocol.get("margin", 0)),
            "groups": [[tuple(m) for m in g] for g in protocol.get("groups", [])]}


def sequence_split(names_frames, seed: int = 0, val_fraction: float = VAL_FRACTION) -> dict:
    """Random (seeded) per-sequence split of frame indices into train (~80 %) and validation (~20 %), as
    trainings made it before issue 12 (no test frames): ``make_split`` with ``test_fraction=0``."""
    split, _ = make_split(names_frames, kind="random", seed=seed, val_fraction=val_fraction, test_fraction=0.0)
    return {n: {"train": sp["train"], "val": sp["val"]} for n, sp in split.items()}
