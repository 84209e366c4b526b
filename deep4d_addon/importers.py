"""Importers: turn what capture pipelines deliver into a Deep4D capture folder.

* :func:`import_mesh_folder` — a folder of per-frame mesh files (OBJ or PLY) with one texture per frame (named
  by the OBJ's material, found in a texture folder, or matched by file name) and a skeleton from a BVH file
  or a joints array (.npy / .csv).  Without a skeleton the pose input becomes landmarks: fixed mesh vertices
  spread over the body.
* :func:`import_capture_folder` — another Deep4D capture folder, checked in depth and copied (or appended).
* :func:`import_source` — picks one of the two, as ``python -m deep4d_addon import`` does.

Every function validates everything before anything is written in place and leaves no partial capture
behind on failure (see :class:`capture.CaptureWriter`).  Inputs are only ever read.
"""
from __future__ import annotations

import csv
import re
import shutil
from pathlib import Path

import numpy as np

from . import capture as capfmt
from . import imageio, meshio, quat
from .errors import Deep4DError

MESH_EXTENSIONS = (".obj", ".ply")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
DEFAULT_FPS = 30.0
DEFAULT_LANDMARKS = 32


def natural_key(path: Path):
    """Sort ``frame2`` before ``frame10``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", Path(path).name)]


def list_files(folder: Path, extensions) -> list[Path]:
    return sorted((p for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in extensions),
                  key=natural_key)


def convert_points(points: np.ndarray, up_axis: str, scale: float) -> np.ndarray:
    """Source coordinates to Blender's Z-up metres."""
    pts = np.asarray(points, dtype=np.float64)
    if up_axis.upper() == "Y":
        pts = quat.y_up_to_z_up(pts)
    elif up_axis.upper() != "Z":
        raise Deep4DError(f"up axis {up_axis!r}: use 'Y' or 'Z'")
    return pts * float(scale)


def select_landmarks(vertices: np.ndarray, count: int = DEFAULT_LANDMARKS) -> np.ndarray:
    """Vertex indices spread over the surface (farthest-point sampling, deterministic).

    Starts from the vertex farthest from the centroid so the choice does not depend on vertex order.
    """
    v = np.asarray(vertices, dtype=np.float64)
    count = int(min(count, len(v)))
    if count < 1:
        raise Deep4DError("landmarks: need at least one")
    first = int(np.argmax(np.linalg.norm(v - v.mean(axis=0), axis=1)))
    chosen = [first]
    dist = np.linalg.norm(v - v[first], axis=1)
    for _ in range(count - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(v - v[nxt], axis=1))
    return np.array(chosen, dtype=np.int64)


def landmark_names(indices) -> list[str]:
    return [f"landmark_{int(i):04d}" for i in indices]


# -- skeletons --------------------------------------------------------------------------------------

class SkeletonTrack:
    """World joint positions (and rotations where known) for every frame of one sequence."""

    def __init__(self, names, parents, positions, rotations=None, fps=None, source=None):
        self.names = list(names)
        self.parents = list(parents)
        self.positions = np.asarray(positions, dtype=np.float64)
        self.rotations = None if rotations is None else np.asarray(rotations, dtype=np.float64)
        self.fps = fps
        self.source = source

    @property
    def frames(self) -> int:
        return len(self.positions)


def read_skeleton_file(path, *, up_axis: str = "Y", scale: float = 1.0) -> SkeletonTrack:
    """A skeleton from BVH (positions and rotations by forward kinematics) or a joints array.

    BVH files are read in their own units times ``scale`` (the same factor as the meshes, since both come
    from one capture), converted from Y up like the meshes.  ``.npy`` holds (T, J, 3); ``.csv`` holds one
    row per frame of x, y, z per joint, with an optional header row naming the columns ``<joint>.x`` ...
    """
    path = Path(path)
    if not path.is_file():
        raise Deep4DError(f"{path}: skeleton file not found")
    ext = path.suffix.lower()
    if ext == ".bvh":
        from . import bvh, skeleton
        skel, motion, _info = bvh.read_bvh(path)
        if up_axis.upper() == "Y":
            skel, motion = skeleton.convert_y_up_to_z_up(skel, motion, scale)
        else:
            skel, motion = _scaled(skel, motion, scale)
        pos, rot = skeleton.forward_kinematics(skel, motion)
        return SkeletonTrack(skel.names, skel.parents, pos, rot, fps=motion.fps, source=path)
    if ext == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise Deep4DError(f"{path}: unreadable ({e})") from None
        if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] < 1:
            raise Deep4DError(f"{path}: joints array has shape {arr.shape}, expected (frames, joints, 3)")
        names = [f"joint_{j:02d}" for j in range(arr.shape[1])]
        pos = convert_points(arr, up_axis, scale)
        return SkeletonTrack(names, [-1] * len(names), pos, source=path)
    if ext == ".csv":
        return _read_joints_csv(path, up_axis, scale)
    raise Deep4DError(f"{path}: unsupported skeleton file (use .bvh, .npy or .csv)")


def _scaled(skel, motion, scale):
    from .skeleton import Motion, Skeleton
    ends = {j: np.asarray(o) * scale for j, o in skel.end_sites.items()}
    trans = None if motion.local_translations is None else motion.local_translations * scale
    return (Skeleton(skel.names, skel.parents, skel.offsets * scale, ends),
            Motion(motion.root_positions * scale, motion.local_rotations, motion.fps, trans))


def _read_joints_csv(path: Path, up_axis: str, scale: float) -> SkeletonTrack:
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
    except (OSError, UnicodeDecodeError) as e:
        raise Deep4DError(f"{path}: unreadable ({e})") from None
    if not rows:
        raise Deep4DError(f"{path}: empty joints file")
    header = None
    try:
        float(rows[0][0])
    except ValueError:
        header, rows = rows[0], rows[1:]
    if not rows:
        raise Deep4DError(f"{path}: no frames after the header")
    width = len(rows[0])
    if width % 3:
        raise Deep4DError(f"{path} line {2 if header else 1}: {width} columns; expected x, y, z per joint")
    data = np.empty((len(rows), width))
    for i, r in enumerate(rows):
        line = i + (2 if header else 1)
        if len(r) != width:
            raise Deep4DError(f"{path} line {line}: {len(r)} columns, expected {width}")
        try:
            data[i] = [float(c) for c in r]
        except ValueError:
            raise Deep4DError(f"{path} line {line}: not a number") from None
    J = width // 3
    if header is not None and len(header) == width:
        names = [re.sub(r"[._ ]?[xX]$", "", header[3 * j].strip()) or f"joint_{j:02d}" for j in range(J)]
        if len(set(names)) != J:
            names = [f"joint_{j:02d}" for j in range(J)]
    else:
        names = [f"joint_{j:02d}" for j in range(J)]
    pos = convert_points(data.reshape(len(rows), J, 3), up_axis, scale)
    return SkeletonTrack(names, [-1] * J, pos, source=path)


# -- textures ---------------------------------------------------------------------------------------

def _texture_dir_plan(mesh_files, texture_dir):
    """One image of ``texture_dir`` per frame: matched by file stem, else in natural order."""
    texture_dir = Path(texture_dir)
    if not texture_dir.is_dir():
        raise Deep4DError(f"{texture_dir}: texture folder not found")
    images = list_files(texture_dir, IMAGE_EXTENSIONS)
    if not images:
        raise Deep4DError(f"{texture_dir}: no texture images (.png, .jpg)")
    by_stem = {p.stem: p for p in images}
    if all(m.stem in by_stem for m in mesh_files):
        return [by_stem[m.stem] for m in mesh_files]
    if len(images) != len(mesh_files):
        raise Deep4DError(f"{texture_dir}: {len(images)} texture images for {len(mesh_files)} mesh frames")
    return images


def _frame_texture(mesh, mesh_path: Path):
    """The texture a mesh file names (its material's map_Kd), else an image with the mesh's file name."""
    tex = getattr(mesh, "texture", None)
    if tex is not None:
        return Path(tex)
    for ext in IMAGE_EXTENSIONS:
        cand = mesh_path.with_suffix(ext)
        if cand.is_file():
            return cand
    return None


def _load_texture(path: Path, frame: int, mesh_name: str):
    """uint8 RGB pixels of a texture file; 16-bit or grey images are refused with the reason."""
    if not Path(path).is_file():
        raise Deep4DError(f"{path}: texture missing ({mesh_name}, frame {frame})")
    pixels, info = imageio.read_image(path)
    return imageio.to_rgb8(pixels, info)


# -- the mesh-folder importer -------------------------------------------------------------------------

def import_mesh_folder(source_dir, capture_dir, *, skeleton=None, texture_dir=None, name=None,
                       append: bool = False, overwrite: bool = False, up_axis: str = "Y", scale: float = 1.0,
                       fps: float | None = None, landmarks: int = DEFAULT_LANDMARKS, progress=None) -> dict:
    """Import one sequence from a folder of per-frame meshes.  Returns a summary dict."""
    progress = progress or (lambda *a: None)
    source_dir = Path(source_dir)
    if not source_dir.is_dir():
        raise Deep4DError(f"{source_dir}: folder not found")
    mesh_files = list_files(source_dir, MESH_EXTENSIONS)
    if not mesh_files:
        raise Deep4DError(f"{source_dir}: no mesh files (.obj or .ply)")
    name = capfmt.check_sequence_name(name or _default_name(source_dir))
    notes = []
    if up_axis.upper() == "Y":
        notes.append("converted from Y up to Blender's Z up")
    n = len(mesh_files)

    first = meshio.read_mesh(mesh_files[0])
    faces = np.ascontiguousarray(first.faces, dtype=np.int32)
    uv = first.uv
    has_uv = uv is not None
    if getattr(first, "triangulated", False):
        notes.append("polygons were triangulated")
    track = None
    if skeleton is not None:
        track = read_skeleton_file(skeleton, up_axis=up_axis, scale=scale)
        if track.frames != n:
            raise Deep4DError(f"{Path(skeleton).name}: {track.frames} skeleton frames, {source_dir.name} has {n} mesh frames")
        if fps is None and track.fps:
            fps = float(track.fps)

    tex_plan = _texture_dir_plan(mesh_files, texture_dir) if texture_dir is not None else None
    tex0 = tex_plan[0] if tex_plan is not None else _frame_texture(first, mesh_files[0])
    has_tex = tex0 is not None
    if has_tex and not has_uv:
        raise Deep4DError(f"{mesh_files[0].name}: a texture was found but the mesh has no UV coordinates")
    tex_size = None
    if has_tex:
        if not Path(tex0).is_file():
            raise Deep4DError(f"{tex0}: texture missing ({mesh_files[0].name}, frame 0)")
        tex_size = tuple(imageio.image_size(tex0))
    else:
        notes.append("no textures found: shape-only capture (appearance training needs textures)")
    if uv is None:
        uv = np.zeros((len(faces), 3, 2), dtype=np.float32)

    v0 = convert_points(first.vertices, up_axis, scale)
    if track is None:
        lm = select_landmarks(v0, landmarks)
        joint_names, parents = landmark_names(lm), [-1] * len(lm)
        notes.append(f"no skeleton: {len(lm)} landmark vertices are the pose input")
    else:
        lm = None
        joint_names, parents = track.names, track.parents

    extra = {"source": {"importer": "mesh-folder", "path": str(source_dir.absolute())}}
    if lm is not None:
        extra["landmarks"] = [int(i) for i in lm]
    if not has_tex:
        extra["appearance"] = False
    existing_meta = _existing_meta(capture_dir) if append else None
    if existing_meta is not None:
        fps = fps if fps is not None else float(existing_meta["fps"])
        if lm is not None and existing_meta.get("landmarks"):
            lm = np.array(existing_meta["landmarks"])
            joint_names = landmark_names(lm)
            extra["landmarks"] = [int(i) for i in lm]
        extra.pop("source")
    fps = float(fps if fps is not None else DEFAULT_FPS)

    with capfmt.CaptureWriter(capture_dir, fps=fps, joints=joint_names, parents=parents, faces=faces, uv=uv,
                              texture_size=tex_size or (0, 0), append=append, overwrite=overwrite,
                              extra=extra) as writer:
        seq = writer.add_sequence(name, n, with_rotations=track is not None and track.rotations is not None)
        for t, path in enumerate(mesh_files):
            mesh = first if t == 0 else meshio.read_mesh(path)
            _check_same_topology(mesh, faces, first.uv, path, t, mesh_files[0].name)
            verts = v0 if t == 0 else convert_points(mesh.vertices, up_axis, scale)
            joints = verts[lm] if track is None else track.positions[t]
            rot = None if track is None or track.rotations is None else track.rotations[t]
            pixels = None
            if has_tex:
                tex_path = tex_plan[t] if tex_plan is not None else _frame_texture(mesh, path)
                if tex_path is None:
                    raise Deep4DError(f"{path.name} (frame {t}): no texture found (frame 0 has {Path(tex0).name}); "
                                      "give --texture-dir")
                pixels = _load_texture(tex_path, t, path.name)
                if (pixels.shape[1], pixels.shape[0]) != tuple(tex_size):
                    raise Deep4DError(f"{tex_path} (frame {t}): texture is {pixels.shape[1]}x{pixels.shape[0]}, "
                                      f"frame 0's is {tex_size[0]}x{tex_size[1]}")
            seq.write_frame(t, vertices=verts, joints=joints, rotations=rot, texture=pixels,
                            source=f"{path.name} (frame {t})")
            progress("import", t + 1, n)
    return {"capture": str(Path(capture_dir)), "sequence": name, "frames": n, "vertices": int(len(v0)),
            "faces": int(len(faces)), "joints": len(joint_names), "texture_size": list(tex_size or (0, 0)),
            "fps": fps, "notes": notes}


def _default_name(folder: Path) -> str:
    cleaned = re.sub(r"[^A-Za-z0-9_.\-]", "_", folder.absolute().name).strip("_.-") or "sequence"
    return cleaned[:64]


def _existing_meta(capture_dir):
    p = Path(capture_dir) / capfmt.CAPTURE_JSON
    if not p.is_file():
        return None
    return capfmt.Capture.open(capture_dir).meta


def _check_same_topology(mesh, faces, uv0, path, t, first_name):
    if len(mesh.vertices) == 0:
        raise Deep4DError(f"{path.name} (frame {t}): no vertices")
    if mesh.faces.shape != faces.shape or not np.array_equal(mesh.faces, faces):
        raise Deep4DError(f"{path.name} (frame {t}): triangles differ from {first_name} "
                          f"({len(mesh.faces)} vs {len(faces)} faces or a different face list); "
                          "a capture needs the same topology in every frame")
    if (mesh.uv is None) != (uv0 is None) or (uv0 is not None and not np.allclose(mesh.uv, uv0, atol=1e-5)):
        raise Deep4DError(f"{path.name} (frame {t}): UV layout differs from {first_name}")


# -- the capture-folder importer ----------------------------------------------------------------------

def import_capture_folder(source_dir, capture_dir, *, name=None, append: bool = False, overwrite: bool = False,
                          progress=None) -> dict:
    """Check a capture folder in depth and copy it (or its sequence ``name``) to ``capture_dir``."""
    progress = progress or (lambda *a: None)
    src = capfmt.Capture.open(source_dir)
    if Path(capture_dir).absolute() == src.root.absolute():
        raise Deep4DError(f"{capture_dir}: source and destination are the same capture")
    src.validate(progress=progress)
    names = [src.sequence(name).name] if name else src.sequence_names
    meta = {k: v for k, v in src.meta.items() if k not in ("sequences",)}
    total = sum(src.sequence(n).frames for n in names)
    done = 0
    with capfmt.CaptureWriter(capture_dir, fps=src.fps, joints=src.joint_names, parents=src.parents,
                              faces=src.faces, uv=src.uv, texture_size=src.texture_size, append=append,
                              overwrite=overwrite, extra=meta) as writer:
        if append and writer.existing is not None and writer.existing.meta.get("landmarks") != src.meta.get("landmarks"):
            raise Deep4DError(f"{src.root}: its landmark vertices differ from those of {capture_dir}")
        for n in names:
            rots = src.rotations(n)
            seq = writer.add_sequence(n, src.sequence(n).frames, with_rotations=rots is not None)
            verts, joints = src.vertices(n), src.joints(n)
            for t in range(src.sequence(n).frames):
                seq.write_frame(t, vertices=verts[t], joints=joints[t],
                                rotations=None if rots is None else rots[t],
                                texture_file=src.texture_path(n, t) if src.has_textures else None)
                done += 1
                progress("copy", done, total)
    return {"capture": str(Path(capture_dir)), "sequences": names, "frames": total}


def import_source(source_dir, capture_dir, **kw) -> dict:
    """What ``python -m deep4d_addon import`` does: a capture folder or a folder of meshes."""
    source_dir = Path(source_dir)
    if (source_dir / capfmt.CAPTURE_JSON).is_file():
        for opt in ("skeleton", "texture_dir"):
            if kw.get(opt) is not None:
                raise Deep4DError(f"{source_dir}: is already a Deep4D capture; --{opt.replace('_', '-')} does not apply")
        keep = {k: kw[k] for k in ("name", "append", "overwrite", "progress") if k in kw}
        return import_capture_folder(source_dir, capture_dir, **keep)
    return import_mesh_folder(source_dir, capture_dir, **kw)
