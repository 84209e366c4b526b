"""Blender glue: build the character object of a capture and write frames into it.

The engine reads the capture (arrays); this module turns arrays into datablocks with numpy and
``foreach_set`` (no per-vertex Python), as glTF-Blender-IO's mesh importer does.
"""
from __future__ import annotations

import os

import bpy
import numpy as np

from . import idprops, playstate
from .deep4d_addon.io import describe
from .deep4d_addon.io.capture import Capture
from .deep4d_addon.core.errors import Deep4DError

# Baked model state on the character, as plain ID properties so a saved .blend describes itself:
#   obj["deep4d_latents"][seq]        float32 array, T x latent_dim (row-major)
#   obj["deep4d_root_position"][seq]  float32 array, T x 3
#   obj["deep4d_root_rotation"][seq]  float32 array, T x 4 (w, x, y, z)
#   obj["deep4d_latent_dim"]          int
#   obj["deep4d_schema"]              int, the version of this layout (and of ``obj.deep4d``) it was saved with
# and the capture's facts (set when the character is built): deep4d_joint_names, deep4d_fps and
#   obj["deep4d_pose_input"]          {"kind": "landmarks" | "skeleton", "joints": N, "mocap": 0 | 1}
LATENTS, ROOT_POSITION, ROOT_ROTATION, LATENT_DIM = (
    "deep4d_latents", "deep4d_root_position", "deep4d_root_rotation", "deep4d_latent_dim")
SCHEMA = "deep4d_schema"
POSE_INPUT = "deep4d_pose_input"
# History of the character schema; each step says what :func:`migrate_character` changes to reach it.
#   1  the first stamped version.  Characters saved before the stamp hold the same properties: nothing to change.
SCHEMA_VERSION = 1


def store_path(path: str) -> str:
    """A path as stored in the .blend: relative to the saved .blend where possible (``//…``)."""
    path = os.path.abspath(path)
    if bpy.data.filepath:
        try:
            return bpy.path.relpath(path)
        except ValueError:  # another drive on Windows
            return path
    return path


def resolve_path(stored: str, obj=None) -> str:
    """A stored path as an absolute one: ``//`` is the folder of the .blend that holds ``obj`` (its library's
    for a linked character or a library override, whose paths were stored there), else the open .blend's."""
    if not stored:
        return ""
    lib = library_of(obj) if obj is not None else None
    return os.path.normpath(bpy.path.abspath(stored, library=lib) if lib is not None else bpy.path.abspath(stored))


# -- linked characters -----------------------------------------------------------------------------------
def library_of(obj):
    """The Library a character comes from: its own for a linked object, its reference's for a library
    override; None for local data."""
    if obj.library is not None:
        return obj.library
    override = obj.override_library
    if override is not None and override.reference is not None:
        return override.reference.library
    return None


def _library_name(lib) -> str:
    """A library as shown in messages: its absolute path."""
    return os.path.normpath(bpy.path.abspath(lib.filepath)) if lib.filepath else lib.name


def read_only_reason(obj) -> str:
    """Why the frame handler cannot play this character here ("" where it can): playing writes the mesh's
    positions and the object's transform, and library data keeps none of it (a linked or overridden mesh
    does not even take the write)."""
    how = "Object > Relations > Make Local > Selected Objects and Data"
    if obj.library is not None:
        return (f"linked from {_library_name(obj.library)}: library data is read-only, so it is not played here; "
                f"make it local ({how}), or make a library override with a local mesh, to play it")
    mesh = obj.data
    if mesh is not None and (mesh.library is not None or mesh.override_library is not None):
        lib = library_of(mesh)
        return (f"its mesh {mesh.name!r} is linked from {_library_name(lib) if lib else 'a library'}: library "
                f"data is read-only, so it is not played here; make the mesh local ({how}) to play it")
    return ""


def check_local(obj) -> None:
    """Deep4DError where ``obj`` is not local data: a bake written into it would not be saved."""
    lib = library_of(obj)
    if lib is None:
        return
    kind = "linked from" if obj.library is not None else "a library override of a character in"
    raise Deep4DError(f"{obj.name} is {kind} {_library_name(lib)}: a bake would not be saved with this file; "
                      f"load the model in {_library_name(lib)}, or make the character local (Object > Relations "
                      "> Make Local > Selected Objects and Data)")


def build_mesh(name: str, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None) -> bpy.types.Mesh:
    """A triangle mesh from arrays: vertices (V, 3), faces (F, 3), uv (F, 3, 2) per corner or None."""
    V, F = len(vertices), len(faces)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(V)
    mesh.loops.add(3 * F)
    mesh.polygons.add(F)
    mesh.vertices.foreach_set("co", np.ascontiguousarray(vertices, dtype=np.float32).ravel())
    mesh.loops.foreach_set("vertex_index", np.ascontiguousarray(faces, dtype=np.int32).ravel())
    mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * F, 3, dtype=np.int32))
    mesh.polygons.foreach_set("use_smooth", np.ones(F, dtype=bool))
    if uv is not None:
        layer = mesh.uv_layers.new(name="UVMap")
        layer.data.foreach_set("uv", np.ascontiguousarray(uv, dtype=np.float32).ravel())
    mesh.update()
    if mesh.validate(verbose=False):
        bpy.data.meshes.remove(mesh)
        raise Deep4DError(f"{name}: the capture's triangles do not form a valid mesh")
    return mesh


def build_material(name: str, image: bpy.types.Image | None) -> bpy.types.Material:
    """Principled BSDF whose base colour is the per-frame texture image."""
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:   # Blender < 5.0 makes materials without nodes
        mat.use_nodes = True
    nodes = mat.node_tree.nodes
    bsdf = next((n for n in nodes if n.type == 'BSDF_PRINCIPLED'), None)
    if bsdf is None:
        bsdf = nodes.new("ShaderNodeBsdfPrincipled")
    bsdf.inputs["Roughness"].default_value = 0.8
    if image is not None:
        tex = nodes.new("ShaderNodeTexImage")
        tex.name = tex.label = "Deep4D Texture"
        tex.image = image
        tex.interpolation = 'Linear'
        tex.location = (bsdf.location.x - 400, bsdf.location.y)
        mat.node_tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    return mat


def build_character(context, capture_dir: str, *, name: str | None = None) -> bpy.types.Object:
    """Create the character object of a capture folder in the active collection and make it active.

    The capture is opened and checked first; if anything fails, every datablock made so far is removed, so
    a failed import leaves the scene as it was.
    """
    cap = Capture.open(capture_dir)
    first = cap.sequences[0]
    verts0 = np.asarray(cap.vertices(first.name)[0])
    name = name or os.path.basename(os.path.normpath(capture_dir)) or "Deep4D"
    made = []
    try:
        mesh = build_mesh(name, verts0, cap.faces, cap.uv)
        made.append((bpy.data.meshes, mesh))
        image = None
        if cap.has_textures:
            w, h = cap.texture_size
            image = bpy.data.images.new(f"{name} texture", w, h, alpha=False)
            made.append((bpy.data.images, image))
            image.colorspace_settings.name = 'sRGB'
        mat = build_material(f"{name} material", image)
        made.append((bpy.data.materials, mat))
        mesh.materials.append(mat)
        obj = bpy.data.objects.new(name, mesh)
        made.append((bpy.data.objects, obj))
        s = obj.deep4d
        s.is_character = True
        s.capture_dir = store_path(capture_dir)
        s.num_vertices = len(verts0)
        for seq in cap.sequences:
            item = s.sequences.add()
            item.name = seq.name
            item.frames = seq.frames
        s.sequence = first.name
        s.frame_start = context.scene.frame_start
        s.texture = image
        s.playback = 'CAPTURE'
        # A self-describing .blend for other tools: the capture's facts as plain ID properties too.
        idprops.store(obj, "deep4d_joint_names", ",".join(cap.joint_names))
        idprops.store(obj, "deep4d_fps", cap.fps)
        pose = describe.capture_pose_input(cap)
        idprops.store(obj, POSE_INPUT, {"kind": pose["kind"], "joints": pose["joints"],
                                        "mocap": int(pose["mocap"])})
        idprops.store(obj, SCHEMA, SCHEMA_VERSION)
        context.collection.objects.link(obj)
    except BaseException:
        for coll, block in reversed(made):
            coll.remove(block)
        raise
    for o in context.view_layer.objects.selected:
        o.select_set(False)
    obj.select_set(True)
    context.view_layer.objects.active = obj
    # Frame handlers write mesh and image data while the render thread reads them.
    context.scene.render.use_lock_interface = True
    playstate.mark_all_stale()             # a new character: the handler's list of them is made again
    playstate.refresh_object(context.scene, obj)
    return obj


def mesh_topology_digest(mesh) -> str | None:
    """The topology digest (:func:`checksums.topology_digest`) of a mesh's triangles, None where it has a
    face that is not a triangle."""
    from .deep4d_addon.model import checksums
    F = len(mesh.polygons)
    sizes = np.empty(F, dtype=np.int32)
    mesh.polygons.foreach_get("loop_total", sizes)
    if F and (sizes != 3).any():
        return None
    loops = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", loops)
    starts = np.empty(F, dtype=np.int32)
    mesh.polygons.foreach_get("loop_start", starts)
    faces = loops[starts[:, None] + np.arange(3)] if F else np.zeros((0, 3), np.int32)
    return checksums.topology_digest(faces)


def check_model_fits(obj, model, model_dir: str) -> None:
    """Deep4DError naming the first difference between what a model was trained on (model.json's
    ``capture``) and this character: the capture's skeleton, landmarks and triangles
    (``ModelFolder.check_capture``) when the capture folder is here; the mesh's vertex count and triangles;
    each sequence's frame count against the character's sequence table; and, when the capture is here, the
    checksum of its files (another capture of the same body, or this one changed since the training)."""
    from .deep4d_addon.model import checksums
    recorded = model.manifest["capture"]
    s = obj.deep4d
    cap_path = resolve_path(s.capture_dir, obj)
    cap = None
    if os.path.isfile(os.path.join(cap_path, "capture.json")):
        cap = Capture.open(cap_path)
        model.check_capture(cap)
    V = len(obj.data.vertices)
    if model.num_vertices != V:
        raise Deep4DError(f"{model_dir}: model trained on {model.num_vertices:,} vertices, {obj.name} has {V:,}")
    digest = recorded.get("topology")
    if digest is not None and mesh_topology_digest(obj.data) != digest:
        raise Deep4DError(f"{model_dir}: model trained on another face list than {obj.name}'s mesh "
                          f"({int(recorded['faces']):,} faces trained on, the mesh has {len(obj.data.polygons):,})")
    trained = {q.get("name"): q.get("frames") for q in recorded["sequences"] if isinstance(q, dict)}
    missing = [q.name for q in s.sequences if q.name not in trained]
    if missing:
        raise Deep4DError(f"{model_dir}: no latents for sequence(s) {', '.join(missing)} of {obj.name} (the model "
                          f"was trained on {', '.join(map(str, trained)) or 'none'}); train it on this capture")
    for q in s.sequences:
        if trained[q.name] != q.frames:
            raise Deep4DError(f"{model_dir}: model trained on {trained[q.name]} frames of sequence {q.name!r}, "
                              f"{obj.name}'s has {q.frames}; train it on this capture")
    if cap is not None and recorded.get("checksum") and checksums.capture_checksum(cap) != recorded["checksum"]:
        raise Deep4DError(f"{model_dir}: model trained on another capture than {cap_path} (the checksum of its "
                          "files differs: another capture of the same body, or this one changed since); train "
                          "it on this capture")


_versions_issued: dict = {}     # (version property, session_uid) -> the highest number given out this session


def next_version(obj, prop: str) -> int:
    """A value of the character's counter ``prop`` (``bake_version``, ``mocap_version``) it has never had in
    this session: after an undo brought back an earlier number, the next bake must not reuse one whose
    arrays playback still holds."""
    key = (prop, obj.session_uid)
    n = max(getattr(obj.deep4d, prop), _versions_issued.get(key, 0)) + 1
    _versions_issued[key] = n
    return n


def next_bake_version(obj) -> int:
    return next_version(obj, "bake_version")


def bake_model(obj, model_dir: str) -> str:
    """Attach a trained model folder to a character and bake the latent code of every captured frame.

    Everything is read and checked before the object is touched (the model's files and decoders, and that
    it was trained on this character: :func:`check_model_fits`), so a refusal says why and leaves the
    previous bake (and model) as they were.  Returns a one-line description of the model.
    """
    from .deep4d_addon.model import decoding, modelfile
    check_local(obj)
    check_schema(obj)
    model = modelfile.ModelFolder.open(model_dir)
    decoding.ShapeDecoder(model)        # a missing or corrupted decoder fails here, not at the next frame
    if model.has_appearance:
        decoding.AppearanceDecoder(model)
    check_model_fits(obj, model, model_dir)
    s = obj.deep4d
    baked = {}
    for name in model.sequence_names:
        mu, pos, rot = model.latents(name)
        baked[name] = (np.ascontiguousarray(mu, np.float32), np.ascontiguousarray(pos, np.float32),
                       np.ascontiguousarray(rot, np.float32))
    dim = int(next(iter(baked.values()))[0].shape[1])
    idprops.store(obj, LATENTS, {n: b[0].ravel() for n, b in baked.items()})
    idprops.store(obj, ROOT_POSITION, {n: b[1].ravel() for n, b in baked.items()})
    idprops.store(obj, ROOT_ROTATION, {n: b[2].ravel() for n, b in baked.items()})
    idprops.store(obj, LATENT_DIM, dim)
    idprops.store(obj, SCHEMA, SCHEMA_VERSION)
    s.model_dir = store_path(model_dir)
    s.model_info = describe_model(model)
    s.bake_version = next_bake_version(obj)
    return s.model_info


def schema_version(obj) -> int:
    """The character schema a character was saved with (0: before the stamp)."""
    v = obj.get(SCHEMA, 0)
    return v if isinstance(v, int) and not isinstance(v, bool) else -1


def check_schema(obj) -> None:
    """Deep4DError when the character was saved by a newer Deep4D than this one (its data may mean more)."""
    v = schema_version(obj)
    if v > SCHEMA_VERSION:
        raise Deep4DError(f"{obj.name} was saved by a newer Deep4D (character schema {v}, this one reads up to "
                          f"{SCHEMA_VERSION}); update the add-on")
    if v < 0:
        raise Deep4DError(f"{obj.name}: {SCHEMA} is {obj.get(SCHEMA)!r}, expected a whole number")


def migrate_character(obj) -> bool:
    """Bring a character saved by an older Deep4D up to :data:`SCHEMA_VERSION`; True when it changed.

    Runs from the ``load_post`` handler on every character of the opened file.  Each schema step, when one
    comes, goes here as ``if v < N: <change>; v = N``.  Today the only step stamps the version.  Characters
    of a newer schema, linked ones and library overrides (whose properties are their library's) are
    left as they are.
    """
    v = schema_version(obj)
    if v < 0 or v >= SCHEMA_VERSION or library_of(obj) is not None:
        return False
    # v == 0 -> 1: the unstamped layout is schema 1's; nothing to change but the stamp.
    idprops.store(obj, SCHEMA, SCHEMA_VERSION)
    return True


def describe_model(model) -> str:
    """The panel's model summary: the variant and its validation error; the textures; the pose input (landmarks
    or skeleton joints, and whether mocap can drive it).  Parts are separated by "; " (the panel shows one a
    line)."""
    val = (model.metrics or {}).get("val_rmse")
    text = f"Pose2Shape ({model.variant}), {model.num_vertices:,} vertices, {model.latent_dim}-d latent"
    text += f", validation RMSE {1000 * float(val):.1f} mm" if val is not None else ""
    base = (model.metrics or {}).get("base") or {}
    if val is not None and base.get("val_rmse"):
        text += f" (a classic skinned rig: {1000 * float(base['val_rmse']):.1f} mm"
        if base.get("held_out_motion_rmse"):
            text += f", {1000 * float(base['held_out_motion_rmse']):.1f} mm on motions held out"
        text += ")"
    if model.has_appearance:
        size = model.texture_size
        psnr = (model.appearance.get("metrics") or {}).get("val_psnr")
        text += f"; textures {size}x{size}" + (f", validation PSNR {float(psnr):.1f} dB" if psnr is not None else "")
    return text + "; " + describe.model_input_text(describe.model_input(model.manifest))


def pose_input(obj) -> dict | None:
    """The capture's pose input as recorded on the character, ``{"kind", "joints", "mocap"}``; None for a
    character built before it was recorded (or whose record a script damaged)."""
    pose = obj.get(POSE_INPUT)
    try:
        kind, joints = str(pose["kind"]), int(pose["joints"])
    except (KeyError, TypeError, ValueError):
        return None
    if kind not in (describe.LANDMARKS, describe.SKELETON):
        return None
    return {"kind": kind, "joints": joints, "mocap": kind == describe.SKELETON}


def pose_input_note(pose) -> str:
    """What an import operator adds to its report: for a capture whose models mocap cannot drive (``pose``: an
    import summary's ``pose_input`` or :func:`pose_input`), the sentence that says so in Blender's words; else
    ""."""
    try:
        if pose["mocap"]:
            return ""
        return describe.capture_note(str(pose["kind"]), int(pose["joints"]), describe.BLENDER_REMEDY)
    except (KeyError, TypeError, ValueError):
        return ""
