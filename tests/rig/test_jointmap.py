"""Joint maps (deep4d_addon.rig.jointmap): presets, preset files and what a map leaves unmapped (issue 11)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from _support import cli
from deep4d_addon.io import bvh, bvh_write
from deep4d_addon.rig import jointmap
from deep4d_addon.rig import retarget as rt
from deep4d_addon.core.errors import Deep4DError
from deep4d_addon.rig.skeleton import Skeleton

CANON = list(rt.CANONICAL_JOINTS)
# A studio rig's names (Unreal-like): the preset file is the only way to drive from it.
STUDIO = {"Hips": "pelvis", "Spine": "spine_01", "Spine1": "spine_02", "Spine2": "spine_03", "Neck": "neck_01",
          "Head": "head", "LeftShoulder": "clavicle_l", "LeftArm": "upperarm_l", "LeftForeArm": "lowerarm_l",
          "LeftHand": "hand_l", "RightShoulder": "clavicle_r", "RightArm": "upperarm_r",
          "RightForeArm": "lowerarm_r", "RightHand": "hand_r", "LeftUpLeg": "thigh_l", "LeftLeg": "calf_l",
          "LeftFoot": "foot_l", "LeftToeBase": "ball_l", "RightUpLeg": "thigh_r", "RightLeg": "calf_r",
          "RightFoot": "foot_r", "RightToeBase": "ball_r"}


def renamed(skel: Skeleton, names: dict) -> Skeleton:
    return Skeleton([names.get(n, n) for n in skel.names], list(skel.parents), skel.offsets, dict(skel.end_sites))


def write(path, data):
    path.write_text(json.dumps(data) if not isinstance(data, str) else data, encoding="utf-8")
    return path


# -- presets ---------------------------------------------------------------------------------------------

def test_a_mixamo_prefixed_skeleton_resolves_under_mixamo_and_auto():
    names = ["mixamorig7:" + c for c in CANON] + ["mixamorig7:HeadTop_End"]
    for preset in ("mixamo", "auto", "canonical"):
        m = jointmap.resolve(names, preset)
        assert m == {c: "mixamorig7:" + c for c in CANON}, preset
    assert jointmap.detect(names)[0] == "canonical"


def test_each_convention_resolves_its_own_names():
    for key, conv in rt.JOINT_MAPS.items():
        names = [alts[0] for alts in conv.values()]
        m = jointmap.resolve(names, key)
        assert m == {c: alts[0] for c, alts in conv.items()}, key
        assert jointmap.detect(names) == (key, m) or key == "cmu_motionbuilder"   # MB names are Mixamo's too


def test_unknown_preset_names_the_choices():
    with pytest.raises(Deep4DError, match=r"joint map 'klingon' unknown \(auto, mixamo, canonical, .*\.json"):
        jointmap.resolve(CANON, "klingon")


def test_required_unmapped_joints_are_all_named():
    m = {c: c for c in CANON if c not in ("Head", "LeftHand", "RightFoot", "Spine1")}
    with pytest.raises(Deep4DError) as e:
        jointmap.resolve(CANON, m, source_name="clip.bvh")
    msg = str(e.value)
    assert msg.startswith("clip.bvh: cannot retarget, the custom map lacks required joints Head, LeftHand, "
                          "RightFoot"), msg
    assert "Spine1" not in msg                              # optional: it is interpolated, not an error
    # A preset whose convention the skeleton half follows: named as well.
    names = [n for n in CANON if n not in ("LeftForeArm", "RightForeArm")]
    with pytest.raises(Deep4DError, match="the mixamo preset lacks required joints LeftForeArm, RightForeArm"):
        jointmap.resolve(names, "mixamo")
    # Names the skeleton does not have.
    with pytest.raises(Deep4DError, match=r"names joints it does not have: Head -> Kopf"):
        jointmap.resolve(CANON, dict({c: c for c in CANON}, Head="Kopf"))
    with pytest.raises(Deep4DError, match="'Tail' is not a canonical joint"):
        jointmap.resolve(CANON, {"Tail": "Hips"})


def test_unmapped_optional_joints_say_what_they_get():
    m = {c: c for c in CANON if c not in ("Spine1", "LeftShoulder", "RightToeBase", "Neck")}
    d = jointmap.describe(m, CANON + ["LeftEye", "Prop"])
    assert d["required"] == []
    assert d["optional"] == {"Spine1": "interpolated between Spine and Spine2",
                             "Neck": "interpolated between Spine2 and Head",
                             "LeftShoulder": "interpolated between Spine2 and LeftArm",
                             "RightToeBase": "from the end site of RightFoot, else follows it"}
    assert d["capture_extra"] == ["LeftEye", "Prop"]       # capture joints outside the canonical set
    assert jointmap.unmapped({c: "" for c in CANON})[0] == sorted(rt.ESSENTIAL_JOINTS, key=CANON.index)


# -- preset files ----------------------------------------------------------------------------------------

def test_a_preset_file_round_trips(tmp_path):
    path = tmp_path / "studio.json"
    jointmap.write_preset(path, STUDIO, name="Studio rig", source="UE5 mannequin")
    data = json.loads(path.read_text())
    assert data["format"] == "deep4d-joint-map" and data["version"] == 1
    assert data["name"] == "Studio rig" and data["source"] == "UE5 mannequin"
    assert list(data["joints"]) == CANON                     # canonical order, as a person reads it
    p = jointmap.read_preset(path)
    assert (p.name, p.source, p.joints, p.version) == ("Studio rig", "UE5 mannequin", STUDIO, 1)
    assert not list(tmp_path.glob(".*.tmp"))                 # written through a temporary file and a rename
    # Resolved against a skeleton with those names, by path.
    names = list(STUDIO.values()) + ["root", "ik_hand_gun"]
    assert jointmap.resolve(names, str(path)) == STUDIO
    # Optional joints left out of the file stay unmapped; empty names are dropped.
    part = {c: n for c, n in STUDIO.items() if c not in ("Spine1", "LeftToeBase")}
    jointmap.write_preset(tmp_path / "part.json", dict(part, Neck=""))
    p = jointmap.read_preset(tmp_path / "part.json")
    assert p.name == "part" and p.source is None and p.joints == {c: n for c, n in part.items() if c != "Neck"}


def test_writing_never_replaces_a_file_unless_asked(tmp_path):
    path = write(tmp_path / "mine.json", "precious")
    with pytest.raises(Deep4DError, match=r"mine.json: exists and is not a joint map preset written by Deep4D; "
                                         r"give another name or ask to overwrite it$"):
        jointmap.write_preset(path, STUDIO)
    assert path.read_text() == "precious"
    jointmap.write_preset(path, STUDIO, overwrite=True)
    assert jointmap.read_preset(path).joints == STUDIO
    with pytest.raises(Deep4DError, match=r"nowhere: folder not found \(for the joint map preset\)$"):
        jointmap.write_preset(tmp_path / "nowhere" / "x.json", STUDIO)
    with pytest.raises(Deep4DError, match=r"field 'joints.Tail'"):
        jointmap.write_preset(tmp_path / "bad.json", {"Tail": "x"})
    assert not (tmp_path / "bad.json").exists()


GOOD = {"format": "deep4d-joint-map", "version": 1, "name": "x", "joints": {"Hips": "pelvis"}}


@pytest.mark.parametrize("content, says", [
    ("{not json", r"unreadable JSON \(line 1, column 2"),
    ("[1, 2]", r"not a joint map preset \(the JSON is a list"),
    (dict(GOOD, format="deep4d-capture"), r"field 'format' is 'deep4d-capture', not 'deep4d-joint-map'"),
    ({k: v for k, v in GOOD.items() if k != "format"}, r"field 'format' is None"),
    (dict(GOOD, version=2), r"field 'version' is 2, newer than this Deep4D reads \(1\)"),
    (dict(GOOD, version="1"), r"field 'version' must be a whole number"),
    (dict(GOOD, joints={"Hips": "pelvis", "Tail": "tail_01"}), r"field 'joints.Tail': 'Tail' is not a canonical"),
    (dict(GOOD, joints={"Hips": 3}), r"field 'joints.Hips' must be a joint name \(a string\), not int 3"),
    (dict(GOOD, joints={"Hips": None}), r"field 'joints.Hips' must be a joint name"),
    (dict(GOOD, joints=["Hips"]), r"field 'joints' must be an object"),
    ({k: v for k, v in GOOD.items() if k != "joints"}, r"field 'joints' is missing"),
    (dict(GOOD, name=7), r"field 'name' must be a string"),
    (dict(GOOD, source=["a"]), r"field 'source' must be a string"),
])
def test_a_bad_preset_file_is_refused_naming_the_file_and_the_field(tmp_path, content, says):
    path = write(tmp_path / "bad_preset.json", content)
    with pytest.raises(Deep4DError, match=says) as e:
        jointmap.read_preset(path)
    assert str(e.value).startswith(str(path)), str(e.value)
    with pytest.raises(Deep4DError, match=says):           # and through resolve, by path
        jointmap.resolve(CANON, str(path))


def test_a_missing_preset_file_is_named(tmp_path):
    with pytest.raises(Deep4DError, match=r"nothere.json: missing \(joint map preset\)"):
        jointmap.resolve(CANON, str(tmp_path / "nothere.json"))


# -- in the retarget and the drive -----------------------------------------------------------------------

def test_a_custom_map_retargets_like_the_equivalent_preset(tiny_capture):
    """The tiny walk with its joints renamed to a studio rig, driven through the preset file, is the same
    motion as the original driven by its canonical names."""
    skel, motion, _ = bvh.load_bvh(tiny_capture / "bvh" / "walk.bvh")
    target = skel
    want = rt.retarget_motion(target, skel, motion, jointmap.resolve(skel.names, "canonical"))
    studio = renamed(skel, STUDIO)
    got = rt.retarget_motion(target, studio, motion, jointmap.resolve(studio.names, STUDIO))
    np.testing.assert_allclose(got.local_rotations, want.local_rotations, atol=1e-12)
    np.testing.assert_allclose(got.root_positions, want.root_positions, atol=1e-12)


def _prefixed_bvh(tiny_capture, tmp_path, names, stem):
    skel, motion, _ = bvh.load_bvh(tiny_capture / "bvh" / "walk.bvh")
    path = tmp_path / f"{stem}.bvh"
    bvh_write.write_bvh(path, renamed(skel, names), motion)
    return path


def test_drive_with_a_preset_file_or_mixamo_gives_the_presets_codes(tiny_capture, tiny_model, tmp_path):
    from deep4d_addon.mocap import drive
    want = drive.drive(tiny_model, tiny_capture / "bvh" / "walk.bvh", joint_map="canonical")
    # CUSTOM: a studio rig's names and the preset file that maps them (the engine and the CLI).
    studio_bvh = _prefixed_bvh(tiny_capture, tmp_path, STUDIO, "studio")
    preset = jointmap.write_preset(tmp_path / "studio_map.json", STUDIO, name="studio")
    got = drive.drive(tiny_model, studio_bvh, joint_map=str(preset))
    np.testing.assert_allclose(got["codes"], want["codes"], atol=1e-5)
    got = drive.drive(tiny_model, studio_bvh, joint_map=STUDIO)           # the same map as a dict
    np.testing.assert_allclose(got["codes"], want["codes"], atol=1e-5)
    r = cli("drive", tiny_model, studio_bvh, tmp_path / "studio.npy", "--map", preset)
    assert r.returncode == 0, r.stderr
    np.testing.assert_allclose(np.load(tmp_path / "studio.npy"), want["codes"], atol=1e-5)
    # Mixamo: the canonical names behind a namespace prefix.
    mixamo_bvh = _prefixed_bvh(tiny_capture, tmp_path, {c: "mixamorig:" + c for c in CANON}, "mixamo")
    for m in ("mixamo", "auto"):
        got = drive.drive(tiny_model, mixamo_bvh, joint_map=m)
        np.testing.assert_allclose(got["codes"], want["codes"], atol=1e-5)
    # The studio rig without a map: nothing matches; a map lacking required joints names them; nothing written.
    r = cli("drive", tiny_model, studio_bvh, tmp_path / "none.npy")
    assert r.returncode == 2 and "cannot retarget, no joint found for Hips" in r.stderr
    lacking = jointmap.write_preset(tmp_path / "lacking.json",
                                    {c: n for c, n in STUDIO.items() if c not in ("Head", "RightHand")})
    r = cli("drive", tiny_model, studio_bvh, tmp_path / "none.npy", "--map", lacking)
    assert r.returncode == 2 and "the preset file lacking.json lacks required joints Head, RightHand" in r.stderr
    r = cli("drive", tiny_model, studio_bvh, tmp_path / "none.npy", "--map", tmp_path / "absent.json")
    assert r.returncode == 2 and "absent.json: missing (joint map preset)" in r.stderr
    assert not (tmp_path / "none.npy").exists()
