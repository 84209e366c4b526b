"""Export of any performance (issue 26): a captured sequence, a planned track or a mocap drive of a trained
model, as Alembic (with point velocities) or USD by Blender's own exporters, with the texture as an image
sequence beside it.

:func:`export_performance` is the ``export`` command; :mod:`.performance` says what is decoded, :mod:`.cache`
how it is written (the file layout, the output rule, the child process).  Blender's *Export Performance*
operator collects the frames as the viewer shows them and calls :func:`.cache.write_export` itself.
"""
from __future__ import annotations

from ..core.errors import Deep4DError
from . import cache, performance


def export_performance(model_dir, out, *, sequence: str | None = None, track=None, roots=None, bvh=None,
                       joint_map: str = "auto", frames=None, texture: bool = True, texture_size=None,
                       capture=None, start: int = 1, blender_binary: str | None = None, overwrite: bool = False,
                       progress=None) -> dict:
    """Export one performance of the model in ``model_dir`` to ``out`` (.abc, .usd, .usdc, .usda): exactly
    one of ``sequence`` (a captured sequence), ``track`` (+ ``roots``: a latent track file of ``animate`` or
    ``drive``) or ``bvh`` (a mocap clip driven now); ``frames`` (a, b) its frames a .. b-1; ``start`` the scene
    frame of its first frame.  Outputs are checked before any work; nothing partial is left on failure."""
    given = [k for k, v in (("--sequence", sequence), ("--track", track), ("--bvh", bvh)) if v]
    if len(given) != 1:
        raise Deep4DError("export: give one performance: --sequence NAME, --track TRACK.npy or "
                                      f"--bvh FILE.bvh{' (not ' + ' and '.join(given) + ')' if given else ''}")
    if roots and not track:
        raise Deep4DError("export: --roots goes with --track (the root track of that latent track)")
    cache.export_format(out)
    inputs = [p for p in (track, roots, bvh) if p]
    model = performance.open_model(model_dir)
    cap = performance.capture_path(model, capture)
    size = performance.texture_size(model, texture_size) if texture else None
    checked = cache.check_outputs(out, texture=size is not None, input_files=inputs,
                                  input_folders=[model_dir, cap], overwrite=overwrite)
    faces, uv = performance.topology(model, cap)
    if sequence:
        perf = performance.captured(model, sequence)
    elif track:
        perf = performance.track_file(model, track, roots)
    else:
        perf = performance.mocap(model, bvh, joint_map=joint_map, progress=progress)
    if frames is not None and frames[1] is None:
        frames = (frames[0], perf.frames)
    perf = perf.window(frames)
    vertices = performance.world_vertices(model, perf, progress=progress)
    textures = performance.texture_frames(model, perf, size) if size is not None else None
    result = cache.write_export(vertices, faces, uv, out, fps=perf.fps, start=start, name=f"Deep4D_{perf.name}",
                                textures=textures, blender_binary=blender_binary, checked=checked,
                                progress=progress)
    return {**result, "performance": perf.name, "kind": perf.kind, "model": str(model.path),
            "first_frame": frames[0] if frames else 0}
