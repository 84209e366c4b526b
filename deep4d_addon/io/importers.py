"""Importers: turn what capture pipelines deliver into a Deep4D capture folder.

* :func:`write_mesh_sequence` — the one writer of mesh sequences (per-frame vertices of one topology, with
  textures and a skeleton or landmarks) into a capture: every per-frame check lives there.  The mesh-folder
  importer and Blender's scene-object importer (``scene_import.py``) both feed it frames.
* :func:`import_mesh_folder` — a folder of per-frame mesh files (OBJ or PLY) with one texture per frame (named
  by the OBJ's material, found in a texture folder, or matched by file name) and a skeleton from a BVH file
  or a joints array (.npy / .csv).  Without a skeleton the pose input becomes landmarks: fixed mesh vertices
  spread over the body.
* :func:`import_capture_folder` — another Deep4D capture folder, checked in depth and copied (or appended).
* :func:`import_source` — picks one of the two, as ``python -m deep4d_addon import`` does.

Every function validates everything before anything is written in place and leaves no partial capture
behind on failure (see :class:`capture_writer.CaptureWriter`).  Inputs are only ever read: an output folder that
overlaps one (links resolved) is refused, and ``overwrite`` replaces only a Deep4D capture or model folder.
"""
from __future__ import annotations

import csv
import io
import itertools
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .capture import Capture
from .capture_format import CAPTURE_JSON, check_sequence_name
from .capture_writer import CaptureWriter
from ..core import checks
from . import describe, imageio, meshio
from ..rig import quat
from ..core.errors import Deep4DError

MESH_EXTENSIONS = (".obj", ".ply")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
DEFAULT_FPS = 30.0
DEFAULT_LANDMARKS = 32
# The pose input of a landmark capture is the landmarks' positions around their centroid (its root): one
# landmark is always at it, so the network sees nothing but zeros (training failed on a NaN metric).
MIN_LANDMARKS = 3


def natural_key(path: Path):
    """Sort ``frame2`` before ``frame10``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", Path(path).name)]


def list_files(folder: Path, extensions) -> list[Path]:
    return sorted((p for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in extensions),
                  key=natural_key)


def convert_points(points: np.ndarray, up_axis: str, scale: float) -> np.ndarray:
    """Source coordinates to Blender's Z-up metres (``scale``: a positive finite number)."""
    scale = checks.positive_number(scale, "scale")
    pts = np.asarray(points, dtype=np.float64)
    if up_axis.upper() == "Y":
        pts = quat.y_up_to_z_up(pts)
    elif up_axis.upper() != "Z":
        raise Deep4DError(f"up axis {up_axis!r}: use 'Y' or 'Z'")
    return pts * scale


def select_landmarks(vertices: np.ndarray, count: int = DEFAULT_LANDMARKS) -> np.ndarray:
    """Vertex indices spread over the surface (farthest-point sampling, deterministic).

    Starts from the vertex farthest from the centroid so the choice does not depend on vertex order.
    """
    v = np.asarray(vertices, dtype=np.float64)
    count = min(checks.whole_number(count, "landmarks", minimum=MIN_LANDMARKS), len(v))
    first = int(np.argmax(np.linalg.norm(v - v.mean(axis=0), axis=1)))
    chosen = [first]
    dist = np.linalg.norm(v - v[first], axis=1)
    for _ in range(count - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(v - v[nxt], axis=1))
    return np.array(chosen, dtype=np.int64)


def check_landmark_count(capture) -> None:
    """Refuse a landmark capture with fewer than :data:`MIN_LANDMARKS` landmarks (imported before the limit)
    for training, naming the cause and the remedy."""
    lm = capture.meta.get("landmarks") or ()
    if 0 < len(lm) < MIN_LANDMARKS:
        raise Deep4DError(f"{capture.root}: its pose input is {len(lm)} landmark vertex"
                          f"{'' if len(lm) == 1 else 'ices'}; training needs at least {MIN_LANDMARKS} (their "
                          "positions around their centroid are the pose: one is always at it); import it again "
                          f"with --landmarks {MIN_LANDMARKS} or more, or with --skeleton FILE")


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
    from one capture), converted from Y up like the meshes.  ``.npy`` holds (T, J, 3) real numbers; ``.csv``
    (UTF-8, a byte order mark allowed) holds one row per frame of x, y, z per joint, with an optional header
    row naming the columns ``<joint>.x`` ...  Every value must be finite; a message names the file, and the
    frame and joint (``.npy``) or line and column (``.csv``) of the first that is not.
    """
    path = Path(path)
    checks.positive_number(scale, "scale")
    if not path.is_file():
        raise Deep4DError(f"{path}: skeleton file not found")
    ext = path.suffix.lower()
    if ext == ".bvh":
        from . import bvh
        from ..rig import skeleton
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
        checks.check_real_array(arr, path, "joints")
        if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] < 1 or arr.shape[1] < 1:
            raise Deep4DError(f"{path}: joints array has shape {arr.shape}, expected (frames, joints, 3) with at "
                              "least one frame and one joint")
        ok = np.isfinite(arr).all(axis=2)
        if not ok.all():
            t, j = (int(i) for i in np.argwhere(~ok)[0])
            raise Deep4DError(f"{path}: frame {t}, joint {j} is NaN or infinite")
        names = [f"joint_{j:02d}" for j in range(arr.shape[1])]
        pos = convert_points(arr, up_axis, scale)
        return SkeletonTrack(names, [-1] * len(names), pos, source=path)
    if ext == ".csv":
        return _read_joints_csv(path, up_axis, scale)
    raise Deep4DError(f"{path}: unsupported skeleton file (use .bvh, .npy or .csv)")


def _scaled(skel, motion, scale):
    from ..rig.skeleton import Motion, Skeleton
    ends = {j: np.asarray(o) * scale for j, o in skel.end_sites.items()}
    trans = None if motion.local_translations is None else motion.local_translations * scale
    return (Skeleton(skel.names, skel.parents, skel.offsets * scale, ends),
            Motion(motion.root_positions * scale, motion.local_rotations, motion.fps, trans))


def _read_joints_csv(path: Path, up_axis: str, scale: float) -> SkeletonTrack:
    try:
        text = path.read_bytes().decode("utf-8-sig")          # a byte order mark is not part of the first name
    except OSError as e:
        raise Deep4DError(f"{path}: unreadable ({e.strerror or e})") from None
    except UnicodeDecodeError as e:
        raise Deep4DError(f"{path}: not UTF-8 text (byte {e.start})") from None
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        rows = [(reader.line_num, r) for r in reader if r and any(c.strip() for c in r)]
    except csv.Error as e:
        raise Deep4DError(f"{path} line {reader.line_num}: unreadable CSV ({e})") from None
    if not rows:
        raise Deep4DError(f"{path}: empty joints file")
    header = None
    try:
        float(rows[0][1][0])
    except ValueError:
        header, rows = rows[0], rows[1:]
    if not rows:
        raise Deep4DError(f"{path}: no frames after the header")
    first_line, first = rows[0]
    width = len(first)
    if width % 3:
        raise Deep4DError(f"{path} line {first_line}: {width} columns; expected x, y, z per joint")
    if header is not None and len(header[1]) != width:
        raise Deep4DError(f"{path} line {header[0]}: the header has {len(header[1])} columns, the frames have "
                          f"{width}")
    data = np.empty((len(rows), width))
    for i, (line, r) in enumerate(rows):
        if len(r) != width:
            raise Deep4DError(f"{path} line {line}: {len(r)} columns, expected {width}")
        for k, c in enumerate(r):
            try:
                data[i, k] = float(c)
            except ValueError:
                raise Deep4DError(f"{path} line {line}: column {k + 1} is {c.strip()!r}, not a number") from None
            if not np.isfinite(data[i, k]):
                raise Deep4DError(f"{path} line {line}: column {k + 1} is {c.strip()!r}, not a finite number")
    J = width // 3
    names = [f"joint_{j:02d}" for j in range(J)]
    if header is not None:
        named = [re.sub(r"[._ ]?[xX]$", "", header[1][3 * j].strip()) or f"joint_{j:02d}" for j in range(J)]
        if len(set(named)) == J:
            names = named
    pos = convert_points(data.reshape(len(rows), J, 3), up_axis, scale)
    return SkeletonTrack(names, [-1] * J, pos, source=path)


# -- textures ---------------------------------------------------------------------------------------

def _files_in(folder: Path, extensions, folder_kind: str, files_kind: str) -> list:
    """The files of ``folder`` with one of ``extensions`` (natural order); one line when the folder is missing
    (``PATH: <folder_kind> not found``) or holds none (``PATH: no <files_kind>``)."""
    if not folder.is_dir():
        raise Deep4DError(f"{folder}: {folder_kind} not found")
    files = list_files(folder, extensions)
    if not files:
        raise Deep4DError(f"{folder}: no {files_kind}")
    return files


def _texture_dir_plan(mesh_files, texture_dir):
    """One image of ``texture_dir`` per frame: matched by file stem, else in natural order."""
    texture_dir = Path(texture_dir)
    images = _files_in(texture_dir, IMAGE_EXTENSIONS, "texture folder", "texture images (.png, .jpg)")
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


# -- the one writer of mesh sequences ---------------------------------------------------------------

@dataclass
class MeshFrame:
    """One frame of a mesh sequence on its way into a capture (see :func:`write_mesh_sequence`).

    ``vertices`` (V, 3) world space, Z up, metres (the importer has converted them); ``faces`` (F, 3) vertex
    indices; ``uv`` (F, 3, 2) per face corner or None; ``where`` names the input in error messages
    ("frame_0003.obj (frame 3)", "Sphere frame 4") and ``label`` the frame alone ("frame 3"), for messages
    about its texture file; ``texture`` an image file, uint8 (H, W, 3) pixels (row 0 at the top) or None.
    """
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None
    where: str
    label: str = ""
    texture: object = None
    triangulated: bool = False


def write_mesh_sequence(capture_dir, frames, *, name: str, source: str, count: int | None = None,
                        skeleton: SkeletonTrack | None = None, append: bool = False, overwrite: bool = False,
                        fps: float | None = None, default_fps: float = DEFAULT_FPS,
                        landmarks: int = DEFAULT_LANDMARKS, extra: dict | None = None, inputs=(),
                        progress=None) -> dict:
    """Write one sequence of per-frame meshes (one topology) into the capture ``capture_dir``.

    What every importer of mesh sequences goes through, so that each check is made once, here:
    ``frames`` yields :class:`MeshFrame` one at a time (``count`` of them; ``len(frames)`` when omitted), so
    a sequence never has to fit in memory.  Frame 0 fixes the topology, the UV layout, the vertex count,
    whether there are textures and their size; every later frame must match it, and the skeleton track
    (``skeleton``, already in world Z-up metres) must have ``count`` frames.  Without a skeleton the pose
    input is ``landmarks`` vertices chosen on frame 0, or, when appending to a landmark capture, the
    capture's own.  The frame rate is ``fps``, else the skeleton file's, else (appending) the capture's,
    else ``default_fps``.  ``extra`` holds fields for a new capture's capture.json (e.g. ``source``); an
    existing capture keeps its own.  ``source`` names the whole input ("walk", "Sphere") in messages;
    ``inputs`` are the files and folders the frames are read from, which the capture must not overlap
    (see :func:`fileio.check_output_folder`, checked before anything is read).
    ``progress("import", done, count)`` after each frame.  Returns the summary the CLI prints, with
    ``pose_input`` (:func:`describe.pose_input`: landmarks or skeleton, and whether mocap can drive a model of
    it); a landmark capture's ``notes`` say in words that it cannot be driven by mocap.
    """
    progress = progress or (lambda *a: None)
    name = check_sequence_name(name)
    landmarks = checks.whole_number(landmarks, "landmarks")
    CaptureWriter.check_target(capture_dir, inputs, overwrite=overwrite, append=append)
    n = len(frames) if count is None else int(count)
    if n < 1:
        raise Deep4DError(f"{source}: no frames")
    track = skeleton
    if track is not None and track.frames != n:
        label = track.source if track.source is not None else "skeleton"
        raise Deep4DError(f"{label}: {track.frames} skeleton frames, {source} has {n} mesh frames")
    existing = _existing_capture(capture_dir) if append else None

    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise Deep4DError(f"{source}: no frames")
    layout = _SequenceLayout.of_first_frame(first)
    lm, joint_names, parents = _pose_input(track, existing, first, landmarks)
    fps = _sequence_fps(fps, track, existing, default_fps)
    meta = {}
    if existing is None:
        meta = dict(extra or {})
        if lm is not None:
            meta["landmarks"] = [int(i) for i in lm]
        if not layout.has_textures:
            meta["appearance"] = False

    rotations = track is not None and track.rotations is not None
    with CaptureWriter(capture_dir, fps=fps, joints=joint_names, parents=parents, faces=layout.faces,
                       uv=layout.uv, texture_size=layout.texture_size, append=append, overwrite=overwrite,
                       extra=meta, inputs=inputs) as writer:
        if writer.existing is not None and layout.num_vertices != writer.existing.num_vertices:
            raise Deep4DError(f"{first.where}: {layout.num_vertices} vertices, the capture's meshes have "
                              f"{writer.existing.num_vertices}")
        seq = writer.add_sequence(name, n, with_rotations=rotations)
        _write_frames(seq, itertools.chain([first], frames), n, layout, lm, track, source, progress)
    pose = describe.pose_input(landmarks=track is None, joints=len(joint_names))
    notes = list(layout.notes)
    if not pose["mocap"]:
        notes.append(pose["note"])
    return {"capture": str(Path(capture_dir)), "sequence": name, "frames": n, "vertices": int(layout.num_vertices),
            "faces": int(len(layout.faces)), "joints": len(joint_names), "texture_size": list(layout.texture_size),
            "fps": fps, "pose_input": pose, "notes": notes}


@dataclass
class _SequenceLayout:
    """What frame 0 fixes for the whole sequence: triangles, UVs, vertex count, textures and their size."""
    first: MeshFrame
    faces: np.ndarray
    uv: np.ndarray
    num_vertices: int
    has_textures: bool
    texture_size: tuple
    notes: list

    @classmethod
    def of_first_frame(cls, first: MeshFrame) -> "_SequenceLayout":
        faces = np.ascontiguousarray(first.faces, dtype=np.int32)
        _check_frame(first, first, faces)
        notes = []
        if first.triangulated:
            notes.append("polygons were triangulated")
        has_tex = first.texture is not None
        tex_size = (0, 0)
        if has_tex:
            if first.uv is None:
                raise Deep4DError(f"{first.where}: a texture was found but the mesh has no UV coordinates")
            tex_size = _texture_size(first)
        else:
            notes.append("no textures found: shape-only capture (appearance training needs textures)")
        uv = first.uv if first.uv is not None else np.zeros((len(faces), 3, 2), dtype=np.float32)
        return cls(first, faces, uv, len(first.vertices), has_tex, tex_size, notes)


def _pose_input(track: SkeletonTrack | None, existing, first: MeshFrame, landmarks: int):
    """``(landmark vertices or None, joint names, parents)``: the skeleton track's joints, else the landmark
    vertices of the capture appended to, else ``landmarks`` vertices chosen on frame 0."""
    if track is not None:
        return None, track.names, track.parents
    if existing is not None and existing.meta.get("landmarks"):
        lm = np.asarray(existing.meta["landmarks"], dtype=np.int64)
    else:
        lm = select_landmarks(first.vertices, landmarks)
    return lm, landmark_names(lm), [-1] * len(lm)


def _sequence_fps(fps, track: SkeletonTrack | None, existing, default_fps) -> float:
    """``fps``, else the skeleton file's, else (appending) the capture's, else ``default_fps``."""
    if fps is None and track is not None and track.fps:
        fps = track.fps
    if fps is None and existing is not None:
        fps = existing.fps
    return checks.positive_number(fps if fps is not None else default_fps, "fps")


def _write_frames(seq, frames, n: int, layout: _SequenceLayout, lm, track, source: str, progress) -> None:
    """Every frame checked against frame 0 and written, joints from the skeleton track or the landmark
    vertices ``lm``; exactly ``n`` of them."""
    first = layout.first
    rotations = track is not None and track.rotations is not None
    done = 0
    for t, frame in enumerate(frames):
        if t >= n:
            raise Deep4DError(f"{source}: more than the {n} frames announced")
        if t:
            _check_frame(frame, first, layout.faces)
        pixels = _frame_pixels(frame, first, layout.texture_size) if layout.has_textures else None
        if not layout.has_textures and frame.texture is not None:
            raise Deep4DError(f"{frame.where}: has a texture ({_texture_name(frame.texture)}) but "
                              f"{first.where} has none")
        verts = frame.vertices
        seq.write_frame(t, vertices=verts, joints=verts[lm] if track is None else track.positions[t],
                        rotations=track.rotations[t] if rotations else None, texture=pixels,
                        source=frame.where)
        done = t + 1
        progress("import", done, n)
    if done < n:
        raise Deep4DError(f"{source}: {done} frames, {n} were announced")


def _existing_capture(capture_dir):
    """The capture an append goes into, or None where there is none yet."""
    if not (Path(capture_dir) / CAPTURE_JSON).is_file():
        return None
    return Capture.open(capture_dir)


def _check_frame(frame: MeshFrame, first: MeshFrame, faces: np.ndarray) -> None:
    """Frame ``frame`` has frame 0's topology, UV layout and vertex count, and finite vertices."""
    where = frame.where
    verts = np.asarray(frame.vertices)
    if len(verts) == 0:
        raise Deep4DError(f"{where}: no vertices")
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise Deep4DError(f"{where}: vertices have shape {verts.shape}, expected (V, 3)")
    if frame is not first:
        f = np.asarray(frame.faces)
        if f.shape != faces.shape or not np.array_equal(f, faces):
            raise Deep4DError(f"{where}: triangles differ from {first.where}: {len(f)} vs {len(faces)} "
                              "faces or a different face list; a capture needs the same topology in every frame")
        if (frame.uv is None) != (first.uv is None) or (
                first.uv is not None and not np.allclose(frame.uv, first.uv, atol=1e-5)):
            raise Deep4DError(f"{where}: UV layout differs from {first.where}")
        if len(verts) != len(first.vertices):
            raise Deep4DError(f"{where}: {len(verts)} vertices, {first.where} has {len(first.vertices)}")
    ok = np.isfinite(verts).all(axis=1)
    if not ok.all():
        raise Deep4DError(f"{where}: vertex {int(np.argmin(ok))} is NaN or infinite")


def _texture_name(texture) -> str:
    return "pixels" if isinstance(texture, np.ndarray) else Path(texture).name


def _texture_size(first: MeshFrame) -> tuple[int, int]:
    """(width, height) of frame 0's texture (from the file's header: nothing is decoded)."""
    tex = first.texture
    if isinstance(tex, np.ndarray):
        return int(tex.shape[1]), int(tex.shape[0])
    if not Path(tex).is_file():
        raise Deep4DError(f"{first.where}: texture file {tex} not found")
    w, h = imageio.image_size(tex)
    return int(w), int(h)


def _frame_pixels(frame: MeshFrame, first: MeshFrame, size) -> np.ndarray:
    """uint8 RGB pixels of the frame's texture, the size of frame 0's; 16-bit or grey images are refused."""
    tex = frame.texture
    if tex is None:
        raise Deep4DError(f"{frame.where}: no texture found ({first.label or first.where} has "
                          f"{_texture_name(first.texture)}); give a texture folder (--texture-dir)")
    if isinstance(tex, np.ndarray):
        pixels, what = tex, frame.where
    else:
        path = Path(tex)
        if not path.is_file():
            raise Deep4DError(f"{frame.where}: texture file {path} not found")
        pixels = imageio.read_image_rgb8(path)
        what = f"{path} ({frame.label})" if frame.label else str(path)
    if pixels.ndim < 2 or (pixels.shape[1], pixels.shape[0]) != tuple(size):
        raise Deep4DError(f"{what}: texture is {pixels.shape[1]}x{pixels.shape[0]}, "
                          f"{first.label or first.where}'s is {size[0]}x{size[1]}")
    return pixels


# -- the mesh-folder importer -------------------------------------------------------------------------

def import_mesh_folder(source_dir, capture_dir, *, skeleton=None, texture_dir=None, name=None,
                       append: bool = False, overwrite: bool = False, up_axis: str = "Y", scale: float = 1.0,
                       fps: float | None = None, landmarks: int = DEFAULT_LANDMARKS, progress=None) -> dict:
    """Import one sequence from a folder of per-frame meshes (read one at a time).  Returns a summary dict."""
    source_dir = Path(source_dir)
    mesh_files = _files_in(source_dir, MESH_EXTENSIONS, "folder", "mesh files (.obj or .ply)")
    name = check_sequence_name(name or _default_name(source_dir))
    convert_points(np.zeros((0, 3)), up_axis, scale)         # refuses an unknown up axis or a bad scale first
    checks.whole_number(landmarks, "landmarks")
    track = read_skeleton_file(skeleton, up_axis=up_axis, scale=scale) if skeleton is not None else None
    tex_plan = _texture_dir_plan(mesh_files, texture_dir) if texture_dir is not None else None

    def frames():
        for t, path in enumerate(mesh_files):
            mesh = meshio.read_mesh(path)
            yield MeshFrame(convert_points(mesh.vertices, up_axis, scale), mesh.faces, mesh.uv,
                            where=f"{path.name} (frame {t})", label=f"frame {t}",
                            texture=tex_plan[t] if tex_plan is not None else _frame_texture(mesh, path),
                            triangulated=bool(getattr(mesh, "triangulated", False)))

    summary = write_mesh_sequence(
        capture_dir, frames(), count=len(mesh_files), name=name, source=source_dir.name, skeleton=track,
        append=append, overwrite=overwrite, fps=fps, landmarks=landmarks,
        extra={"source": {"importer": "mesh-folder", "path": str(source_dir.absolute())}},
        inputs=(source_dir, skeleton, texture_dir), progress=progress)
    if up_axis.upper() == "Y":
        summary["notes"].insert(0, "converted from Y up to Blender's Z up")
    return summary


def _default_name(folder: Path) -> str:
    cleaned = re.sub(r"[^A-Za-z0-9_.\-]", "_", folder.absolute().name).strip("_.-") or "sequence"
    return cleaned[:64]


# -- the capture-folder importer ----------------------------------------------------------------------

def import_capture_folder(source_dir, capture_dir, *, name=None, append: bool = False, overwrite: bool = False,
                          progress=None) -> dict:
    """Check a capture folder in depth and copy it (or its sequence ``name``) to ``capture_dir``."""
    progress = progress or (lambda *a: None)
    CaptureWriter.check_target(capture_dir, (source_dir,), overwrite=overwrite, append=append)
    src = Capture.open(source_dir)
    src.validate(progress=progress)
    names = [src.sequence(name).name] if name else src.sequence_names
    meta = {k: v for k, v in src.meta.items() if k not in ("sequences",)}
    total = sum(src.sequence(n).frames for n in names)
    done = 0
    with CaptureWriter(capture_dir, fps=src.fps, joints=src.joint_names, parents=src.parents,
                              faces=src.faces, uv=src.uv, texture_size=src.texture_size, append=append,
                              overwrite=overwrite, extra=meta, inputs=(source_dir,)) as writer:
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
    pose = describe.capture_pose_input(src)
    return {"capture": str(Path(capture_dir)), "sequences": names, "frames": total, "pose_input": pose,
            "notes": [] if pose["mocap"] else [pose["note"]]}


def import_source(source_dir, capture_dir, **kw) -> dict:
    """What ``python -m deep4d_addon import`` does: a capture folder or a folder of meshes."""
    source_dir = Path(source_dir)
    if (source_dir / CAPTURE_JSON).is_file():
        for opt in ("skeleton", "texture_dir"):
            if kw.get(opt) is not None:
                raise Deep4DError(f"{source_dir}: is already a Deep4D capture; --{opt.replace('_', '-')} does not apply")
        keep = {k: kw[k] for k in ("name", "append", "overwrite", "progress") if k in kw}
        return import_capture_folder(source_dir, capture_dir, **keep)
    return import_mesh_folder(source_dir, capture_dir, **kw)
