"""ONNX export of both parts, each checked against torch on a few inputs before the model folder is written,
then compacted (:mod:`deep4d_addon.model.onnx_compact`: float16 weights, int8 bases) and checked against the
full-precision export on the same inputs (:func:`compaction_tolerance`)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..model import modelfile as mf
from ..model.onnx_compact import compact_file
from ..core.errors import Deep4DError


def _onnxruntime():
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    return ort


def compaction_tolerance(name: str, extent: float) -> tuple[float, float]:
    """(largest, RMS) difference a compacted model's output ``name`` may have from the full-precision one's:
    textures (``lod_*``, 0-1) 8/255 and 1/255; vertices, codes and distances 2e-3 and 2e-4 of the output's
    extent (the demo: 0.5e-3 and 0.3e-4 on the captured latents)."""
    if name.startswith("lod_"):
        return 8.0 / 255, 1.0 / 255
    return 2e-3 * extent + 1e-6, 2e-4 * extent + 1e-7


def _compact(path: Path, feeds: dict) -> None:
    compact_file(path, None if _onnxruntime() is None else (feeds, compaction_tolerance))


def export_shape(torch, model, folder: Path, features: np.ndarray, codes: np.ndarray | None = None) -> None:
    """shape_encoder.onnx and shape_decoder.onnx in ``folder``, checked on ``features`` (a few frames; with
    their pose ``codes`` for a corrective model)."""
    from .networks.pose2shape import export_onnx
    enc_path, dec_path = folder / mf.ENCODER_ONNX, folder / mf.DECODER_ONNX
    export_onnx(model, enc_path, dec_path)
    verify_shape(torch, model, enc_path, dec_path, features, codes)
    x = np.ascontiguousarray(features, dtype=np.float32)
    _compact(enc_path, {"pose": x})
    with torch.no_grad():
        mu = model.encode_gated(torch.as_tensor(x)).numpy()
    z = mu if codes is None else np.concatenate([mu, np.asarray(codes, np.float32)], axis=1)
    _compact(dec_path, {"latent": np.ascontiguousarray(z, dtype=np.float32)})


def encoded_latents(enc_path: Path, features: np.ndarray, mu: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Every frame's mu through the written (compacted) encoder, to bake: so ShapeEncoder on the captured poses
    gives the baked latents, as it did before compaction (its float16 weights move mu by up to ~6e-4 from
    torch's on the demo).  Torch's ``mu`` where onnxruntime is missing."""
    ort = _onnxruntime()
    if ort is None:
        return mu
    sess = ort.InferenceSession(str(enc_path), providers=["CPUExecutionProvider"])
    out = np.empty((len(features), mu.shape[1]), dtype=np.float32)
    for s in range(0, len(features), chunk):
        out[s:s + chunk] = sess.run(["mu"], {"pose": np.ascontiguousarray(features[s:s + chunk], np.float32)})[0]
    return out


def verify_shape(torch, model, enc_path: Path, dec_path: Path, features: np.ndarray,
                 codes: np.ndarray | None = None) -> None:
    """The exported parts must give what torch gives (skipped where onnxruntime is not installed)."""
    ort = _onnxruntime()
    if ort is None:
        return
    from .networks.pose2shape import corrective_vertices
    x = np.ascontiguousarray(features, dtype=np.float32)
    with torch.no_grad():
        mu_t = model.encode_gated(torch.as_tensor(x))
        if model.corrective:
            v_t = corrective_vertices(model, mu_t, codes).astype(np.float32)
        else:
            v_t = model.decode(mu_t).numpy().reshape(len(x), -1, 3)
    enc = ort.InferenceSession(str(enc_path), providers=["CPUExecutionProvider"])
    dec = ort.InferenceSession(str(dec_path), providers=["CPUExecutionProvider"])
    mu_o, lv_o = enc.run(["mu", "logvar"], {"pose": x})
    z = mu_o if codes is None else np.concatenate([mu_o, np.asarray(codes, np.float32)], axis=1)
    v_o = dec.run(["vertices"], {"latent": z})[0]
    tol_mu = 1e-4 * (1.0 + float(np.abs(mu_t.numpy()).max()))
    tol_v = 1e-5 + 1e-4 * float(np.abs(v_t).max())
    if np.abs(mu_o - mu_t.numpy()).max() > tol_mu or np.abs(v_o - v_t).max() > tol_v:
        raise Deep4DError(f"{dec_path.parent}: the exported ONNX model disagrees with the trained network "
                          f"(max differences {np.abs(mu_o - mu_t.numpy()).max():.2e}, "
                          f"{np.abs(v_o - v_t).max():.2e}); please report this")


def export_appearance(torch, model, folder: Path, z: np.ndarray) -> None:
    """appearance_decoder.onnx in ``folder``, checked on the latents ``z`` (a few frames)."""
    from .networks.pose2appearance import export_onnx
    path = folder / mf.APPEARANCE_ONNX
    export_onnx(model, path)
    verify_appearance(torch, model, path, z)
    _compact(path, {"latent": np.ascontiguousarray(z, dtype=np.float32)})


def verify_appearance(torch, model, path: Path, z: np.ndarray) -> None:
    """Every level of the exported decoder gives what torch gives (float16 storage: within 2/255)."""
    ort = _onnxruntime()
    if ort is None:
        return
    z = np.ascontiguousarray(z, dtype=np.float32)
    with torch.no_grad():
        ref = model(torch.as_tensor(z))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    outs = sess.run([f"lod_{s}" for s in model.lods], {"latent": z})
    for s, o in zip(model.lods, outs):
        t = ref[s].clamp(0, 1).permute(0, 2, 3, 1).numpy()
        err = float(np.abs(o[..., :3] - t).max())
        if o.shape != (len(z), s, s, 4) or err > 2.0 / 255 or not np.all(o[..., 3] == 1.0):
            raise Deep4DError(f"{path}: the exported ONNX model disagrees with the trained network at {s}x{s} "
                              f"(max difference {err:.2e}); please report this")
