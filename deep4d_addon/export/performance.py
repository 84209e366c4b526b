"""What an export writes: a performance of a trained model as per-frame world vertices and textures (numpy and
onnxruntime, no bpy).

A :class:`Performance` is a latent track with its root motion and frame rate, from one of three places:

* :func:`captured` - a captured sequence's baked latents (``latents.npz`` of the model folder);
* :func:`planned` - a track written by ``animate`` (``OUT.npy``, frames x code) with its ``--roots`` file
  (frames x 7: x y z, w x y z; without it the root stays at the origin);
* :func:`mocap` - a BVH clip driven through the model (what ``drive`` computes), or a track ``drive`` wrote.

:func:`world_vertices` decodes its frames with the shape decoder and places them with the root
(``R(root_rotation) @ v + root_position``): float32 (F, V, 3), the vertices Blender's frame handler shows times
the object's matrix.  :func:`texture_frames` yields each frame's texture from the appearance decoder as 8-bit RGB,
top row first (the PNG layout).  :func:`topology` is the mesh the vertices belong to: the training capture's
triangles and UVs (a model folder holds no mesh; ``model.json`` names its capture).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..core.errors import Deep4DError
from ..model.modelfile import ModelFolder
from ..playback.baked import track_arrays

DECODE_BATCH = 32           # frames decoded in one run of the shape decoder


class Performance(NamedTuple):
    name: str               # what it is called (the sequence, the track's or the BVH's file name)
    kind: str               # "captured", "planned" or "mocap"
    codes: np.ndarray       # (T, C) float32: what the shape decoder takes
    root_position: np.ndarray   # (T, 3) float32
    root_rotation: np.ndarray   # (T, 4) float32, w x y z
    fps: float

    @property
    def frames(self) -> int:
        return len(self.codes)

    def window(self, frames) -> "Performance":
        """The frames ``range(a, b)`` of it (``frames`` = (a, b) or None for all), refused when empty or
        outside its ``T`` frames."""
        if frames is None:
            return self
        a, b = frames
        T = self.frames
        if not (0 <= a < b <= T):
            raise Deep4DError(f"{self.name}: frames {a}:{b} asked for; the performance has frames 0:{T}")
        return self._replace(codes=self.codes[a:b], root_position=self.root_position[a:b],
                             root_rotation=self.root_rotation[a:b])


def parse_frames(text: str | None):
    """``A:B`` (frames from A up to, not including, B; either may be left out) -> (A or 0, B or None)."""
    if text is None:
        return None
    a, sep, b = str(text).partition(":")
    try:
        start = int(a) if a.strip() else 0
        stop = int(b) if b.strip() else None
    except ValueError:
        start = stop = -1
    if not sep or start < 0 or (stop is not None and stop <= start):
        raise Deep4DError(f"--frames {text!r}: give A:B, frames from A (0 or more) up to, not including, B > A")
    return start, stop


def _fps(model: ModelFolder) -> float:
    fps = model.manifest["capture"].get("fps")
    return float(fps) if isinstance(fps, (int, float)) and fps > 0 else 25.0


def open_model(model_dir) -> ModelFolder:
    return model_dir if isinstance(model_dir, ModelFolder) else ModelFolder.open(model_dir)


def captured(model, sequence: str) -> Performance:
    """A captured sequence as the model decodes it (its baked latents and roots)."""
    model = open_model(model)
    if sequence not in model.sequence_names:
        raise Deep4DError(f"{model.path}: no sequence named {sequence!r} (has {', '.join(model.sequence_names)})")
    codes, pos, rot = model.latents(sequence)
    return Performance(sequence, "captured", *track_arrays(sequence, codes, pos, rot, model.code_dim), _fps(model))


def _load_npy(path, what: str) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise Deep4DError(f"{path}: {what} not found")
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise Deep4DError(f"{path}: not a {what} (.npy of float32: {e})") from None


def track_file(model, track, roots=None, *, kind: str = "planned") -> Performance:
    """A latent track file (``animate``'s or ``drive``'s OUT.npy) with its root track (ROOTS.npy, frames x 7),
    checked against the model's code width."""
    model = open_model(model)
    codes = _load_npy(track, "latent track")
    pos = rot = None
    if roots is not None:
        r = _load_npy(roots, "root track")
        if r.ndim != 2 or r.shape[1] != 7 or len(r) != len(codes):
            raise Deep4DError(f"{roots}: root track of shape {r.shape}, expected ({len(codes)}, 7) for the "
                              f"track's {len(codes)} frames (x y z, w x y z)")
        pos, rot = r[:, :3], r[:, 3:]
    name = Path(track).stem
    try:
        arrays = track_arrays(name, codes, pos, rot, model.code_dim)
    except Deep4DError as e:
        raise Deep4DError(f"{track}: {e}") from None
    return Performance(name, kind, *arrays, _fps(model))


def mocap(model, bvh, *, joint_map: str = "auto", progress=None) -> Performance:
    """A BVH clip driving the model (the ``drive`` command's defaults)."""
    from ..mocap.drive import drive
    model = open_model(model)
    if not Path(bvh).is_file():
        raise Deep4DError(f"{bvh}: mocap file not found")
    d = drive(model, bvh, joint_map=joint_map, progress=progress)
    arrays = track_arrays(Path(bvh).stem, d["codes"], d["root_position"], d["root_rotation"], model.code_dim)
    return Performance(Path(bvh).stem, "mocap", *arrays, float(d.get("fps") or _fps(model)))


def world_vertices(model, perf: Performance, *, progress=None) -> np.ndarray:
    """(F, V, 3) float32 world vertices of every frame of ``perf`` (decoded in batches; ``progress("decode",
    done, total)`` after each, a cancel point)."""
    from ..model.decoding import ShapeDecoder, to_world
    model = open_model(model)
    dec = ShapeDecoder(model)
    T, V = perf.frames, model.num_vertices
    out = np.empty((T, V, 3), np.float32)
    local = np.empty((DECODE_BATCH, V, 3), np.float32)
    for a in range(0, T, DECODE_BATCH):
        b = min(T, a + DECODE_BATCH)
        dec.decode(perf.codes[a:b], out=local[:b - a])
        to_world(local[:b - a], perf.root_position[a:b], perf.root_rotation[a:b], out=out[a:b])
        if progress is not None:
            progress("decode", b, T)
    return out


def texture_size(model, asked=None) -> int | None:
    """The texture size exported: ``asked`` (one of the model's levels of detail, else refused) or the full
    size; None when the model has no appearance part."""
    model = open_model(model)
    if not model.has_appearance:
        return None
    if asked is None:
        return model.texture_size
    if int(asked) not in model.lods:
        raise Deep4DError(f"--texture-size {asked}: the model decodes textures of "
                          f"{', '.join(str(s) for s in model.lods)} pixels")
    return int(asked)


def texture_frames(model, perf: Performance, size: int):
    """Each frame's decoded texture, uint8 (size, size, 3), top row first, one frame at a time."""
    from ..io.textures import to_rgb8
    from ..model.decoding import AppearanceDecoder
    dec = AppearanceDecoder(open_model(model))
    buf = np.empty((size, size, 4), np.float32)
    for code in perf.codes:
        yield to_rgb8(dec.decode(code, lod=size, out=buf))


def capture_path(model, capture=None) -> Path:
    """The capture whose mesh the model decodes: ``capture`` or the one ``model.json`` names."""
    model = open_model(model)
    path = capture or model.manifest["capture"].get("path")
    if not path or not os.path.isfile(os.path.join(os.fspath(path), "capture.json")):
        raise Deep4DError(f"{model.path}: the training capture ({path or 'not recorded'}) is not there; its "
                          "triangles and UVs make the exported mesh (give the capture with --capture)")
    return Path(path)


def topology(model, capture=None) -> tuple[np.ndarray, np.ndarray]:
    """(faces (F, 3) int32, uv (F, 3, 2) float32) of the model's mesh, from its capture (checked to be the
    mesh the model was trained on)."""
    from ..io.capture import Capture
    model = open_model(model)
    cap = Capture.open(capture_path(model, capture), check_arrays=False)
    model.check_capture(cap)
    return np.ascontiguousarray(cap.faces, np.int32), np.ascontiguousarray(cap.uv, np.float32)
