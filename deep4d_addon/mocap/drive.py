"""Drive a trained character with BVH mocap (issue 11, the engine's part): the mocap's motion retargeted onto
the capture's own skeleton, encoded with the Pose2Shape encoder, one code a frame.

* The capture's skeleton: joint names and parents from ``model.json``; its rest offsets from the training
  capture's joints and world rotations (``offset_j = R_parent^-1 (p_j - p_parent)``, the median over the
  training frames), so the retarget keeps the capture's own bone lengths.  A model whose capture has no
  joint rotations (landmarks, or joints alone) cannot be driven: it says so.
* The mocap: read with :func:`deep4d_addon.io.bvh.load_bvh` (Y up to Z up, units to metres, guessed from the
  figure's height unless ``scale`` is given), retargeted with :func:`deep4d_addon.rig.retarget.retarget_motion`
  (joint maps by name for the common conventions, pelvis scaled by leg length), resampled to the capture's
  frame rate, optionally kept in place (the root's ground-plane motion removed).
* The codes: :meth:`deep4d_addon.model.decoding.ShapeEncoder.encode_motion` with the distance of every frame's
  pose from the nearest training pose, so a caller can see how far the mocap is from anything captured.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..rig import quat
from ..core.errors import Deep4DError
from ..rig.skeleton import FrameKinematics, Motion, Skeleton, forward_kinematics


def capture_skeleton(model, capture=None) -> Skeleton:
    """The rest skeleton of the capture a model was trained on (module docstring)."""
    c = model.manifest["capture"]
    names, parents = list(c["joint_names"]), c.get("parents")
    if parents is None:
        raise Deep4DError(f"{model.path}: model.json does not record the skeleton's parents (a model trained "
                          "before they were kept); train it again to drive it with mocap")
    pose = model.pose_input
    if pose.code_kind == "linear" or c.get("landmarks"):
        raise Deep4DError(f"{model.path}: this model's pose input is landmark vertices of the captured mesh, not a "
                          "skeleton: mocap cannot drive it (import the capture with --skeleton FILE and train again)")
    cap = capture if capture is not None else training_capture(model)
    offsets = []
    for s in cap.sequences:
        rot = cap.rotations(s.name)
        if rot is None:
            raise Deep4DError(f"{cap.root}: sequence {s.name!r} has no joint rotations; mocap drives captures "
                              "whose skeleton has them (a BVH skeleton at import)")
        joints = np.asarray(cap.joints(s.name), dtype=np.float64)
        rot = np.asarray(rot, dtype=np.float64)
        off = np.zeros(joints.shape)
        for j, p in enumerate(parents):
            off[:, j] = joints[:, j] if p < 0 else quat.rotate(quat.conjugate(rot[:, p]), joints[:, j] - joints[:, p])
        offsets.append(off)
    offsets = np.median(np.concatenate(offsets), axis=0)
    offsets[[j for j, p in enumerate(parents) if p < 0]] = 0.0
    return Skeleton(names, [int(p) for p in parents], offsets)


def training_capture(model):
    """The capture a model was trained on, opened and checked against the model: its skeleton, triangles and
    the checksum of its files (:func:`deep4d_addon.model.checksums.check_trained_capture`)."""
    from ..io.capture import Capture
    from ..model.checksums import check_trained_capture
    path = model.manifest["capture"].get("path")
    if not path or not (Path(path) / "capture.json").is_file():
        raise Deep4DError(f"{model.path}: the training capture ({path or 'not recorded'}) is not there; its "
                          "skeleton's bone lengths are needed to retarget mocap onto the character")
    cap = Capture.open(path)
    check_trained_capture(model, cap)           # the files trained on (stamps once hashed), as Load Model
    return cap


def preset_map(skeleton: Skeleton, preset: str, source_name: str) -> dict | None:
    """Canonical joint -> the mocap's joint name: "auto" (detected by the retarget, None), a preset name of
    :data:`deep4d_addon.rig.jointmap.PRESETS` ("mixamo", or a convention of :data:`deep4d_addon.rig.retarget.
    JOINT_MAPS`) or a preset file (``*.json``); see :func:`deep4d_addon.rig.jointmap.resolve`.  A map leaving
    required joints unmapped is refused, naming them."""
    from ..rig import jointmap
    if preset == "auto":
        return None
    return jointmap.resolve(skeleton.names, preset, source_name=source_name)


def drive(model, bvh_path, *, joint_map="auto", scale="auto", in_place: bool = False,
          skip_lead_in: bool = False, progress=None, learnt_space: float | None = None) -> dict:
    """Codes of a BVH clip for a model folder (a path or a ModelFolder): see :func:`drive_motion`; also
    "scale" (metres per file unit, as given or guessed) and "skipped" (leading frames dropped).

    ``skip_lead_in`` drops the frames before the take proper: a reference pose glued before it (the cgspeed
    CMU files start with one T-pose frame) or a lead-in that snaps into the motion, found as
    :func:`deep4d_addon.rig.timing.lead_in` finds them (the synthetic capture's BVH motions use it too).  Off by default:
    the drive then has one code for every frame of the file."""
    from ..io.bvh import load_bvh
    name = Path(bvh_path).name
    if progress is not None:
        progress("retarget", 0, 1)
    src_skel, src_motion, scale = load_bvh(bvh_path, scale=scale)
    skip = 0
    if skip_lead_in:
        from ..rig.timing import lead_in
        skip = lead_in(src_motion)
        if skip:
            lt = src_motion.local_translations
            src_motion = Motion(src_motion.root_positions[skip:], src_motion.local_rotations[skip:], src_motion.fps,
                                None if lt is None else lt[skip:])
    out = drive_motion(model, src_skel, src_motion, joint_map=joint_map, in_place=in_place, name=name,
                       progress=progress, learnt_space=learnt_space)
    return dict(out, scale=float(scale), skipped=int(skip))


def drive_motion(model, src_skel: Skeleton, src_motion: Motion, *, joint_map="auto", in_place: bool = False,
                 name: str = "mocap", progress=None, learnt_space: float | None = None,
                 fps: float | None = None) -> dict:
    """Codes of any source motion (Blender space: Z up, metres; e.g. a BVH, or an armature's action sampled
    into a Skeleton and a Motion): {"codes" (T, C), "root_position", "root_rotation", "distance" (T,) m or
    None, "joints" (T, J, 3), "rotations" (T, J, 4), "fps", "frames", "joint_map" (canonical -> source joint),
    "dropped_joints" (canonical joints left out for a zero-length bone, placed as if the source lacked them),
    "stretch" (T,) each output frame's surface stretch p99.9 (:func:`surface_stretch`) or None}.

    ``learnt_space`` (0..1, None: not computed): also "nearest" (T, latent size), each frame's blend of the
    latents of the captured frames nearest its pose (:class:`LearntSpace`), and the codes pulled towards it
    by that strength (:func:`pull`; 0 leaves them as encoded).

    ``fps`` (None: the capture's rate): the rate of the result, e.g. a Blender scene's.  The motion is
    encoded at the capture's rate (the rate the model's velocity features know) on a grid that reaches the
    source's last frame (one shorter last step where the durations do not divide), then every output is
    interpolated at ``fps``: ``floor(duration * fps) + 1`` frames, the source's own frame count when ``fps``
    is the source's rate, the first and last at the source's first and last frames.  "joints" and
    "rotations" stay at the capture's rate."""
    from ..model.decoding import ShapeEncoder
    from ..model.modelfile import ModelFolder
    from ..rig.retarget import Retargeter
    from ..rig.timing import resample
    if not hasattr(model, "file"):
        model = ModelFolder.open(model)
    cap = training_capture(model)
    target = capture_skeleton(model, cap)
    if src_motion.num_frames < 2:
        raise Deep4DError(f"{name}: needs at least 2 frames of motion, has {src_motion.num_frames}")
    if isinstance(joint_map, str):
        joint_map = preset_map(src_skel, joint_map, name)
    if joint_map is None:
        from ..rig.retarget import detect_joint_map
        joint_map = detect_joint_map(src_skel, source_name=name)
    if fps is not None and not (np.isfinite(fps) and fps > 0):
        raise Deep4DError(f"{name}: output frame rate must be positive, got {fps}")
    retargeter = Retargeter(target, src_skel, joint_map, source_name=name)
    m = retargeter(src_motion)
    duration = (m.num_frames - 1) / m.fps
    src = m
    cap_fps = float(model.manifest["capture"].get("fps") or 30.0)
    m = resample(m, cap_fps)
    times = np.arange(m.num_frames) / cap_fps
    if fps is not None and times[-1] < duration - 1e-6:       # reach the source's last frame
        m = Motion(np.concatenate([m.root_positions, src.root_positions[-1:]]),
                   np.concatenate([m.local_rotations, src.local_rotations[-1:]]), cap_fps)
        times = np.append(times, duration)
    if in_place:
        root = m.root_positions.copy()
        root[:, :2] = root[:1, :2]
        m = Motion(root, m.local_rotations, cap_fps)
    joints, rotations = forward_kinematics(target, m)
    if not (np.isfinite(joints).all() and np.isfinite(rotations).all()):
        raise Deep4DError(f"{name}: the retargeted motion holds NaN or infinite values")
    if progress is not None:
        progress("encode", 0, 1)
    codes, pos, rot, dist = ShapeEncoder(model).encode_motion(joints, rotations, distance=True)
    out = {"codes": codes, "root_position": pos, "root_rotation": rot, "distance": dist, "joints": joints,
           "rotations": rotations, "fps": cap_fps, "frames": int(len(codes)), "joint_map": dict(joint_map),
           "dropped_joints": list(retargeter.dropped)}
    if learnt_space is not None:
        out["nearest"] = LearntSpace(model, cap).targets(joints, rotations)
        out["codes"] = pull(codes, out["nearest"], learnt_space)
    if fps is not None:
        out = _at_rate(out, times, float(fps), duration)
    ref = stretch_reference(model, cap)
    out["stretch"] = surface_stretch(model, cap, out["codes"], ref)
    out["capture_stretch"] = captured_stretch(model, cap, ref)
    return out


def captured_stretch(model, cap, reference) -> dict | None:
    """The training frames' own per-frame stretch p99.9 (the captured surface, against the same reference):
    {"median", "max"}, what a driven frame's ``stretch`` compares with; None without triangles."""
    from ..geometry import surface
    if reference is None:
        return None
    names = set(cap.sequence_names)
    values = [surface.frame_stretch(np.asarray(cap.vertices(n)[np.asarray(sp.get("train", []), dtype=np.int64)]),
                                    *reference) for n, sp in model.split.items() if n in names and sp.get("train")]
    if not values:
        return None
    v = np.concatenate(values)
    return {"median": float(np.median(v)), "max": float(np.max(v))}


def stretch_reference(model, cap):
    """(edges (E, 2), each edge's mean length over the model's training frames): what ``stretch`` measures
    against (as eval's ``stretch``), or None for a capture without triangles."""
    from ..geometry import surface
    if not len(cap.faces):
        return None
    edges = surface.mesh_edges(cap.faces)
    names = set(cap.sequence_names)
    sources = [(cap.vertices(n), sp.get("train", [])) for n, sp in model.split.items() if n in names]
    return edges, surface.reference_from(sources, edges)


def surface_stretch(model, cap, codes, reference=None, chunk: int = 64):
    """(T,) float32 each frame's stretch p99.9 (:data:`deep4d_addon.geometry.surface.STRETCH`) of the meshes the
    model decodes from ``codes``: about the capture's own on motion like the captured, higher where a mocap
    frame is out of the model's depth.  None without triangles."""
    from ..geometry import surface
    from ..model.decoding import ShapeDecoder
    ref = reference if reference is not None else stretch_reference(model, cap)
    if ref is None:
        return None
    decoder = ShapeDecoder(model)
    codes = np.asarray(codes, dtype=np.float32)
    out = np.empty(len(codes), dtype=np.float32)
    for s in range(0, len(codes), chunk):
        out[s:s + chunk] = surface.frame_stretch(decoder.decode(codes[s:s + chunk]), *ref)
    return out


_PER_FRAME = ("codes", "root_position", "root_rotation", "distance", "nearest")


def _at_rate(out: dict, times: np.ndarray, fps: float, duration: float) -> dict:
    """``out``'s per-frame codes, root, distance and nearest latents (at ``times``, seconds) at ``fps``
    (module docstring of :func:`drive_motion`): linear, root rotations normalised linear."""
    n = int(np.floor(duration * fps + 1e-6)) + 1
    if len(times) < 2:                                  # a source shorter than a millionth of a second
        out = {k: (np.concatenate([v, v]) if k in _PER_FRAME and v is not None else v) for k, v in out.items()}
        times = np.array([0.0, max(duration, 1e-9)])
    at = np.minimum(np.arange(n) / fps, times[-1])
    i1 = np.clip(np.searchsorted(times, at, side="right"), 1, len(times) - 1)
    i0 = i1 - 1
    w = np.clip((at - times[i0]) / np.maximum(times[i1] - times[i0], 1e-12), 0.0, 1.0)[:, None]

    def lerp(a):
        dtype = np.asarray(a).dtype
        flat = np.asarray(a, np.float64).reshape(len(a), -1)
        return ((1 - w) * flat[i0] + w * flat[i1]).reshape((n,) + np.shape(a)[1:]).astype(dtype)
    rot = np.asarray(out["root_rotation"], np.float64)
    r1 = rot[i1] * np.where((rot[i0] * rot[i1]).sum(-1, keepdims=True) < 0, -1.0, 1.0)
    res = dict(out, codes=lerp(out["codes"]), root_position=lerp(out["root_position"]),
               root_rotation=quat.normalize((1 - w) * rot[i0] + w * r1).astype(np.asarray(out["root_rotation"]).dtype),
               fps=fps, frames=n)
    for key in ("distance", "nearest"):
        if out.get(key) is not None:
            res[key] = lerp(out[key])
    return res


# -- staying in the learnt space ------------------------------------------------------------------------
NEAREST = 4             # captured frames blended for a pose's learnt-space target


class LearntSpace:
    """The latents of every captured frame with their poses, to keep a driven latent near what was captured.

    A pose's target is the blend of the latents of the ``k`` captured frames nearest it (root-frame joint
    positions, RMS over joints as everywhere in the project), weighted by inverse distance, so a captured
    pose gets its own latent back.  Only the latent is pulled: a corrective model's pose code (the joint
    rotations that skin its base) stays the mocap's, so the limbs keep following the mocap while the
    corrective (cloth, hair) keeps to what the capture showed.

    The nearest frames of a few poses (a live drive: one a frame) are found without measuring every captured
    pose: the poses are grouped around :attr:`centres` (farthest-point picks), each group with the radius of
    its farthest pose, and only the groups that can hold a pose nearer than the ``k``-th nearest found so far
    are measured (the triangle inequality: exact, the same frames as measuring them all).  Many poses at once
    (a bake) are measured against every captured pose in one product (:meth:`nearest_all`)."""

    PRUNED_ROWS = 8             # up to this many poses at once: the grouped search, one pose at a time

    def __init__(self, model, capture=None, k: int = NEAREST):
        from ..model.poseinput import to_root_frame
        cap = capture if capture is not None else training_capture(model)
        self.pose_input = model.pose_input
        poses, latents = [], []
        for name in model.sequence_names:
            joints = np.asarray(cap.joints(name), dtype=np.float64)
            rot = cap.rotations(name)
            pos, r = self.pose_input.roots(joints, None if rot is None else np.asarray(rot, np.float64))
            poses.append(to_root_frame(joints, pos, r).reshape(len(joints), -1).astype(np.float64))
            latents.append(np.asarray(model.mu(name), dtype=np.float64))
        self.poses = np.concatenate(poses)
        self.latents = np.concatenate(latents)
        self.k = max(1, min(int(k), len(self.poses)))
        self._sq = np.einsum("ij,ij->i", self.poses, self.poses)
        self._group()

    def _group(self) -> None:
        """About sqrt(N) (at most 64) groups of captured poses around farthest-point centres, stored group by
        group (``_members`` the poses' indices, ``_counts`` the poses of each group, ``_radius`` its radius)."""
        P = self.poses
        n = len(P)
        c = int(min(64, max(1, np.ceil(np.sqrt(n)))))
        picks = [0]
        d = np.sqrt(np.einsum("ij,ij->i", P - P[0], P - P[0]))
        nearest = np.zeros(n, dtype=np.intp)
        for g in range(1, c):
            far = int(np.argmax(d))
            if d[far] == 0.0:
                break
            picks.append(far)
            dg = np.sqrt(np.einsum("ij,ij->i", P - P[far], P - P[far]))
            closer = dg < d
            nearest[closer], d[closer] = g, dg[closer]
        self.centres = P[picks]
        order = np.argsort(nearest, kind="stable")
        self._members = order
        self._member_poses = P[order]
        self._counts = np.bincount(nearest, minlength=len(picks))
        self._radius = np.array([d[nearest == g].max() if self._counts[g] else 0.0 for g in range(len(picks))])
        self._diff = np.empty_like(self.centres)
        self._prev = None               # the frames found for the pose asked before (nearest)

    @property
    def latent_dim(self) -> int:
        return int(self.latents.shape[1])

    def targets(self, joints, rotations=None, *, pruned: bool = True) -> np.ndarray:
        """(T, latent size) float32: each frame's blend of its nearest captured frames' latents.  ``pruned``
        False: every captured pose measured for every frame (:meth:`nearest_all`, as before the groups)."""
        from ..model.poseinput import to_root_frame
        joints = np.asarray(joints, dtype=np.float64)
        pos, r = self.pose_input.roots(joints, None if rotations is None else np.asarray(rotations, np.float64))
        q = to_root_frame(joints, pos, r).reshape(len(joints), -1).astype(np.float64)
        J = max(q.shape[1] // 3, 1)
        out = np.empty((len(q), self.latent_dim), dtype=np.float32)
        if pruned and len(q) <= self.PRUNED_ROWS and self.k < len(self.poses):
            for i in range(len(q)):
                self._blend(q[i:i + 1], self.nearest(q[i])[None], J, out[i:i + 1])
            return out
        rows = max(1, (1 << 22) // len(self.poses))
        for s in range(0, len(q), rows):
            qs = q[s:s + rows]
            self._blend(qs, self.nearest_all(qs), J, out[s:s + rows])
        return out

    def nearest_all(self, qs: np.ndarray) -> np.ndarray:
        """(n, k) indices of the captured poses nearest each root-frame pose of ``qs`` (n, 3J), every
        captured pose measured (squared distances expanded: one matrix product)."""
        g = np.einsum("ij,ij->i", qs, qs)[:, None] + self._sq[None, :] - 2.0 * qs @ self.poses.T
        return np.argpartition(g, self.k - 1, axis=1)[:, :self.k] if self.k < len(self.poses) else \
            np.broadcast_to(np.arange(len(self.poses)), g.shape)

    def nearest(self, q: np.ndarray) -> np.ndarray:
        """(k,) indices of the captured poses nearest one root-frame pose ``q`` (3J,), measuring only the
        groups that can hold one (class docstring); the same frames as :meth:`nearest_all`.  How far to look
        comes from the frames found for the pose before (a live drive's poses follow each other): the k-th
        nearest is no farther than the farthest of those, so one pass measures all it needs."""
        k = self.k
        diff = np.subtract(self.centres, q, out=self._diff)
        lower = np.sqrt(np.einsum("ij,ij->i", diff, diff)) - self._radius     # no pose of a group is nearer
        prev = self._prev
        if prev is None:                                    # the nearest groups holding k poses say how far
            order = np.argsort(lower)
            m = int(np.searchsorted(np.cumsum(self._counts[order]), k)) + 1
            prev = self._members[np.repeat(np.isin(np.arange(len(lower)), order[:m]), self._counts)][:k]
        d = self.poses[prev] - q
        reach = np.sqrt(np.einsum("ij,ij->i", d, d).max()) * (1.0 + 1e-9) + 1e-12    # rounding: keep ties
        rows = np.repeat(lower <= reach, self._counts)
        d = self._member_poses[rows] - q
        d2 = np.einsum("ij,ij->i", d, d)
        pick = np.argpartition(d2, k - 1)[:k]
        pick = pick[np.argsort(d2[pick], kind="stable")]
        found = self._members[rows][pick]
        self._prev = found
        return found

    def _blend(self, qs: np.ndarray, idx: np.ndarray, J: int, out: np.ndarray) -> None:
        """Each pose's latent target from its nearest captured frames ``idx``, weighted by inverse distance."""
        d = qs[:, None, :] - self.poses[idx]                   # exact distances among the candidates
        dist = np.sqrt(np.einsum("ijk,ijk->ij", d, d) / J)
        w = 1.0 / (dist + 1e-4)                                # 0.1 mm: a captured pose is its own target
        w /= w.sum(axis=1, keepdims=True)
        out[...] = np.einsum("ij,ijk->ik", w, self.latents[idx])


def pull(codes, targets, strength: float) -> np.ndarray:
    """Codes with their latent (the first ``targets.shape[1]`` columns) moved ``strength`` (0..1) of the way
    to ``targets``; the rest of each code (a corrective model's pose code) unchanged.  A new float32 array."""
    s = float(strength)
    if not 0.0 <= s <= 1.0:
        raise Deep4DError(f"learnt-space strength {strength} is outside 0..1")
    codes = np.array(codes, dtype=np.float32)
    targets = np.asarray(targets, dtype=np.float32)
    if targets.shape[0] != codes.shape[0] or targets.shape[1] > codes.shape[1]:
        raise Deep4DError(f"learnt-space targets of shape {targets.shape} do not fit codes of shape {codes.shape}")
    L = targets.shape[1]
    if s > 0.0:
        codes[:, :L] += np.float32(s) * (targets - codes[:, :L])
    return codes


# -- one frame at a time (a live drive) ------------------------------------------------------------------
class LiveDrive:
    """The drive computed frame by frame, for a handler that evaluates an armature at each scene frame.

    Each scene frame's source pose (``pose``) is retargeted once and kept, so the velocity features of a
    frame see the frames before it, sampled at the capture's frame rate, as the bake's do: played forward
    from the first frame, frame for frame the same codes as :func:`drive_motion` at the same frame rate.
    Where the frames before are not known yet (a jump in the timeline) the window starts at the first known
    one, as a sequence start does (no motion invented).  ``forget`` drops them (the action was edited).

    In place: ``in_place_origin`` (the source's root and local rotations at the clip's first frame) or
    ``in_place_xy`` (where the retargeted root stands then, :attr:`origin`) keeps the root over that spot."""

    KEEP = 4096                 # retargeted frames kept (oldest dropped first)
    KEEP_BETWEEN = 256          # scene frames whose interpolated poses are kept (a window spans ~20)

    def __init__(self, model, src_skel: Skeleton, fps: float, *, joint_map="auto", in_place_origin=None,
                 in_place_xy=None, name: str = "mocap", learnt_space: bool = True):
        from ..model.decoding import ShapeEncoder
        from ..model.modelfile import ModelFolder
        from ..rig.retarget import Retargeter, detect_joint_map, resolve_map
        if not hasattr(model, "file"):
            model = ModelFolder.open(model)
        self.model, self.src_skel, self.name = model, src_skel, name
        cap = training_capture(model)
        self.target = capture_skeleton(model, cap)
        if isinstance(joint_map, str):
            joint_map = preset_map(src_skel, joint_map, name)
        self.joint_map = (detect_joint_map(src_skel, source_name=name) if joint_map is None
                          else resolve_map(src_skel, joint_map, name))
        self.retargeter = Retargeter(self.target, src_skel, self.joint_map, source_name=name)
        self._fk = FrameKinematics(self.target)        # one frame at a time, in plain floats
        self.src_fps = float(fps)
        if not self.src_fps > 0:
            raise Deep4DError(f"{name}: frame rate {fps} is not positive")
        self.fps = float(model.manifest["capture"].get("fps") or 30.0)
        self.step = self.src_fps / self.fps                 # scene frames per capture frame
        # Whole scene frames per capture frame where the rates nearly divide: a BVH's frame time is rounded
        # (0.033333 s), and Blender's importer stores 60 fps as 60 / 1.00002 (the window would otherwise
        # fall between scene frames and be interpolated at every frame, for a 2e-5 change of velocity).
        if round(self.step) >= 1 and abs(self.step - round(self.step)) < 1e-4 * self.step:
            self.step = float(round(self.step))
        self.lag = max([int(k) for k in model.pose_input.lags] or [0])
        self.encoder = ShapeEncoder(model)
        self.learnt = LearntSpace(model, cap) if learnt_space else None
        self._poses: dict = {}
        self._window_buffers = None     # (lag + 1, J, 3) and (lag + 1, J, 4): the code's window (_window)
        self._between: dict = {}        # scene frame f -> {fraction w: the pose at f + w}, interpolated once
        self._origin = None if in_place_xy is None else np.asarray(in_place_xy, dtype=np.float64).reshape(2)
        if in_place_origin is not None:
            root, local = in_place_origin
            self._origin = self._retarget(np.asarray(root, np.float64), np.asarray(local, np.float64))[0][:2]

    def _retarget(self, root: np.ndarray, local: np.ndarray):
        return self.retargeter.frame(root, local)

    @property
    def origin(self):
        """The ground-plane spot an in-place drive keeps its root on (x, y), None when it moves."""
        return None if self._origin is None else tuple(float(v) for v in self._origin)

    def forget(self) -> None:
        self._poses.clear()
        self._between.clear()

    def known(self, frame: int) -> bool:
        return int(frame) in self._poses

    def pose(self, frame: int, local_rotations, root_position) -> None:
        """The source's pose at scene frame ``frame``: local rotations (J, 4) w x y z, root (3,), Blender
        space, the armature's joints in the source skeleton's order."""
        local = np.asarray(local_rotations, dtype=np.float64)
        root = np.asarray(root_position, dtype=np.float64)
        if local.shape != (self.src_skel.num_joints, 4) or root.shape != (3,):
            raise Deep4DError(f"{self.name}: a pose of {local.shape} rotations and {root.shape} root, expected "
                              f"({self.src_skel.num_joints}, 4) and (3,)")
        if not (np.isfinite(local).all() and np.isfinite(root).all()):
            raise Deep4DError(f"{self.name}: the pose at frame {frame} holds NaN or infinite values")
        r, q = self._retarget(root, quat.normalize(local))
        if self._origin is not None:
            r = r.copy()
            r[:2] = self._origin
        joints, rotations = self._fk(r, q)
        self._poses.pop(int(frame), None)
        self._poses[int(frame)] = (r, q, np.array(joints), np.array(rotations))
        self._between.pop(int(frame), None)             # interpolated from the pose this one replaces
        self._between.pop(int(frame) - 1, None)
        while len(self._poses) > self.KEEP:
            old = next(iter(self._poses))
            self._poses.pop(old)
            self._between.pop(old, None)

    def _at(self, t: float):
        """The retargeted pose at scene time ``t`` (between known frames), None where one is not known."""
        f0 = int(np.floor(t + 1e-9))
        a = self._poses.get(f0)
        w = t - f0
        if a is None:
            return None
        if w < 1e-9:
            return a
        b = self._poses.get(f0 + 1)
        if b is None:
            return None
        cached = self._between.get(f0)
        if cached is None:
            cached = self._between[f0] = {}
            while len(self._between) > self.KEEP_BETWEEN:
                self._between.pop(next(iter(self._between)))
        key = round(w, 9)
        p = cached.get(key)
        if p is None:       # a scene rate that is not a multiple of the capture's: each time comes back in
            # the windows of later frames, so it is worked out once.  Only the window's joint positions (the
            # velocity features) and world rotations (a root heading) are read, and a scene frame is a
            # small step: positions lerped, world rotations nlerped between the two frames' forward
            # kinematics, 5x cheaper than slerping the local rotations and solving it again (the demo's mesh
            # at 24 fps: 0.06-0.11 mm RMS apart on average, 0.5 mm at worst, on three clips).
            rb = b[3] * np.where(np.sum(a[3] * b[3], axis=-1, keepdims=True) < 0.0, -1.0, 1.0)
            p = cached[key] = ((1 - w) * a[0] + w * b[0], None, (1 - w) * a[2] + w * b[2],
                               quat.normalize((1 - w) * a[3] + w * rb))
        return p

    def code(self, frame: int, strength: float = 0.0) -> dict:
        """The code of scene frame ``frame`` (its pose given first): {"code" (C,), "root_position" (3,),
        "root_rotation" (4,), "distance" metres or None, "nearest" (latent size,) or None (no learnt space, or
        ``strength`` 0), "history": capture
        frames of motion before it that the code saw}."""
        frame = int(frame)
        if frame not in self._poses:
            raise Deep4DError(f"{self.name}: no pose given for frame {frame}")
        joints, rotations = self._window(frame)
        # Only the last frame is encoded (the window is there for its velocity features).
        pose_input = self.encoder.pose_input
        pos, rot = pose_input.roots(joints, rotations)
        feats = pose_input.last_features(joints, rotations, roots=(pos, rot))
        codes, dist = self.encoder.encode_features(feats, distance=True)
        if pose_input.code_dim:
            codes = np.concatenate([codes, pose_input.code(joints[-1:], rotations[-1:],
                                                           roots=(pos[-1:], rot[-1:]))], axis=1)
        pos, rot = pos.astype(np.float32), rot.astype(np.float32)
        nearest = None
        if self.learnt is not None and strength > 0.0:        # at 0 nothing is pulled: no lookup
            nearest = self.learnt.targets(joints[-1:], rotations[-1:])
            codes = pull(codes[-1:], nearest, strength)
            nearest = nearest[0]
        return {"code": codes[-1], "root_position": pos[-1], "root_rotation": rot[-1],
                "distance": None if dist is None else float(dist[-1]), "nearest": nearest,
                "history": len(joints) - 1}

    def _window(self, frame: int):
        """The joint positions (n, J, 3) and world rotations (n, J, 4) of the frames the code of ``frame``
        sees, oldest first (n <= lag + 1: back to the first known one), in two buffers reused from frame to
        frame (views: read before the next call)."""
        p = self._at(frame)
        buf = self._window_buffers
        if buf is None or buf[0].shape[1:] != p[2].shape or buf[1].shape[1:] != p[3].shape:
            buf = self._window_buffers = (np.empty((self.lag + 1,) + p[2].shape),
                                          np.empty((self.lag + 1,) + p[3].shape))
        n = 0
        while p is not None:
            buf[0][self.lag - n], buf[1][self.lag - n] = p[2], p[3]
            n += 1
            p = self._at(frame - n * self.step) if n <= self.lag else None
        return buf[0][self.lag + 1 - n:], buf[1][self.lag + 1 - n:]
