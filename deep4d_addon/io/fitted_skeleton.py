"""``python -m deep4d_addon rig CAPTURE OUT_CAPTURE``: a mesh-only capture made a skeleton capture (issue 25).

Reads every frame of CAPTURE, places a template on its rest frame (the automatic humanoid of
:mod:`.skeleton_fit_template`, or ``--template FILE.bvh`` whose first frame is aligned to the mesh), fits the
skeleton and skinning (:func:`deep4d_addon.rig.skeleton_fit.fit_skeleton`) and writes OUT_CAPTURE, a new capture
in the same format with the fitted joints, world rotations and hierarchy, the same meshes and textures
(copied) and the fitted weights in :data:`SKINNING_FILE`.  CAPTURE is never modified.

Refused with one line, before anything is written: a capture too short to fit (:data:`MIN_FRAMES`), a
template placed off the body, a mesh that is not an upright person without a template, and a fit whose
held-out reconstruction RMSE passes the limit (``max_rmse``, default :data:`MAX_RMSE_OF_HEIGHT` of the
figure's height), which names the worst region.
"""
from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np

from .capture import Capture
from .capture_writer import CaptureWriter
from ..core.errors import Deep4DError
from ..rig.skeleton_fit import MIN_FRAMES, fit_skeleton

__all__ = ["rig_capture", "read_skinning", "SKINNING_FILE", "MAX_RMSE_OF_HEIGHT"]

SKINNING_FILE = "skinning.npz"
MAX_RMSE_OF_HEIGHT = 0.04        # held-out RMSE limit: 4 % of the figure's height (70 mm for 1.75 m)
_RESERVED = ("format", "version", "fps", "units", "joints", "parents", "texture_size", "sequences", "landmarks",
             "skeleton_fit")


def _rest_index(text, cap: Capture) -> int:
    """``N`` (a frame of all sequences in order) or ``SEQUENCE:N`` as a global frame index."""
    starts, at = {}, 0
    for s in cap.sequences:
        starts[s.name] = (at, s.frames)
        at += s.frames
    text = str(text)
    name, _, num = text.rpartition(":")
    try:
        n = int(num)
    except ValueError:
        raise Deep4DError(f"--rest-frame: {text!r} is not a frame number (N or SEQUENCE:N)") from None
    if name:
        if name not in starts:
            raise Deep4DError(f"--rest-frame: {cap.root} has no sequence {name!r} (has {', '.join(starts)})")
        first, frames = starts[name]
        if not 0 <= n < frames:
            raise Deep4DError(f"--rest-frame: sequence {name!r} has frames 0..{frames - 1}, not {n}")
        return first + n
    if not 0 <= n < at:
        raise Deep4DError(f"--rest-frame: the capture has frames 0..{at - 1}, not {n}")
    return n


def _where(cap: Capture, g: int) -> tuple[str, int]:
    for s in cap.sequences:
        if g < s.frames:
            return s.name, g
        g -= s.frames
    raise IndexError(g)


def rig_capture(capture, out, *, template=None, rest_frame=None, max_rmse=None, overwrite: bool = False,
                iterations=None, progress=None) -> dict:
    """Fit and write OUT (module docstring); returns the summary the CLI prints."""
    from ..rig import skeleton_template as st
    t_start = time.monotonic()
    report = progress or (lambda stage, done, total: None)
    cap = Capture.open(capture)
    inputs = [cap.root] + ([Path(template)] if template else [])
    if template and not Path(template).is_file():
        raise Deep4DError(f"{template}: template file not found")
    CaptureWriter.check_target(out, inputs, overwrite=overwrite)
    if cap.total_frames < MIN_FRAMES:
        raise Deep4DError(f"{cap.root}: {cap.total_frames} frames; fitting a skeleton needs at least {MIN_FRAMES} "
                          "frames in which the joints bend (import more of the performance)")
    frames, seq = [], []
    for i, s in enumerate(cap.sequences):
        frames.append(np.asarray(cap.vertices(s.name), dtype=np.float64))
        seq.append(np.full(s.frames, i))
        report("read", i + 1, len(cap.sequences))
    X = np.concatenate(frames)
    seq = np.concatenate(seq)
    if rest_frame is not None:
        r = _rest_index(rest_frame, cap)
    elif template:
        r = 0
    else:
        r = st.detect_rest_frame(X)
    name, t = _where(cap, r)
    where = f"{cap.root} sequence {name!r} frame {t}"
    if template:
        read = json_template if str(template).lower().endswith(".json") else bvh_template
        tpl = read(template, X[r], where)
    else:
        tpl = st.place_humanoid(X[r], where)
        st.check_on_body(tpl, X[r], where)
    kwargs = {} if iterations is None else {"iterations": int(iterations)}
    fit = fit_skeleton(X, tpl, r, seq, faces=cap.faces, progress=progress, **kwargs)
    height = float(np.ptp(X[r][:, 2]))
    limit = float(max_rmse) if max_rmse is not None else MAX_RMSE_OF_HEIGHT * height
    rmse = fit.report.get("held_out_rmse")
    if rmse is not None and rmse > limit:
        by = fit.report["held_out_rmse_by_joint"]
        worst = max(by, key=by.get)
        raise Deep4DError(f"{cap.root}: the fitted rig reproduces the held-out frames with RMSE "
                          f"{rmse * 1000:.1f} mm, over the limit of {limit * 1000:.1f} mm (--max-rmse); worst region "
                          f"{fit.names[worst]!r} (the vertices weighted most to it) at {by[worst] * 1000:.1f} mm: "
                          "check the template there, or give --template FILE.bvh; nothing was written")
    info = {
        "input": str(cap.root),
        "template": "humanoid" if not template else
        f"{'json' if str(template).lower().endswith('.json') else 'bvh'}:{Path(template).name}",
        "rest_frame": {"sequence": name, "frame": int(t)},
        "held_out_rmse_m": None if rmse is None else round(rmse, 6),
        "max_rmse_m": round(limit, 6),
        "held_out_frames": fit.report["held_out_frames"],
        "weights_k": int(fit.rig.k),
        "skinning": SKINNING_FILE,
        "seconds": round(time.monotonic() - t_start, 2),
    }
    extra = {k: v for k, v in cap.meta.items() if k not in _RESERVED}
    extra["skeleton_fit"] = info
    total = cap.total_frames
    done = 0
    with CaptureWriter(out, fps=cap.fps, joints=fit.names, parents=fit.parents, faces=cap.faces, uv=cap.uv,
                       texture_size=cap.texture_size, overwrite=overwrite, extra=extra, inputs=inputs) as writer:
        _write_skinning(Path(writer.extra_dir) / SKINNING_FILE, fit, name, t, Path(out) / SKINNING_FILE)
        g = 0
        for s in cap.sequences:
            w = writer.add_sequence(s.name, s.frames, with_rotations=True)
            verts = cap.vertices(s.name)
            for k in range(s.frames):
                tex = cap.texture_path(s.name, k) if cap.has_textures else None
                w.write_frame(k, vertices=verts[k], joints=fit.joints[g], rotations=fit.rotations[g],
                              texture_file=tex)
                g += 1
                done += 1
                report("write", done, total)
    info["seconds"] = round(time.monotonic() - t_start, 2)
    return {"capture": str(Path(out).absolute()), "input": str(cap.root), "joints": len(fit.names),
            "joint_names": fit.names, "frames": total, "vertices": int(X.shape[1]),
            "pose_input": {"kind": "skeleton", "joints": len(fit.names), "mocap": True,
                           "note": "a fitted skeleton: mocap can drive a model of it"},
            **{k: v for k, v in info.items() if k != "input"}}


def _write_skinning(path: Path, fit, sequence: str, frame: int, shown: Path) -> None:
    rig = fit.rig
    buf = io.BytesIO()
    np.savez(buf, weights=rig.weights.astype(np.float32), joints=rig.support.astype(np.int32),
             rest_vertices=rig.rest.astype(np.float32), rest_joints=rig.rest_joints.astype(np.float32),
             rest_rotations=rig.rest_rotations.astype(np.float32), rest_sequence=np.array(sequence),
             rest_frame=np.array(int(frame)))
    try:
        path.write_bytes(buf.getvalue())
    except OSError as e:
        raise Deep4DError(f"{shown}: cannot write ({e.strerror or e})") from None


def read_skinning(capture_dir) -> dict:
    """The fitted weights of a rigged capture: ``weights`` (V, k), ``joints`` (V, k) joint indices,
    ``rest_vertices`` (V, 3), ``rest_joints`` (J, 3), ``rest_rotations`` (J, 4), ``rest_sequence``,
    ``rest_frame``; refused, naming the file, where it is missing or inconsistent."""
    from ..core.fileio import inside_folder
    path = inside_folder(Path(capture_dir) / SKINNING_FILE, Path(capture_dir), "capture")
    if not path.is_file():
        raise Deep4DError(f"{path}: missing (not a capture written by rig)")
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise Deep4DError(f"{path}: unreadable ({e})") from None
    need = ("weights", "joints", "rest_vertices", "rest_joints", "rest_rotations")
    missing = [k for k in need if k not in out]
    if missing:
        raise Deep4DError(f"{path}: missing {', '.join(missing)}")
    w, j = out["weights"], out["joints"]
    if w.shape != j.shape or w.ndim != 2 or len(out["rest_vertices"]) != len(w):
        raise Deep4DError(f"{path}: weights {w.shape}, joints {j.shape} and rest vertices "
                          f"{out['rest_vertices'].shape} do not agree")
    if not np.isfinite(w).all() or (j.size and (j.min() < 0 or j.max() >= len(out["rest_joints"]))):
        raise Deep4DError(f"{path}: weights not finite or joint indices out of range")
    out["rest_sequence"] = str(out.get("rest_sequence", ""))
    out["rest_frame"] = int(out.get("rest_frame", 0))
    return out


def bvh_template(path, X: np.ndarray, where: str) -> Template:
    """A user template from a BVH whose first frame is aligned to the mesh (Y up in the file, as OBJ and BVH
    are), checked against ``X``.  Its units: of metres, centimetres, millimetres, inches and CMU units, the
    one whose figure is nearest the mesh's size (a template is aligned to a mesh, whatever its height)."""
    from ..rig import quat
    from ..rig.skeleton import Motion, convert_y_up_to_z_up, forward_kinematics
    from ..rig.skeleton_fit import Template
    from ..rig.skeleton_template import check_on_body
    from .bvh import CMU_UNIT, read_bvh
    skel, motion, _info = read_bvh(path)
    first = Motion(motion.root_positions[:1], motion.local_rotations[:1], motion.fps,
                   None if motion.local_translations is None else motion.local_translations[:1])
    sk, mo = convert_y_up_to_z_up(skel, first, 1.0)
    pos, rot = forward_kinematics(sk, mo)
    size = float(np.ptp(np.asarray(X, dtype=np.float64), axis=0).max())
    span = float(np.ptp(pos[0], axis=0).max())
    scales = (1.0, 0.01, 0.001, 0.0254, CMU_UNIT)
    s = min(scales, key=lambda k: abs(np.log(max(span * k, 1e-30) / max(size, 1e-30))))
    ends = {j: s * (pos[0, j] + quat.rotate(rot[0, j], np.asarray(e, dtype=np.float64)))
            for j, e in sk.end_sites.items() if np.linalg.norm(e) > 1e-9}
    t = Template(list(sk.names), list(sk.parents), s * pos[0], ends, kind="user")
    check_on_body(t, X, f"{where} ({path})")
    return t


TEMPLATE_FORMAT = "deep4d-skeleton-template"


def json_template(path, X: np.ndarray, where: str) -> Template:
    """A user template written as JSON in the capture's own space (Z up, metres), e.g. by Blender's *Fit
    Skeleton* from a posed armature: ``{"format": "deep4d-skeleton-template", "version": 1, "names": [...],
    "parents": [...] (-1 for the root, parents before children), "joints": [[x, y, z], ...], "ends": {name:
    [x, y, z]} (optional: where a leaf bone ends)}``; checked against ``X`` (on the body, of its size)."""
    from ..core import checks
    from ..core.fileio import read_json
    from ..rig.skeleton_fit import Template
    from ..rig.skeleton_template import check_on_body
    path = Path(path)
    d = read_json(path, what="skeleton template", kind="other")
    checks.check_format(d, path, format=TEMPLATE_FORMAT, version=1, what="skeleton template")
    names, parents = d.get("names"), d.get("parents")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
        raise Deep4DError(f"{path}: field 'names' must list the joints' names")
    if len(set(names)) != len(names):
        raise Deep4DError(f"{path}: field 'names' names a joint twice")
    if not isinstance(parents, list) or len(parents) != len(names) or not all(
            isinstance(q, int) and not isinstance(q, bool) and -1 <= q < j for j, q in enumerate(parents)):
        raise Deep4DError(f"{path}: field 'parents' must give each joint's parent index (-1 for the root), "
                          "parents before children")
    joints = _points(d.get("joints"), path, "field 'joints'")
    if joints.shape != (len(names), 3):
        raise Deep4DError(f"{path}: field 'joints' must be {len(names)} points [x, y, z], not shape {joints.shape}")
    ends = {}
    for name, e in (d.get("ends") or {}).items():
        if name not in names:
            raise Deep4DError(f"{path}: field 'ends' names {name!r}, which is not a joint")
        e = _points(e, path, f"field 'ends' of {name}")
        if e.shape != (3,):
            raise Deep4DError(f"{path}: field 'ends' of {name} must be a point [x, y, z]")
        ends[names.index(name)] = e
    t = Template(list(names), list(parents), joints, ends, kind="user")
    check_on_body(t, X, f"{where} ({path})")
    return t


def _points(value, path, what: str) -> np.ndarray:
    """Real, finite numbers (float64), or one line naming ``what`` in ``path``."""
    from ..core import checks
    try:
        arr = checks.check_real_array(value, f"{path}", what).astype(np.float64)
    except (TypeError, ValueError):
        raise Deep4DError(f"{path}: {what} must hold numbers") from None
    if not np.isfinite(arr).all():
        raise Deep4DError(f"{path}: {what} holds a value that is not finite")
    return arr
