"""What a capture's or a model's pose input is, said once: as JSON for programs, in sentences for people.

A capture imported with a skeleton (``import --skeleton FILE``: a BVH file or a joints array) has skeletal
joints as its pose input.  A model trained on it takes joint positions, which motion capture of that skeleton
(or motion retargeted onto it) provides: mocap can drive it.

A capture imported without one has *landmarks* as its pose input: N vertices picked on the captured mesh
(``capture.json: landmarks``, the joints named ``landmark_<vertex>``).  Their positions exist only in the
captured frames, and no BVH file or mocap system gives them, so a model trained on such a capture plays and
re-animates the captured motion (its baked latent codes, any track of them) but cannot be driven by mocap.
The way forward is to import the meshes again with ``--skeleton FILE``.

The two records, as ``inspect`` and ``import`` (``pose_input``) and ``eval --json`` (``input``) print them::

    pose_input  {"kind": "landmarks" | "skeleton", "joints": N, "mocap": bool, "note": sentence}
    input       {"kind", "joints", "mocap", "root": mode (centroid | hips | twist | joint),
                 "velocity_lags": [k, ...] (empty: positions only), "velocity_start": "one-sided" | "repeat",
                 "root_meaning", "fps", "features": the encoder's input width, "note": sentence}

bpy-free, and numpy only in :func:`model_summary` (which opens the folder): the Blender side (the character
panel, the import operators' reports, the model summary) shows the same words.
"""
from __future__ import annotations

LANDMARKS = "landmarks"
SKELETON = "skeleton"


def _joints(n: int, kind: str) -> str:
    if kind == LANDMARKS:
        return f"{n} landmark vertex" if n == 1 else f"{n} landmark vertices"
    return f"{n} skeleton joint" if n == 1 else f"{n} skeleton joints"


CLI_REMEDY = "--skeleton FILE: a BVH file or joints array of the same frames"
BLENDER_REMEDY = ("the Skeleton field of Import Mesh Folder or Capture From Object: a BVH file or joints array of "
                  "the same frames")


def capture_note(kind: str, joints: int, remedy: str = CLI_REMEDY) -> str:
    """The sentence ``import`` and ``inspect`` (and, with ``BLENDER_REMEDY``, the import operators) show about
    a capture's pose input."""
    if kind == LANDMARKS:
        return (f"no skeleton: the pose input is {_joints(joints, kind)} of the captured mesh, so a model "
                "trained on this capture plays and re-animates the captured motion but cannot be driven by BVH "
                "or other motion capture (nothing but the capture gives those vertices); to drive it by mocap, "
                f"import the meshes again with a skeleton ({remedy})")
    return (f"the pose input is the {_joints(joints, kind)} of the capture's skeleton: motion capture of that "
            "skeleton, or motion retargeted onto it, can drive a model trained on this capture")


def pose_input(*, landmarks: bool, joints: int) -> dict:
    """The ``pose_input`` record of a capture whose pose input is ``joints`` landmarks or skeleton joints."""
    kind = LANDMARKS if landmarks else SKELETON
    return {"kind": kind, "joints": int(joints), "mocap": kind == SKELETON, "note": capture_note(kind, joints)}


def capture_pose_input(capture) -> dict:
    """The ``pose_input`` record of an opened :class:`~deep4d_addon.io.capture.Capture`."""
    return pose_input(landmarks=not capture.has_skeleton, joints=capture.num_joints)


_ROOTS = {"centroid": "the landmarks' centroid, no heading", "hips": "the root joint, heading from the thighs",
          "twist": "the root joint, heading from its rotation", "joint": "the root joint, no heading"}


_BASES = {"lbs": "linear blend skinning of the joint rotations, fitted on the training frames, plus a learnt "
                  "corrective",
          "linear": "a ridge from the landmark positions, fitted on the training frames, plus a learnt corrective"}


def model_input(manifest: dict) -> dict:
    """The ``input`` record of a model from its manifest (``model.json``: ``input`` and ``capture``).

    A model is landmark-driven when the capture it was trained on had landmarks (``capture.landmarks``; a
    folder that lacks that field: when its root is the centroid, which only landmark captures get).
    """
    spec = manifest.get("input") or {}
    trained_on = manifest.get("capture") or {}
    root = (spec.get("root") or {}).get("mode", "")
    landmarks = bool(trained_on.get("landmarks")) if "landmarks" in trained_on else root == "centroid"
    kind = LANDMARKS if landmarks else SKELETON
    joints = int(spec.get("joints", trained_on.get("joints", 0)))
    lags = [int(k) for k in spec.get("velocity_lags", [])]
    how = f"positions and velocities over {', '.join(map(str, lags))} frames" if lags else "positions only"
    if kind == LANDMARKS:
        note = (f"the model's pose input is {_joints(joints, kind)} of the captured mesh ({how}): it plays and "
                "re-animates the captured motion but cannot be driven by BVH or other motion capture; train it "
                "on a capture imported with --skeleton FILE to drive it by mocap")
    else:
        note = (f"the model's pose input is the {joints} joints of its skeleton ({how}): motion capture of that "
                "skeleton, or motion retargeted onto it, can drive it")
    base = (spec.get("code") or {}).get("kind")      # corrective models: what the decoder starts from
    return {"kind": kind, "joints": joints, "mocap": kind == SKELETON, "root": root, "base": base,
            "base_meaning": _BASES.get(base), "root_meaning": _ROOTS.get(root, root), "velocity_lags": lags,
            "velocity_start": spec.get("velocity_start", "repeat"), "fps": float(spec.get("fps", 30.0)),
            "features": joints * 3 * (1 + len(lags)), "note": note}


def model_input_text(info: dict) -> str:
    """One short phrase for a model summary line: "input 32 landmark vertices + velocities (mocap cannot
    drive it)"."""
    text = f"input {_joints(info['joints'], info['kind'])}" + (" + velocities" if info["velocity_lags"] else "")
    text += {"lbs": ", skinned base", "linear": ", linear base"}.get(info.get("base"), "")
    return text + (" (mocap can drive it)" if info["mocap"] else " (mocap cannot drive it)")


def model_summary(model_dir) -> dict:
    """What ``python -m deep4d_addon inspect MODEL_DIR`` prints: the model folder (opened and checked as
    playback opens it) in brief, with its ``input``."""
    from ..model.modelfile import FORMAT, ModelFolder
    model = ModelFolder.open(model_dir)
    m = model.manifest
    trained_on = m["capture"]
    out = {"path": str(model.path), "format": FORMAT, "version": int(m.get("version", 1)),
           "kind": m.get("kind", "pose2shape"), "variant": model.variant, "parts": model.parts,
           "latent_dim": model.latent_dim, "vertices": model.num_vertices,
           "faces": int(trained_on.get("faces", 0)), "trained_on": trained_on.get("path"),
           "sequences": [{"name": q.get("name"), "frames": q.get("frames")} for q in trained_on["sequences"]],
           "split": (m.get("protocol") or {}).get("kind", "random"),
           "metrics": {k: v for k, v in model.metrics.items() if k.endswith("_rmse") or k == "best_epoch"},
           "input": model_input(m)}
    if model.has_appearance:
        out["texture_size"] = model.texture_size
    return out


def panel_lines(kind: str, joints: int) -> list[str]:
    """The character panel's lines about a capture's pose input (short enough for the sidebar)."""
    if kind == LANDMARKS:
        return [f"No skeleton: pose input is {_joints(joints, kind)}",
                "of the captured mesh. Models play and re-animate",
                "captured motion; they cannot be driven by mocap.",
                "For mocap: re-import with a Skeleton (BVH)."]
    return [f"Pose input: {_joints(joints, kind)}; mocap can drive it"]
