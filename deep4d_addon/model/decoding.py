"""Running a trained model's ONNX parts with onnxruntime (no torch, no bpy): latent -> mesh, pose -> latent.

    from deep4d_addon.model.modelfile import ModelFolder
    from deep4d_addon.model.decoding import ShapeDecoder, to_world

    model = ModelFolder.open("/data/model")
    decoder = ShapeDecoder(model)                  # one onnxruntime session, 2 threads, sequential
    mu, root_pos, root_rot = model.latents("walk")
    local = decoder.decode(mu[k])                  # (V, 3) float32 in the root frame of frame k
    world = to_world(local, root_pos[k], root_rot[k])   # or set the object's matrix from root_pos/root_rot

``decode`` reuses its input and output buffers between calls (onnxruntime I/O binding): the returned array
is that buffer, overwritten by the next call of the same batch size; pass ``out=`` (a C-contiguous float32
array) to decode straight into memory of your own (e.g. the array handed to ``foreach_set``).

Textures (a model with an appearance part)::

    from deep4d_addon.model.decoding import AppearanceDecoder
    from deep4d_addon.io.textures import to_rgb8

    tex = AppearanceDecoder(model)                 # sessions opened per level of detail, on first use
    tex.lods                                       # [16, 32, 64, 128, 256]: sizes available
    pixels = tex.decode(mu[k], lod=256)            # (256, 256, 4) float32 RGBA, rows bottom-up, RGB in [0, 1]
    image.pixels.foreach_set(pixels.ravel())       # a 256x256 bpy Image, as is (or decode(..., out=buf))
    rgb8 = to_rgb8(pixels)                         # uint8 (256, 256, 3), top row first (the capture's layout)

onnxruntime runs every node of a graph whatever outputs are fetched, so each level of detail gets its own
session on the graph cut down to that output (:mod:`deep4d_addon.model.onnx_prune`): a 64x64 decode never
computes the larger levels.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


from ..rig import quat
from ..core.errors import Deep4DError
from .onnx_prune import graph_outputs, prune_outputs

INTRA_OP_THREADS = 2


def _load_ort():
    try:
        import onnxruntime as ort
    except ImportError as e:  # pragma: no cover - the extension ships onnxruntime
        raise Deep4DError(f"onnxruntime is not available ({e}); reinstall the Deep4D extension") from None
    return ort


def open_session(path, threads: int = INTRA_OP_THREADS):
    """An onnxruntime CPU session for ``path``; a missing or corrupted file raises Deep4DError naming it."""
    path = Path(path)
    if not path.is_file():
        raise Deep4DError(f"{path}: missing (the model folder is incomplete; train it again)")
    return open_session_bytes(str(path), path, threads)


def open_session_bytes(data, path, threads: int = INTRA_OP_THREADS):
    """Like :func:`open_session` for a model held in memory (``data``: bytes, or a file name; ``path`` names it
    in errors)."""
    ort = _load_ort()
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    # Several sessions take turns on the same cores (shape, texture, the decode-ahead worker): threads that
    # spin after a run steal the CPU from the next session (shape + 256^2 texture one after the other on 2
    # cores: 4.7 ms spinning, 1.7 ms not; the shape decode alone is the same 0.12 ms either way).
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types (InvalidProtobuf, Fail, ...)
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise Deep4DError(f"{path}: corrupted or not a Deep4D ONNX model ({msg[:160]})") from None


def _model_path(model, key: str) -> tuple[Path, object]:
    from .modelfile import ModelFolder
    if hasattr(model, "file"):          # a ModelFolder (or anything that names its files the same way)
        return model.file(key), model
    model = ModelFolder.open(model)
    return model.file(key), model


class _Bound:
    """One onnxruntime session run through I/O binding on preallocated buffers, per batch size."""

    def __init__(self, session, in_name: str, out_names: list, in_dim: int, out_shapes: list, path: Path):
        self.session = session
        self.in_name = in_name
        self.out_names = out_names
        self.in_dim = in_dim
        self.out_shapes = out_shapes      # per output, the shape after the batch axis
        self.path = path
        self._cache = {}

    def _slot(self, n: int):
        slot = self._cache.get(n)
        if slot is None:
            inbuf = np.zeros((n, self.in_dim), dtype=np.float32)
            outs = [np.empty((n,) + tuple(s), dtype=np.float32) for s in self.out_shapes]
            binding = self.session.io_binding()
            binding.bind_cpu_input(self.in_name, inbuf)
            for name, buf in zip(self.out_names, outs):
                binding.bind_output(name, "cpu", 0, np.float32, list(buf.shape), buf.ctypes.data)
            slot = self._cache[n] = [inbuf, outs, binding]
            if len(self._cache) > 8:   # keep a few batch sizes, not every one ever seen
                self._cache.pop(next(iter(self._cache)))
        return slot

    def run(self, x: np.ndarray, out: np.ndarray | None = None) -> list:
        n = x.shape[0]
        inbuf, outs, binding = self._slot(n)
        inbuf[...] = x
        rebound = False
        if out is not None:
            expected = (n,) + tuple(self.out_shapes[0])
            if out.dtype != np.float32 or not out.flags.c_contiguous or out.size != int(np.prod(expected)):
                raise ValueError(f"out must be a C-contiguous float32 array of {int(np.prod(expected))} values")
            binding.bind_output(self.out_names[0], "cpu", 0, np.float32, list(expected), out.ctypes.data)
            rebound = True
        try:
            self.session.run_with_iobinding(binding)
        except Exception as e:
            raise Deep4DError(f"{self.path}: onnxruntime failed ({str(e).splitlines()[0][:160]})") from None
        finally:
            if rebound:
                binding.bind_output(self.out_names[0], "cpu", 0, np.float32, list(outs[0].shape),
                                    outs[0].ctypes.data)
        if rebound:
            return [out] + outs[1:]
        return outs

    def decode(self, latent, out: np.ndarray | None = None) -> np.ndarray:
        """A latent (L,) or a batch (N, L) -> the first output for it (without or with the batch axis)."""
        z = np.asarray(latent, dtype=np.float32)
        single = z.ndim == 1
        z2 = z.reshape(1, -1) if single else z
        if z2.ndim != 2 or z2.shape[1] != self.in_dim:
            raise Deep4DError(f"{self.path}: latent has shape {z.shape}, expected ({self.in_dim},) or "
                              f"(N, {self.in_dim})")
        res = self.run(z2, out)[0]
        if out is not None:
            return out
        return res[0] if single else res


class ShapeDecoder:
    """Latent code(s) -> root-frame vertices through ``shape_decoder.onnx`` (one session, created once)."""

    def __init__(self, model, threads: int = INTRA_OP_THREADS):
        path, self.model = _model_path(model, "decoder")
        self.path = path
        self.session = open_session(path, threads)
        # What decode takes per frame: the latent (+ the pose code of a corrective model; model.code_dim).
        self.latent_dim = int(getattr(self.model, "code_dim", self.model.latent_dim))
        self.num_vertices = self.model.num_vertices
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1 or inputs[0].shape[-1] != self.latent_dim or outputs[0].shape[-2:] != [
                self.num_vertices, 3]:
            raise Deep4DError(f"{path}: takes {inputs[0].shape} and gives {outputs[0].shape}; model.json says "
                              f"(N, {self.latent_dim}) -> (N, {self.num_vertices}, 3)")
        self._run = _Bound(self.session, inputs[0].name, [outputs[0].name], self.latent_dim,
                           [(self.num_vertices, 3)], path)

    def decode(self, latent, out: np.ndarray | None = None) -> np.ndarray:
        """(L,) -> (V, 3) or (N, L) -> (N, V, 3) float32, root frame.  See the module docstring on buffers."""
        return self._run.decode(latent, out)

    def decode_world(self, latent, root_position, root_rotation, out: np.ndarray | None = None) -> np.ndarray:
        local = self.decode(latent)
        return to_world(local, root_position, root_rotation, out)


class PoseSpace:
    """The captured frames' poses and latents an appearance part keeps for poses far from all of them
    (``appearance_space.npz``, model.json ``appearance.unseen_poses``): a corrective model's code ends with the
    pose's root-frame joint positions; their distance to the nearest training pose (RMS over joints) gives the
    shape part's pose gate ``g`` (``corrective.gate``), and the inverse-distance blend of the latents of the
    ``k`` nearest training frames is the latent the texture falls back to."""

    def __init__(self, poses, latents, k: int, gate: dict, latent_dim: int, code_dim: int, joints: int):
        self.poses = np.asarray(poses, dtype=np.float64)
        self.pp = (self.poses * self.poses).sum(axis=1)
        self.latents = np.asarray(latents, dtype=np.float32)
        self.k = max(1, min(int(k), len(self.latents)))
        self.gate = dict(gate)
        self.latent_dim, self.code_dim, self.joints = int(latent_dim), int(code_dim), int(joints)

    @classmethod
    def open(cls, model) -> "PoseSpace":
        path = model.file("appearance_space")
        try:
            with np.load(path, allow_pickle=False) as z:
                poses, latents = np.asarray(z["poses"]), np.asarray(z["latents"])
        except (OSError, KeyError, ValueError) as e:
            raise Deep4DError(f"{path}: cannot be read as the appearance part's pose space ({e})") from None
        J = model.pose_input.num_joints
        L = int(model.latent_dim)
        if poses.ndim != 2 or poses.shape[1] != 3 * J or latents.shape != (len(poses), L) or not len(poses) \
                or not (np.isfinite(poses).all() and np.isfinite(latents).all()):
            raise Deep4DError(f"{path}: poses {poses.shape} and latents {latents.shape} do not match the model "
                              f"({3 * J} pose values and {L} latent values a frame)")
        gate = (model.manifest.get("corrective") or {}).get("gate") or {}
        k = (model.appearance.get("unseen_poses") or {}).get("k", 16)
        return cls(poses, latents, k, gate, L, model.code_dim, J)

    def blend(self, codes: np.ndarray):
        """(g (N,), latents (N, L)): each code's pose gate and the blend of its nearest training latents."""
        from .shapebase import gate
        p = np.asarray(codes[:, self.code_dim - 3 * self.joints:], dtype=np.float64)
        # einsum, not a BLAS product: a (1, 3J) x (3J, M) product took 3-5 ms in BLAS on 2 loaded cores, 0.1 ms so
        cross = np.einsum("nd,md->nm", p, self.poses)
        d2 = np.maximum((p * p).sum(axis=1)[:, None] - 2.0 * cross + self.pp[None], 0.0) / self.joints
        idx = np.argpartition(d2, self.k - 1, axis=1)[:, :self.k] if self.k < d2.shape[1] else \
            np.broadcast_to(np.arange(d2.shape[1]), d2.shape)
        dk = np.sqrt(np.take_along_axis(d2, idx, axis=1))
        g = np.clip(gate(dk.min(axis=1), self.gate), 0.0, 1.0)
        g = np.where(g > 0.999, 1.0, np.where(g < 0.001, 0.0, g))       # one decode, not two, at the ends
        w = 1.0 / (dk + 1e-4)
        w /= w.sum(axis=1, keepdims=True)
        near = np.einsum("nk,nkl->nl", w, self.latents[idx]).astype(np.float32)
        return g, near


class AppearanceDecoder:
    """Latent code(s) -> texture through ``appearance_decoder.onnx``, one session per level of detail used."""

    def __init__(self, model, threads: int = INTRA_OP_THREADS):
        from .modelfile import ModelFolder
        if not hasattr(model, "file"):
            model = ModelFolder.open(model)
        self.model = model
        if not getattr(model, "has_appearance", True):
            raise Deep4DError(f"{model.path}: the model has no appearance part (train it with --parts appearance)")
        self.path = Path(model.file("appearance_decoder"))
        self.threads = int(threads)
        self.latent_dim = int(model.latent_dim)
        if not self.path.is_file():
            raise Deep4DError(f"{self.path}: missing (the model folder is incomplete; train it again)")
        try:
            self._bytes = self.path.read_bytes()
        except OSError as e:
            raise Deep4DError(f"{self.path}: cannot read ({e.strerror or e})") from None
        try:
            names = graph_outputs(self._bytes)
        except Exception:
            raise Deep4DError(f"{self.path}: corrupted or not a Deep4D ONNX model") from None
        have = sorted(int(n[4:]) for n in names if n.startswith("lod_") and n[4:].isdigit())
        want = [int(s) for s in model.lods]
        if have != want:
            raise Deep4DError(f"{self.path}: levels of detail {have} in the file, model.json says {want}")
        self.lods = want
        self._runs = {}
        self.space = PoseSpace.open(model) if "appearance_space" in getattr(model, "files", {}) else None
        self._blend_buffers = {}

    @property
    def texture_size(self) -> int:
        return self.lods[-1]

    def _check_lod(self, lod) -> int:
        if lod is None:
            return self.lods[-1]
        s = int(lod)
        if s not in self.lods:
            raise Deep4DError(f"{self.path}: no {s}x{s} level of detail (model has "
                              f"{', '.join(str(v) for v in self.lods)})")
        return s

    def session(self, lod=None):
        """The onnxruntime session computing only level ``lod`` (created on first use)."""
        s = self._check_lod(lod)
        run = self._runs.get(s)
        if run is None:
            name = f"lod_{s}"
            pruned = prune_outputs(self._bytes, [name], where=str(self.path))
            session = open_session_bytes(pruned, self.path, self.threads)
            inputs = session.get_inputs()
            if len(inputs) != 1 or inputs[0].shape[-1] != self.latent_dim:
                raise Deep4DError(f"{self.path}: takes {inputs[0].shape}; model.json says (N, {self.latent_dim})")
            run = self._runs[s] = _Bound(session, inputs[0].name, [name], self.latent_dim, [(s, s, 4)], self.path)
        return run.session

    def decode(self, latent, lod=None, out: np.ndarray | None = None) -> np.ndarray:
        """(L,) -> (s, s, 4) or (N, L) -> (N, s, s, 4) float32 RGBA, rows bottom-up, at level ``lod``
        (default: the full size).  The result is a reused buffer unless ``out`` is given (C-contiguous
        float32 with N*s*s*4 values, e.g. the array given to ``Image.pixels.foreach_set``).  A corrective
        model's code (the latent followed by the pose code) may be given: its first L values are used."""
        z = np.asarray(latent)
        s = self._check_lod(lod)
        self.session(s)
        run = self._runs[s]
        if self.space is not None and z.ndim in (1, 2) and z.shape[-1] == self.space.code_dim:
            g, near = self.space.blend(z.reshape(-1, z.shape[-1]))
            if (g >= 1.0).all():
                return run.decode(z[..., :self.latent_dim], out)
            if (g <= 0.0).all():
                return run.decode(near.reshape(z.shape[:-1] + (-1,)), out)
            first = run.decode(z[..., :self.latent_dim], out)
            rows = np.flatnonzero(g < 1.0)
            buf = self._blend_buffers.get((s, len(rows)))
            if buf is None:
                buf = self._blend_buffers[(s, len(rows))] = np.empty((len(rows), s, s, 4), dtype=np.float32)
            other = run.decode(near[rows], buf)
            view = first.reshape(-1, s, s, 4)
            gr = g[rows, None, None, None].astype(np.float32)
            view[rows] = gr * view[rows] + (1.0 - gr) * other
            return first
        if z.ndim in (1, 2) and z.shape[-1] > self.latent_dim:
            latent = z[..., :self.latent_dim]
        return run.decode(latent, out)


class ShapeEncoder:
    """Pose -> latent code through ``shape_encoder.onnx`` (the mocap path; also what eval uses)."""

    def __init__(self, model, threads: int = INTRA_OP_THREADS):
        path, self.model = _model_path(model, "encoder")
        self.path = path
        self.session = open_session(path, threads)
        self.pose_input = self.model.pose_input
        self.latent_dim = self.model.latent_dim
        inputs = self.session.get_inputs()
        outs = [o.name for o in self.session.get_outputs()]
        if len(inputs) != 1 or inputs[0].shape[-1] != self.pose_input.dim or "mu" not in outs:
            raise Deep4DError(f"{path}: takes {inputs[0].shape}; model.json says (N, {self.pose_input.dim}) "
                              "pose features -> mu")
        self.in_name = inputs[0].name
        # Corrective models also give each pose's distance from the nearest training pose (metres).
        self.has_distance = "distance" in outs
        names, shapes = ["mu", "logvar"], [(self.latent_dim,), (self.latent_dim,)]
        if self.has_distance:
            names, shapes = names + ["distance"], shapes + [()]
        self._run = _Bound(self.session, self.in_name, names, self.pose_input.dim, shapes, path)

    def encode_features(self, features: np.ndarray, chunk: int = 1024, *, distance: bool = False):
        """Raw pose features (N, D) -> mu (N, L) float32 (a new array); with ``distance``, (mu, distance (N,)
        in metres from the nearest training pose, or None where the model does not measure it)."""
        features = np.asarray(features, dtype=np.float32)
        mu = np.empty((features.shape[0], self.latent_dim), dtype=np.float32)
        dist = np.empty(features.shape[0], dtype=np.float32) if self.has_distance else None
        for s in range(0, features.shape[0], chunk):
            outs = self._run.run(features[s:s + chunk])
            mu[s:s + chunk] = outs[0]
            if dist is not None:
                dist[s:s + chunk] = outs[2]
        return (mu, dist) if distance else mu

    def encode_motion(self, joints, rotations=None, *, distance: bool = False):
        """A motion (T, J, 3) world joints [+ (T, J, 4) rotations] -> (code, root_position, root_rotation)
        [, distance].  The code is what the shape decoder takes: mu, followed by the pose code for corrective
        models; ``distance`` adds each frame's distance from the nearest training pose (None: not measured)."""
        pos, rot = self.pose_input.roots(joints, rotations)
        feats = self.pose_input.features(joints, rotations, roots=(pos, rot))
        mu, dist = self.encode_features(feats, distance=True)
        if self.pose_input.code_dim:
            mu = np.ascontiguousarray(np.concatenate([mu, self.pose_input.code(joints, rotations, roots=(pos, rot))],
                                                     axis=1), dtype=np.float32)
        out = (mu, pos.astype(np.float32), rot.astype(np.float32))
        return out + (dist,) if distance else out


def to_world(local_vertices, root_position, root_rotation, out: np.ndarray | None = None) -> np.ndarray:
    """Root-frame vertices -> world: ``R(root_rotation) @ v + root_position``.

    (V, 3) with (3,), (4,) for one frame, or (N, V, 3) with (N, 3), (N, 4).  ``out`` may be preallocated
    (float32, same shape); it must not be ``local_vertices`` itself.
    """
    v = np.asarray(local_vertices)
    R = quat.to_matrix(np.asarray(root_rotation, dtype=np.float64)).astype(np.float32)
    t = np.asarray(root_position, dtype=np.float32)
    if out is None:
        out = np.empty(v.shape, dtype=np.float32)
    if v.ndim == 2:
        np.matmul(v, R.T, out=out)
        out += t
    else:
        np.matmul(v, np.swapaxes(R, -1, -2), out=out)
        out += t[:, None, :]
    return out
