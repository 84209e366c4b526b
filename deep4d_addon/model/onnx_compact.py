"""Store a trained model's ONNX files in fewer bytes, with the same inputs, outputs and decoding speed.

A post-training rewrite of the serialised graph (issue 26, Table 2):

* every float32 weight matrix (an initializer of two or more dimensions and at least
  :data:`MIN_ELEMENTS` values, inside float16's range) is stored as float16, read through a ``Cast`` to
  float32 under its old name;
* the PCA bases (float16 initializers named ``basis*``, (K, M)) are stored as int8 with one float32 scale per
  row or per column, whichever reproduces the float16 values better: ``Cast`` to float32, ``Mul`` by the
  scales, ``Cast`` back to float16 under the old name, so the nodes that read them are unchanged.

Every new node reads constants only, so onnxruntime folds it into one float32 constant when the session is
created (its constant folding, on at every optimisation level): decoding runs the same arithmetic on float32
values as before, at the same speed.  ``DequantizeLinear`` would do the int8 step in one node, but onnxruntime
1.32 keeps it out of constant folding by default (its QDQ fusions want it) and runs it on every call, which on
the demo's shape decoder made a 0.2 ms decode take 4.5 ms.

Biases and other one-dimensional float32 initializers (mean shapes in metres, texture offsets) stay float32:
float16 would round a vertex at 1 m by up to 0.5 mm.  So does the pose gate's table of training poses
(``gate*``: in float16 the demo's distances to the nearest training pose moved by up to 8 mm and its latents
by 0.019).  Inputs, outputs (names, shapes, float32) and the order of
the existing nodes do not change; a compacted model records ``deep4d.compact`` in its metadata and is returned
as it is (the rewrite is idempotent).  Needs the ``onnx`` package (the training interpreter), unlike
:mod:`.onnx_prune` which runs in Blender.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..core.errors import Deep4DError
from ..core.fileio import atomic_open

MARK = "deep4d.compact"
VERSION = "1"
MIN_ELEMENTS = 4096
QUANTIZE_PREFIXES = ("basis",)
KEEP_PREFIXES = ("gate",)     # the pose gate's table of training poses: its distances decide the gate
ONNX_FILES = ("shape_encoder.onnx", "shape_decoder.onnx", "appearance_decoder.onnx")
_F16_MAX = 65504.0


def quantize_int8(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(q int8, scale float32) of a 2-D array with ``q * scale`` close to ``a``: one scale per row (K, 1) or
    per column (1, M), whichever gives the smaller squared error."""
    a = np.asarray(a, np.float32)
    best = None
    for axis in (1, 0):
        peak = np.abs(a).max(axis=axis, keepdims=True)
        scale = np.where(peak > 0, peak / 127.0, 1.0).astype(np.float32)
        q = np.clip(np.rint(a / scale), -127, 127).astype(np.int8)
        err = float(np.square(q.astype(np.float32) * scale - a).sum())
        if best is None or err < best[0]:
            best = (err, q, scale)
    return best[1], best[2]


def _onnx():
    try:
        import onnx
    except ImportError:
        raise Deep4DError("compacting a model needs the onnx package (the training environment)") from None
    return onnx


def is_compact(model_bytes: bytes) -> bool:
    onnx = _onnx()
    return any(p.key == MARK for p in onnx.load_from_string(model_bytes).metadata_props)


def compact_bytes(model_bytes: bytes, where: str = "model", int8=QUANTIZE_PREFIXES) -> bytes:
    """The compacted model (the same bytes when it already is).  ``int8``: the name prefixes of the
    matrices stored as int8 (default: the bases; ``("",)``: every weight matrix, float16 or float32)."""
    onnx = _onnx()
    from onnx import TensorProto, helper, numpy_helper
    try:
        m = onnx.load_from_string(model_bytes)
    except Exception as e:  # protobuf's DecodeError and friends
        raise Deep4DError(f"{where}: corrupted or not an ONNX model ({e})") from None
    if any(p.key == MARK for p in m.metadata_props):
        return model_bytes
    g = m.graph
    taken = {t.name for t in g.initializer} | {n for node in g.node for n in list(node.input) + list(node.output)}

    def fresh(base: str) -> str:
        name, i = base, 1
        while name in taken:
            i += 1
            name = f"{base}{i}"
        taken.add(name)
        return name

    keep, nodes = [], []
    for t in g.initializer:
        a = numpy_helper.to_array(t)
        if (a.dtype in (np.float16, np.float32) and a.ndim == 2 and a.size >= MIN_ELEMENTS
                and t.name.startswith(tuple(int8)) and np.isfinite(a).all()):
            q, scale = quantize_int8(a)
            qn, sn, fn, dn = fresh(t.name + "_q8"), fresh(t.name + "_qs"), fresh(t.name + "_qf"), fresh(t.name + "_dq")
            keep += [numpy_helper.from_array(q, qn), numpy_helper.from_array(scale, sn)]
            nodes += [helper.make_node("Cast", [qn], [fn], name=fresh("Cast_" + qn), to=TensorProto.FLOAT),
                      helper.make_node("Mul", [fn, sn], [dn], name=fresh("Mul_" + qn)),
                      helper.make_node("Cast", [dn], [t.name], name=fresh("Cast_" + dn), to=TensorProto.FLOAT16)]
            if a.dtype == np.float32:            # read as it was: float32
                nodes[-2].output[0] = t.name
                nodes.pop()
        elif (a.dtype == np.float32 and a.ndim >= 2 and a.size >= MIN_ELEMENTS and np.isfinite(a).all()
              and not t.name.startswith(KEEP_PREFIXES)
              and float(np.abs(a).max(initial=0.0)) < _F16_MAX):
            hn = fresh(t.name + "_f16")
            keep.append(numpy_helper.from_array(a.astype(np.float16), hn))
            nodes.append(helper.make_node("Cast", [hn], [t.name], name=fresh("Cast_" + hn), to=TensorProto.FLOAT))
        else:
            keep.append(t)
    del g.initializer[:]
    g.initializer.extend(keep)
    old = list(g.node)
    del g.node[:]
    g.node.extend(nodes + old)           # the new nodes read initializers only: first keeps the order topological
    m.metadata_props.append(onnx.StringStringEntryProto(key=MARK, value=VERSION))
    onnx.checker.check_model(m)
    return m.SerializeToString()


def output_differences(before: bytes, after: bytes, feeds: dict) -> dict:
    """{output name: (largest absolute difference, RMS difference, extent max - min of ``before``'s output)}
    of two models on the same inputs (onnxruntime, CPU)."""
    import onnxruntime as ort
    outs = []
    for data in (before, after):
        s = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
        names = [o.name for o in s.get_outputs()]
        outs.append(dict(zip(names, s.run(names, feeds))))
    res = {}
    for name, ref in outs[0].items():
        ref = ref.astype(np.float64)
        d = np.abs(outs[1][name] - ref)
        res[name] = (float(d.max(initial=0.0)), float(np.sqrt(np.mean(d ** 2))) if d.size else 0.0,
                     float(ref.max() - ref.min()) if ref.size else 0.0)
    return res


def compact_file(path, check=None) -> tuple[int, int]:
    """Compact one ONNX file in place (written atomically); returns (bytes before, bytes after).

    ``check``: (feeds, tolerance) to compare the outputs before and after on ``feeds`` first, where
    ``tolerance(output name, extent)`` gives the (largest, RMS) absolute difference allowed; a larger one
    raises Deep4DError and leaves the file as it was."""
    path = Path(path)
    data = path.read_bytes()
    out = compact_bytes(data, where=str(path))
    if out is not data and check is not None:
        feeds, tolerance = check
        for name, (big, rms, extent) in output_differences(data, out, feeds).items():
            t_big, t_rms = tolerance(name, extent)
            if not (big <= t_big and rms <= t_rms):
                raise Deep4DError(f"{path}: the compacted model's {name!r} is {big:.2e} (RMS {rms:.2e}) from the "
                                  f"full-precision one's, more than {t_big:.2e} ({t_rms:.2e}); please report this")
    if out is not data:
        with atomic_open(path) as f:
            f.write(out)
    return len(data), len(out)


def compact_folder(model_dir, capture=None) -> dict:
    """Compact the ONNX files of a model folder and store its arrays (latents.npz, appearance_space.npz)
    zip-deflated; returns {file name: (bytes before, bytes after)}.  model.json records no digest of these
    files, so it is left as it is.

    With ``capture`` (the one the model was trained on, a :class:`~deep4d_addon.io.capture.Capture`), the
    baked ``<sequence>.mu`` are encoded again through the compacted encoder, as training bakes them
    (:func:`deep4d_addon.training.export.encoded_latents`): the encoder then gives the baked latents on the
    captured poses.  Without it they stay torch's, within ~1e-3 of what the compacted encoder gives."""
    model_dir = Path(model_dir)
    sizes = {}
    for name in ONNX_FILES:
        if (model_dir / name).is_file():
            sizes[name] = compact_file(model_dir / name)
    enc = sizes.get("shape_encoder.onnx")
    if capture is not None and enc is not None and enc[0] != enc[1]:        # compacted now
        _rebake_mu(model_dir, capture)
    for name in ("latents.npz", "appearance_space.npz"):
        if (model_dir / name).is_file():
            sizes[name] = compress_npz(model_dir / name)
    return sizes


def _rebake_mu(model_dir: Path, capture) -> None:
    from .decoding import ShapeEncoder
    from .modelfile import ModelFolder
    model = ModelFolder.open(model_dir)
    model.check_capture(capture)
    enc = ShapeEncoder(model)
    path = model.file("latents")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: np.asarray(z[k]) for k in z.files}
    for s in model.manifest["capture"]["sequences"]:
        name = s["name"]
        rot = capture.rotations(name)
        feats = model.pose_input.features(np.asarray(capture.joints(name)), None if rot is None else np.asarray(rot))
        arrays[f"{name}.mu"] = np.ascontiguousarray(enc.encode_features(feats), np.float32)
    with atomic_open(path) as f:
        np.savez_compressed(f, **arrays)


def compress_npz(path) -> tuple[int, int]:
    """Rewrite an .npz with its arrays deflated (np.load reads both); (bytes before, bytes after)."""
    path = Path(path)
    before = path.stat().st_size
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: np.asarray(z[k]) for k in z.files}
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    if buf.tell() >= before:
        return before, before
    with atomic_open(path) as f:
        f.write(buf.getvalue())
    return before, buf.tell()
