"""Fault corpus, issue 23 items 6 (drive_from_armature) and 9 (float properties) in Blender.

* ``drive_from_armature(frame_offset=2**31-1)`` raised a traceback after the new latents were stored, while
  ``mocap_armature`` and ``mocap_version`` kept their old values; now refused before anything is stored, the
  previous drive exactly as it was.
* A NaN speed passed ``self.speed > 0`` (false for NaN) and was stored; every float property or argument is
  now checked "finite and in range" (``operators.common.float_problem``), and the Status names the scene frame
  the user typed, not the performance frame.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from _support import activate, cli, import_bvh


MOCAP_KEYS = ("deep4d_mocap_latents", "deep4d_mocap_root_position", "deep4d_mocap_root_rotation",
              "deep4d_mocap_distance", "deep4d_mocap_nearest")
MOCAP_SETTINGS = ("mocap_armature", "mocap_frame_start", "mocap_model_digest", "mocap_preset", "mocap_in_place",
                  "mocap_live", "mocap_version", "mocap_dropped", "playback")


def drive_state(obj) -> dict:
    out = {k: np.array(obj[k]).tobytes() for k in MOCAP_KEYS if k in obj}
    out.update({k: getattr(obj.deep4d, k) for k in MOCAP_SETTINGS})
    return out


@pytest.mark.parametrize("offset", [2 ** 31 - 1, -2 ** 31, 1048574])
def test_a_frame_offset_past_blenders_frames_is_refused_and_the_previous_drive_kept(blender, character,
                                                                                   tiny_capture, offset):
    import bpy
    obj = character
    import_bvh(tiny_capture / "bvh" / "walk.bvh", "Walk")
    import_bvh(tiny_capture / "bvh" / "wave.bvh", "Wave")
    activate(obj)
    assert bpy.ops.deep4d.drive_from_armature(armature="Walk", preset='CANONICAL') == {'FINISHED'}
    before = drive_state(obj)
    first = 1 + offset
    with pytest.raises(RuntimeError) as e:
        bpy.ops.deep4d.drive_from_armature(armature="Wave", preset='CANONICAL', frame_offset=offset)
    assert str(e.value).strip() == f"Error: frame offset {offset}: the first driven frame {first} is outside " \
                                   "Blender's frames (-1048574 to 1048574)"
    assert drive_state(obj) == before


@pytest.mark.parametrize("speed, shown", [(math.nan, "nan"), (math.inf, "3.4028234663852886e+38"), (101.0, "101.0")])
def test_add_motion_request_refuses_a_speed_that_is_not_finite_or_past_100(blender, character, speed, shown):
    """Blender stores inf as FLT_MAX (finite, so the range catches it) and -inf as 0 (min=0: as captured)."""
    import bpy
    obj = character
    with pytest.raises(RuntimeError) as e:
        bpy.ops.deep4d.add_motion_request(frame=5, motion="wave", speed=speed)
    got = str(e.value).strip()
    assert got == f"Error: {obj.name}: frame 5: the speed (m/s; 0: as captured) must be a finite number from 0 " \
                  f"to 100, got {shown}", got
    assert len(obj.deep4d.motion_requests) == 0


@pytest.fixture
def graph_character(character, tiny_model, tmp_path):
    import bpy
    g = tmp_path / "g.json"
    r = cli("graph", tiny_model, g, timeout=300)
    assert r.returncode == 0, r.stderr
    blender_pkg = __import__("sys").modules["deep4d"]
    blender_pkg.operators.graph_ops.store_graph(character, g)
    character.deep4d.frame_start = 11
    character.deep4d.playback = 'GRAPH'
    bpy.context.scene.frame_set(12)
    assert character.deep4d.status == "", character.deep4d.status
    return character


def test_a_nan_speed_set_by_a_script_is_a_status_naming_the_scene_frame(blender, graph_character):
    import bpy
    obj = graph_character
    item = obj.deep4d.motion_requests.add()
    item.frame, item.motion, item.speed = 30, "wave", math.nan
    bpy.context.scene.frame_set(13)
    assert obj.deep4d.status == "motion request at frame 30 (wave): the speed must be a finite number from 0 to 100 " \
                                "(m/s; 0: as captured), got nan"


def test_a_valid_request_is_never_played_half_filled(blender, graph_character, capfd):
    """Item 13: adding a valid request printed "motion request at frame 1 (no motion): not a motion of the
    graph" first (the new entry was played after its frame was set, before its motion); now nothing but the
    request's own line, and the Status stays empty."""
    import bpy
    obj = graph_character
    capfd.readouterr()
    assert bpy.ops.deep4d.add_motion_request(frame=30, motion="wave") == {'FINISHED'}
    assert bpy.ops.deep4d.request_motion_now(motion="walk") == {'FINISHED'}
    out, err = capfd.readouterr()
    assert "not a motion of the graph" not in out + err and "no motion" not in out + err, out + err
    assert obj.deep4d.status == ""
    assert [(r.frame, r.motion) for r in obj.deep4d.motion_requests] == [(13, "walk"), (30, "wave")]


def test_a_request_past_the_performance_names_scene_frames(blender, graph_character):
    from deep4d_addon.core.errors import Deep4DError
    from deep4d_addon.motiongraph import graph as mg, plan
    g = mg.MotionGraph.from_dict(graph_character["deep4d_graph"].to_dict())
    with pytest.raises(Deep4DError) as e:
        plan.check_requests(g, [plan.Request(50, "wave")], 20, shown_offset=11)
    assert str(e.value) == "request 1 (frame 61: wave): the frame lies outside the performance's frames 11-30"
    with pytest.raises(Deep4DError) as e:
        plan.check_requests(g, [plan.Request(5, "wave", math.nan)], 20, shown_offset=11)
    assert str(e.value) == "request 1 (frame 16: wave at nan m/s): the speed must be a positive finite number, " \
                           "got nan"


@pytest.mark.parametrize("prop, label", [("graph_alpha", "Duration Weight"), ("graph_theta", "Shape vs Appearance"),
                                         ("graph_b_min", "Blend Min (seconds)"), ("graph_b_max",
                                                                                  "Blend Max (seconds)")])
def test_build_motion_graph_refuses_nan_settings_before_starting(blender, character, prop, label):
    import bpy
    obj = character
    setattr(obj.deep4d, prop, math.nan)
    if not math.isnan(getattr(obj.deep4d, prop)):
        pytest.skip(f"Blender clamps a NaN {prop}")
    with pytest.raises(RuntimeError) as e:
        bpy.ops.deep4d.build_motion_graph(force=True)
    assert str(e.value).strip().startswith(f"Error: {obj.name}: {label} must be a finite number "), str(e.value)
    assert str(e.value).strip().endswith(", got nan"), str(e.value)
    assert "deep4d_graph" not in obj


def test_a_nan_stay_near_captured_is_a_status(blender, character, tiny_capture):
    import bpy
    obj = character
    import_bvh(tiny_capture / "bvh" / "walk.bvh", "Walk")
    activate(obj)
    assert bpy.ops.deep4d.drive_from_armature(armature="Walk", preset='CANONICAL') == {'FINISHED'}
    obj.deep4d.mocap_learnt_space = math.nan
    if not math.isnan(obj.deep4d.mocap_learnt_space):
        pytest.skip("Blender clamps a NaN Stay Near Captured")
    obj.deep4d.mocap_version += 1
    bpy.context.scene.frame_set(7)
    assert obj.deep4d.status == "Stay Near Captured must be a finite number from 0 to 1, got nan"
