"""Eval's work per sequence: its pose inputs read once (:class:`Seq`), what a model part gives checked finite,
and the mesh figures gathered per sequence and group (:class:`Collector`: pooled overall and per body part).

numpy only.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import metrics
from ..core.errors import Deep4DError
from ..io.capture import Capture

CHUNK = 64                  # frames decoded (or predicted) at once


class Seq(NamedTuple):
    """What eval reads and computes once per sequence."""
    features: np.ndarray        # raw pose features (T, D)
    root_pos: np.ndarray        # (T, 3) float32
    root_rot: np.ndarray        # (T, 4) float32
    rotations: np.ndarray | None    # world joint rotations (T, J, 4)
    joints: np.ndarray          # world joint positions (T, J, 3)
    code: np.ndarray | None     # the model's encoded code (T, C): what its decoders take


def sequence_inputs(capture: Capture, name: str, pose) -> Seq:
    """A sequence's joints, rotations, root transforms and raw pose features (no code yet)."""
    joints = np.asarray(capture.joints(name))
    rots = capture.rotations(name)
    rots = None if rots is None else np.asarray(rots)
    pos, rot = pose.roots(joints, rots)
    feats = pose.features(joints, rots, roots=(pos, rot))
    return Seq(feats, pos.astype(np.float32), rot.astype(np.float32), rots, joints, None)


def check_output(values: np.ndarray, path, sequence: str, frames=None) -> None:
    """What a model part gives for a sequence's frames is finite; else its own numbers are not (the inputs
    were checked): a Deep4DError naming the file and the first frame."""
    ok = np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if not ok.all():
        i = int(np.argmin(ok))
        t = int(frames[i]) if frames is not None else i
        raise Deep4DError(f"{path}: gives values that are not finite (sequence {sequence!r}, frame {t}); the "
                          "model's numbers are not finite: train it again")


class Collector:
    """ErrorStats per sequence and split, plus the overall figures and those per body part."""

    def __init__(self, hausdorff: bool, parts: dict | None = None, stretch=None):
        self.hausdorff = hausdorff
        self.parts = parts or {}
        self.stretch = stretch
        self.per = {}

    def _stats(self):
        return metrics.ErrorStats(self.hausdorff, self.parts, stretch=self.stretch)

    def add(self, seq: str, split: str, pred, truth) -> None:
        key = (seq, split)
        if key not in self.per:
            self.per[key] = self._stats()
        self.per[key].add(pred, truth)

    def _overall(self) -> dict:
        overall = {}
        for (_, split), st in self.per.items():
            if split not in overall:
                overall[split] = self._stats()
            overall[split].merge(st)
        return overall

    def report(self) -> tuple[dict, dict]:
        seqs = {}
        for (seq, split), st in self.per.items():
            seqs.setdefault(seq, {})[split] = st.result()
        return seqs, {k: v.result() for k, v in self._overall().items()}

    def part_report(self, info: dict) -> dict:
        """``parts.<part>.{<split>, sequences.<name>.<split>}`` (see the module docstring); {} without parts."""
        out = {name: {**info[name], "sequences": {}} for name in self.parts}
        for split, st in self._overall().items():
            for name, fig in st.part_results().items():
                out[name][split] = fig
        for (seq, split), st in self.per.items():
            for name, fig in st.part_results().items():
                out[name]["sequences"].setdefault(seq, {})[split] = fig
        return out
