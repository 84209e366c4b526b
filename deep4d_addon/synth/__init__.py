"""Synthetic volumetric captures: a person in loose clothes, procedural (or BVH-driven) mocap, per-frame
meshes with one fixed topology, joints, rotations and textures, written as a Deep4D capture folder.

Real 4D captures cannot be shipped, so this generator stands in for one.  What makes it behave like a
capture rather than like skinned geometry: the clothes are simulated (they lag, swing and overshoot), the
muscles bulge non-linearly with the joint angles, folds appear where cloth compresses, and the texture of
every frame carries pose-dependent shading (creases, occlusion, baked studio light) on top of a static
print, so a fitted linear-blend-skinning model leaves a clearly measurable residual (see
:mod:`deep4d_addon.rig.lbs`).

    generate(out_dir, preset="tiny" | "demo" | "full", seed=0, bvh_files=None, overwrite=False, progress=None)

Everything is deterministic per seed.  The mocap is also written as BVH files inside the capture
(``bvh/<sequence>.bvh``), and ``capture.json`` records under ``"source"``: ``generator`` ("deep4d-synth"),
``preset``, ``seed``, ``motion`` ("procedural" or "bvh"), ``bvh`` ({sequence: "bvh/<sequence>.bvh"}),
``parts`` ({part: [first vertex, end vertex]}, e.g. "head", "tunic") and ``cloth_parts`` (the simulated ones).

Modules: :mod:`.rig` (skeleton, joint-angle vocabulary), :mod:`.mocap` (procedural motion, root solver),
:mod:`.body` (mesh, UV atlas, skinning weights), :mod:`.deform` (skinning, bulges, cloth simulation, folds),
:mod:`.texture` (rasterised atlas, painted albedo, per-frame shading).
"""
from __future__ import annotations

import re
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import Deep4DError
from ..rig.skeleton import Motion, Skeleton, forward_kinematics
from . import body, deform, motion as mocap, rig, texture

__all__ = ["PRESETS", "Preset", "Character", "build_character", "generate", "make_motions"]

FPS = 30.0


@dataclass(frozen=True)
class Preset:
    name: str
    density: float                      # mesh resolution (1.0 = about 3,700 vertices)
    texture_size: int
    sequences: tuple                    # (motion, frames) for the procedural mocap
    bvh_frames: int                     # most frames taken from each external BVH
    preroll: int = 30                   # simulated frames before frame 0
    settle: int = 20                    # static settling frames before the pre-roll
    substeps: int = 4


PRESETS = {
    "tiny": Preset("tiny", 0.5, 64, (("walk", 40), ("wave", 40)), bvh_frames=40, preroll=15, settle=10,
                   substeps=3),
    "demo": Preset("demo", 1.0, 256, (("walk", 180), ("run", 120), ("jump", 120), ("wave", 180)), bvh_frames=200),
    "full": Preset("full", 1.0, 1024, (("walk", 540), ("run", 360), ("jump", 360), ("wave", 540)), bvh_frames=600),
}


@dataclass
class Character:
    """The performer for one preset: skeleton, mesh, skinning, textures."""
    preset: Preset
    skeleton: Skeleton
    mesh: body.Mesh
    weights: tuple
    bind_pos: np.ndarray
    bind_rot: np.ndarray
    baker: texture.TextureBaker

    def deformer(self) -> deform.Deformer:
        return deform.Deformer(self.mesh, self.weights, self.bind_pos, self.bind_rot, FPS, self.preset.substeps)

    def part_ranges(self) -> dict:
        return {p.name: [int(p.first), int(p.first + p.count)] for p in self.mesh.parts}


def _preset(preset) -> Preset:
    if isinstance(preset, Preset):
        return preset
    if preset not in PRESETS:
        raise Deep4DError(f"synth: unknown preset {preset!r} (choose {', '.join(PRESETS)})")
    return PRESETS[preset]


def _seed(seed) -> int:
    try:
        s = int(seed)
    except (TypeError, ValueError):
        raise Deep4DError(f"synth: seed must be an integer, got {seed!r}") from None
    if s != seed or s < 0:
        raise Deep4DError(f"synth: seed must be a non-negative integer, got {seed!r}")
    return s


def build_character(preset="tiny", seed: int = 0) -> Character:
    p = _preset(preset)
    skel = rig.make_skeleton()
    parts = body.make_parts(skel, p.density)
    mesh = body.build_mesh(parts, p.texture_size)
    weights = body.skin_weights(mesh, skel)
    bpos, brot = rig.bind_pose(skel)
    baker = texture.TextureBaker(mesh, p.texture_size, _seed(seed))
    return Character(p, skel, mesh, weights, bpos, brot, baker)


# -- motions ------------------------------------------------------------------------------------------------

@dataclass
class Sequence:
    name: str
    motion: Motion        # the captured frames
    preroll: Motion       # frames simulated before frame 0 (may be empty)


def _rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(name.encode("utf-8"))])


def make_motions(preset="tiny", seed: int = 0, skeleton: Skeleton | None = None) -> list[Sequence]:
    """The preset's procedural mocap clips for ``seed``."""
    p = _preset(preset)
    skel = skeleton or rig.make_skeleton()
    out = []
    for kind, frames in p.sequences:
        clip = mocap.make_clip(kind, skel, _rng(_seed(seed), kind), frames, p.preroll, FPS)
        m = clip.motion
        pre = Motion(m.root_positions[:clip.preroll], m.local_rotations[:clip.preroll], FPS)
        out.append(Sequence(kind, clip.captured(), pre))
    return out


def _sequence_name(stem: str, taken: set) -> str:
    name = re.sub(r"[^A-Za-z0-9_.\-]", "_", stem)
    name = re.sub(r"^[^A-Za-z0-9]+", "", name)[:60] or "bvh"
    base, k = name, 2
    folded = {t.casefold() for t in taken}
    while name.casefold() in folded:            # Walk.bvh beside walk.bvh: one folder on Windows and macOS
        name = f"{base}_{k}"
        k += 1
    taken.add(name)
    return name


def _lead_in(motion: Motion) -> int:
    """How many leading frames to drop: a reference pose glued before the take (the cgspeed T-pose frame)
    or a lead-in that snaps into the motion, i.e. frames that jump far more than the take itself moves."""
    T = motion.num_frames
    if T < 4:
        return 0
    q = motion.local_rotations
    d = np.abs(np.sum(q[1:] * q[:-1], axis=-1))
    jump = np.degrees(2 * np.arccos(np.clip(d, 0.0, 1.0))).max(axis=1)      # (T-1,) worst joint per frame
    limit = max(10.0, 8.0 * float(np.median(jump)))
    skip = 0
    while skip < min(T // 10 + 1, T - 2) and jump[skip] > limit:
        skip += 1
    return skip


def bvh_motions(paths, preset="tiny", skeleton: Skeleton | None = None) -> list[Sequence]:
    """External BVH files retargeted onto the performer, resampled to 30 fps, cropped to the preset."""
    from ..io.bvh import load_bvh
    from ..rig.retarget import retarget_motion
    p = _preset(preset)
    skel = skeleton or rig.make_skeleton()
    out = []
    taken: set = set()
    for path in paths:
        path = Path(path)
        if not path.is_file():
            raise Deep4DError(f"{path}: BVH file not found")
        src_skel, src_motion, _scale = load_bvh(path)
        if src_motion.num_frames < 2:
            raise Deep4DError(f"{path.name}: needs at least 2 frames of motion, has {src_motion.num_frames}")
        skip = _lead_in(src_motion)
        if skip:
            src_motion = Motion(src_motion.root_positions[skip:], src_motion.local_rotations[skip:], src_motion.fps,
                                None if src_motion.local_translations is None else src_motion.local_translations[skip:])
        # Crop before retargeting (cheaper), keeping a margin for the resampling.
        keep = int(np.ceil(p.bvh_frames * src_motion.fps / FPS)) + 2
        if src_motion.num_frames > keep:
            src_motion = Motion(src_motion.root_positions[:keep], src_motion.local_rotations[:keep], src_motion.fps,
                                None if src_motion.local_translations is None else src_motion.local_translations[:keep])
        m = retarget_motion(skel, src_skel, src_motion, source_name=path.name)
        m = mocap.resample(m, FPS)
        m = Motion(m.root_positions[:p.bvh_frames], m.local_rotations[:p.bvh_frames], FPS)
        if not (np.isfinite(m.root_positions).all() and np.isfinite(m.local_rotations).all()):
            raise Deep4DError(f"{path.name}: the motion holds NaN or infinite values")
        m = _place_on_stage(skel, m)
        out.append(Sequence(_sequence_name(path.stem, taken), m, Motion(np.zeros((0, 3)), np.zeros((0, skel.num_joints, 4)), FPS)))
    return out


def _place_on_stage(skel: Skeleton, m: Motion) -> Motion:
    """Centre the path on the stage and put the soles on the floor (a single shift for the whole take)."""
    pos, rot = forward_kinematics(skel, m)
    soles = rig.foot_points(pos, rot)[..., 2].reshape(m.num_frames, -1).min(axis=1)
    root = m.root_positions.copy()
    root[:, 2] -= np.percentile(soles, 10)
    mid = 0.5 * (root[:, :2].min(axis=0) + root[:, :2].max(axis=0))
    root[:, :2] -= mid
    return Motion(root, m.local_rotations, m.fps)


# -- the capture ----------------------------------------------------------------------------------------------

def simulate_sequence(character: Character, seq: Sequence):
    """Yield (vertices, joints, rotations, texture) for every captured frame of ``seq``, in order."""
    skel = character.skeleton
    d = character.deformer()
    if seq.preroll.num_frames:
        ppos, prot = forward_kinematics(skel, seq.preroll)
    else:
        ppos = prot = None
    pos, rot = forward_kinematics(skel, seq.motion)
    first = (ppos[0], prot[0]) if ppos is not None else (pos[0], rot[0])
    d.settle(first[0], first[1], character.preset.settle)
    if ppos is not None:
        for t in range(len(ppos)):
            d.step(ppos[t], prot[t])
    for t in range(len(pos)):
        verts, shading = d.step(pos[t], rot[t])
        tex = character.baker.frame(shading["fold"], shading["occlusion"], shading["light"])
        yield verts, pos[t], rot[t], tex


def generate(out_dir, preset="tiny", seed=0, bvh_files=None, overwrite=False, progress=None) -> dict:
    """Write a synthetic capture to ``out_dir`` and return a summary dict.

    ``preset``: "tiny" (tests: under 1,000 vertices, 2 x 40 frames, 64^2), "demo" (about 3,700 vertices,
    600 frames of walk/run/jump/wave, 256^2) or "full" (paper scale: 1,800 frames, 1024^2, streamed).
    ``bvh_files``: BVH paths that drive the performer instead of the procedural mocap, one sequence each
    (named after the file), resampled to 30 fps and cropped to the preset's frame budget.
    ``progress(stage, done, total)``: stage "prepare" (0..3 of 3: character, motion, BVH files), then
    "synthesize" once per frame with ``done``/``total`` counting all frames of all sequences.
    """
    from ..io.bvh import write_bvh
    from ..io.capture import CaptureWriter
    t_start = time.monotonic()
    p = _preset(preset)
    seed = _seed(seed)
    report = progress or (lambda stage, done, total: None)
    if isinstance(bvh_files, (str, Path)):
        bvh_files = [bvh_files]
    CaptureWriter.check_target(out_dir, bvh_files or (), overwrite=overwrite)
    report("prepare", 0, 3)
    character = build_character(p, seed)
    report("prepare", 1, 3)
    if bvh_files:
        seqs = bvh_motions(list(bvh_files), p, character.skeleton)
        source_kind = "bvh"
    else:
        seqs = make_motions(p, seed, character.skeleton)
        source_kind = "procedural"
    report("prepare", 2, 3)
    total = sum(s.motion.num_frames for s in seqs)
    mesh = character.mesh
    extra = {"source": {
        "generator": "deep4d-synth",
        "preset": p.name,
        "seed": seed,
        "motion": source_kind,
        "bvh": {s.name: f"bvh/{s.name}.bvh" for s in seqs},
        "parts": character.part_ranges(),
        "cloth_parts": [pt.name for pt in mesh.parts if pt.kind == "cloth"],
    }}
    if bvh_files:
        extra["source"]["bvh_inputs"] = [Path(b).name for b in bvh_files]
    size = p.texture_size
    done = 0
    with CaptureWriter(out_dir, fps=FPS, joints=rig.JOINTS, parents=rig.PARENTS, faces=mesh.faces, uv=mesh.uv,
                       texture_size=(size, size), overwrite=overwrite, extra=extra,
                       inputs=bvh_files or ()) as writer:
        bvh_dir = Path(writer.extra_dir) / "bvh"
        bvh_dir.mkdir(parents=True, exist_ok=True)
        for s in seqs:
            write_bvh(bvh_dir / f"{s.name}.bvh", character.skeleton, s.motion)
        report("prepare", 3, 3)
        for s in seqs:
            out = writer.add_sequence(s.name, s.motion.num_frames, with_rotations=True)
            for t, (verts, joints, rots, tex) in enumerate(simulate_sequence(character, s)):
                out.write_frame(t, vertices=verts, joints=joints, texture=tex, rotations=rots)
                done += 1
                report("synthesize", done, total)
    return {
        "path": str(Path(out_dir).absolute()),
        "preset": p.name,
        "seed": seed,
        "motion": source_kind,
        "sequences": [{"name": s.name, "frames": s.motion.num_frames} for s in seqs],
        "frames": total,
        "vertices": int(len(mesh.vertices)),
        "faces": int(len(mesh.faces)),
        "joints": len(rig.JOINTS),
        "texture_size": [size, size],
        "seconds": round(time.monotonic() - t_start, 2),
    }
