"""Joint maps: which joint of a mocap skeleton drives which canonical joint of the capture (issue 11).

A joint map is a dict ``canonical joint -> source joint name`` (the canonical joints are
:data:`deep4d_addon.rig.retarget.CANONICAL_JOINTS`, the synthetic character's; Mixamo uses the same names).

* :func:`resolve` - a map for a source skeleton's joint names from a preset name (``"auto"``: the naming
  convention that fits best; ``"mixamo"``; a key of :data:`deep4d_addon.rig.retarget.JOINT_MAPS`), a preset file
  (``*.json``) or an explicit dict; source names match exactly, else ignoring case and any namespace prefix
  ending in ``:`` or ``|`` (``mixamorig7:LeftArm``).
* :func:`unmapped` / :func:`check_required` / :func:`describe` - what a map leaves out: the required joints
  (:data:`deep4d_addon.rig.retarget.ESSENTIAL_JOINTS`; a map without one of them is refused, naming all of them)
  and the optional ones, with what they get (interpolated between their mapped neighbours, or following their
  parent); and which *capture* joints are outside the canonical set (they keep an identity local rotation and
  follow their parent).
* :func:`write_preset` / :func:`read_preset` - the preset file, so a studio reuses a mapping::

      {"format": "deep4d-joint-map", "version": 1, "name": "studio rig", "source": "optional note",
       "joints": {"Hips": "pelvis", "LeftArm": "upperarm_l", ...}}

  written atomically and never over an existing file unless asked; read with errors that name the file and
  the field.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..core.errors import Deep4DError

__all__ = ["FORMAT", "VERSION", "PRESETS", "Preset", "normal_name", "match_preset", "detect", "resolve",
           "unmapped", "check_required", "fate", "extra_target_joints", "describe", "read_preset",
           "write_preset", "is_preset_file"]

# -- the canonical skeleton and the naming conventions (retarget.py retargets onto it) ----------------------

CANONICAL_JOINTS = [
    "Hips", "Spine", "Spine1", "Spine2", "Neck", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand",
    "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
]
_PARENT_NAMES = {
    "Hips": None, "Spine": "Hips", "Spine1": "Spine", "Spine2": "Spine1", "Neck": "Spine2", "Head": "Neck",
    "LeftShoulder": "Spine2", "LeftArm": "LeftShoulder", "LeftForeArm": "LeftArm", "LeftHand": "LeftForeArm",
    "RightShoulder": "Spine2", "RightArm": "RightShoulder", "RightForeArm": "RightArm",
    "RightHand": "RightForeArm",
    "LeftUpLeg": "Hips", "LeftLeg": "LeftUpLeg", "LeftFoot": "LeftLeg", "LeftToeBase": "LeftFoot",
    "RightUpLeg": "Hips", "RightLeg": "RightUpLeg", "RightFoot": "RightLeg", "RightToeBase": "RightFoot",
}
# Parent index of each canonical joint (-1 for Hips), in the form Skeleton.parents takes.
CANONICAL_PARENTS = [-1 if _PARENT_NAMES[n] is None else CANONICAL_JOINTS.index(_PARENT_NAMES[n])
                     for n in CANONICAL_JOINTS]

# The joint each canonical joint's bone points at; leaves have none.
_NEXT = {
    "Hips": "Spine", "Spine": "Spine1", "Spine1": "Spine2", "Spine2": "Neck", "Neck": "Head",
    "LeftShoulder": "LeftArm", "LeftArm": "LeftForeArm", "LeftForeArm": "LeftHand",
    "RightShoulder": "RightArm", "RightArm": "RightForeArm", "RightForeArm": "RightHand",
    "LeftUpLeg": "LeftLeg", "LeftLeg": "LeftFoot", "LeftFoot": "LeftToeBase",
    "RightUpLeg": "RightLeg", "RightLeg": "RightFoot", "RightFoot": "RightToeBase",
}

# (joint, joint its bone points at): the bones whose directions retargeting matches.  The links from the
# hips to the thighs and from the chest to the clavicles are not among them: they follow the hips and chest.
BONES = list(_NEXT.items())

ESSENTIAL_JOINTS = ["Hips", "Head",
                    "LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot",
                    "LeftArm", "LeftForeArm", "LeftHand", "RightArm", "RightForeArm", "RightHand"]


def _sides(left: dict) -> dict:
    """A name map from its left-side and centre entries: the right side mirrors the left."""
    out = dict(left)
    for c, names in left.items():
        if c.startswith("Left"):
            out["Right" + c[4:]] = tuple(_mirror(n) for n in names)
    return out


def _mirror(name: str) -> str:
    for a, b in (("Left", "Right"), ("left", "right"), ("_L_", "_R_")):
        if a in name:
            return name.replace(a, b)
    if name[0] == "l" and name[1].isupper():            # DAZ: lShldr -> rShldr
        return "r" + name[1:]
    raise ValueError(name)


# canonical joint -> source joint name(s), first present wins.  Matching ignores case and any namespace
# prefix ending in ':' or '|' (``mixamorig7:Hips``).
JOINT_MAPS: dict[str, dict[str, tuple[str, ...]]] = {
    # The canonical names themselves; Mixamo rigs use the same names.
    "canonical": {c: (c,) for c in CANONICAL_JOINTS},
    # CMU, cgspeed MotionBuilder-friendly release.  Shoulders branch from Spine1 (the canonical Spine2); its
    # Neck joint sits on Spine1, so the canonical Neck is Neck1.  The canonical Spine1 is interpolated.
    "cmu_motionbuilder": _sides({
        "Hips": ("Hips",), "Spine": ("Spine",), "Spine2": ("Spine1",), "Neck": ("Neck1",), "Head": ("Head",),
        "LeftShoulder": ("LeftShoulder",), "LeftArm": ("LeftArm",), "LeftForeArm": ("LeftForeArm",),
        "LeftHand": ("LeftHand",), "LeftUpLeg": ("LeftUpLeg",), "LeftLeg": ("LeftLeg",),
        "LeftFoot": ("LeftFoot",), "LeftToeBase": ("LeftToeBase",),
    }),
    # CMU, cgspeed 3dsMax-friendly release: here LeftShoulder is the upper arm and LeftCollar the clavicle.
    "cmu_3dsmax": _sides({
        "Hips": ("Hips",), "Spine": ("Chest",), "Spine2": ("Chest2",), "Neck": ("Neck",), "Head": ("Head",),
        "LeftShoulder": ("LeftCollar",), "LeftArm": ("LeftShoulder",), "LeftForeArm": ("LeftElbow",),
        "LeftHand": ("LeftWrist",), "LeftUpLeg": ("LeftHip",), "LeftLeg": ("LeftKnee",),
        "LeftFoot": ("LeftAnkle",), "LeftToeBase": ("LeftToe",),
    }),
    # DAZ / Poser (and the cgspeed Daz-friendly release); Genesis 3/8 names as alternatives.
    "daz": _sides({
        "Hips": ("hip",), "Spine": ("abdomen", "abdomenLower"), "Spine1": ("abdomen2", "abdomenUpper"),
        "Spine2": ("chest", "chestUpper"), "Neck": ("neck", "neckLower"), "Head": ("head",),
        "LeftShoulder": ("lCollar",), "LeftArm": ("lShldr", "lShldrBend"),
        "LeftForeArm": ("lForeArm", "lForearmBend"), "LeftHand": ("lHand",),
        "LeftUpLeg": ("lThigh", "lThighBend"), "LeftLeg": ("lShin",), "LeftFoot": ("lFoot",),
        "LeftToeBase": ("lToe",),
    }),
    # Reallusion Character Creator / iClone (CC3, CC4).  The rig's root RL_BoneRoot is not mapped.
    "reallusion_cc": _sides({
        "Hips": ("CC_Base_Hip",), "Spine": ("CC_Base_Waist",), "Spine1": ("CC_Base_Spine01",),
        "Spine2": ("CC_Base_Spine02",), "Neck": ("CC_Base_NeckTwist01",), "Head": ("CC_Base_Head",),
        "LeftShoulder": ("CC_Base_L_Clavicle",), "LeftArm": ("CC_Base_L_Upperarm",),
        "LeftForeArm": ("CC_Base_L_Forearm",), "LeftHand": ("CC_Base_L_Hand",),
        "LeftUpLeg": ("CC_Base_L_Thigh",), "LeftLeg": ("CC_Base_L_Calf",), "LeftFoot": ("CC_Base_L_Foot",),
        "LeftToeBase": ("CC_Base_L_ToeBase",),
    }),
}


FORMAT = "deep4d-joint-map"
VERSION = 1
# Preset names a caller may give: "auto", "mixamo" (the canonical names, with or without a namespace prefix
# such as ``mixamorig:``) and the conventions of retarget.JOINT_MAPS.
PRESETS = ("auto", "mixamo", *JOINT_MAPS)
_ALIASES = {"mixamo": "canonical"}


def normal_name(name: str) -> str:
    """Case-folded name without a namespace prefix (``mixamorig7:LeftArm`` -> ``leftarm``)."""
    return name.replace("|", ":").rsplit(":", 1)[-1].strip().lower()


def _lookup(names) -> dict[str, str]:
    out: dict[str, str] = {}
    for n in names:
        out.setdefault(normal_name(n), n)
    return out


def _find(name: str, names: list, lookup: dict) -> str | None:
    """The source joint ``name`` stands for: itself when present, else the one that matches it loosely."""
    if name in names:
        return name
    return lookup.get(normal_name(name))


def match_preset(names, preset: str) -> dict[str, str]:
    """Canonical joint -> source joint for the joints of ``names`` that the convention ``preset`` (a key of
    JOINT_MAPS, or "mixamo") names; possibly incomplete."""
    key = _ALIASES.get(preset, preset)
    if key not in JOINT_MAPS:
        raise Deep4DError(f"joint map {preset!r} unknown ({', '.join(PRESETS)}, or a preset file *.json)")
    names = list(names)
    lookup = _lookup(names)
    found = {}
    for c, alts in JOINT_MAPS[key].items():
        hit = next((h for h in (_find(a, names, lookup) for a in alts) if h is not None), None)
        if hit is not None:
            found[c] = hit
    return found


def detect(names) -> tuple[str, dict[str, str]]:
    """The convention that fits ``names`` best and its (possibly incomplete) map.  A convention scores the
    joints it finds minus those it misses, as :func:`deep4d_addon.rig.retarget.detect_joint_map` does."""
    best_key, best, best_score = None, {}, None
    for key, conv in JOINT_MAPS.items():
        found = match_preset(names, key)
        score = 2 * len(found) - len(conv)
        if best_score is None or score > best_score:
            best_key, best, best_score = key, found, score
    return best_key, best


def is_preset_file(preset: str) -> bool:
    """Whether a ``--map`` value names a preset file rather than a preset (it ends in .json)."""
    return isinstance(preset, str) and preset.lower().endswith(".json")


def resolve(names, joint_map, *, source_name: str = "skeleton", require: bool = True) -> dict[str, str]:
    """The map of a source skeleton with joint names ``names``: canonical joint -> one of ``names``.

    ``joint_map`` is a preset name (:data:`PRESETS`), a preset file path (``*.json``, :func:`read_preset`) or a
    dict canonical -> source name (empty names count as unmapped).  A name the skeleton does not have is an
    error naming it; with ``require`` a map that leaves a required joint unmapped is an error naming them all
    (:func:`check_required`).
    """
    names = list(names)
    label = None
    if isinstance(joint_map, (str, Path)) and (isinstance(joint_map, Path) or is_preset_file(joint_map)):
        p = read_preset(joint_map)
        label = f"preset file {Path(joint_map).name}"
        joint_map = p.joints
    if isinstance(joint_map, str):
        if joint_map == "auto":
            key, out = detect(names)
            label = f"automatic ({key} names)"
        else:
            out = match_preset(names, joint_map)
            label = f"{joint_map} preset"
            if not out:
                raise Deep4DError(f"{source_name}: none of its joints has a {_ALIASES.get(joint_map, joint_map)} "
                                  f"name (its joints include {', '.join(names[:6])})")
    elif isinstance(joint_map, dict):
        lookup = _lookup(names)
        out, wrong = {}, []
        for c, n in joint_map.items():
            if c not in _PARENT_NAMES:
                raise Deep4DError(f"joint map: {c!r} is not a canonical joint ({', '.join(CANONICAL_JOINTS)})")
            if not isinstance(n, str):
                raise Deep4DError(f"joint map: the source joint of {c} is a {type(n).__name__}, not a name")
            if not n.strip():
                continue
            hit = _find(n, names, lookup)
            if hit is None:
                wrong.append(f"{c} -> {n}")
            else:
                out[c] = hit
        if wrong:
            raise Deep4DError(f"{source_name}: the joint map ({label or 'custom'}) names joints it does not have: "
                              f"{', '.join(wrong)} (its joints include {', '.join(names[:6])})")
        label = label or "custom map"
    else:
        raise Deep4DError(f"joint map: give a preset name ({', '.join(PRESETS)}), a preset file or a dict, not "
                          f"a {type(joint_map).__name__}")
    if require:
        check_required(out, source_name=source_name, what=label)
    return out


def unmapped(joint_map: dict) -> tuple[list[str], list[str]]:
    """(required, optional): the canonical joints ``joint_map`` leaves unmapped, in canonical order."""
    mapped = {c for c, n in joint_map.items() if n}
    required = [c for c in ESSENTIAL_JOINTS if c not in mapped]
    required.sort(key=CANONICAL_JOINTS.index)
    optional = [c for c in CANONICAL_JOINTS if c not in mapped and c not in ESSENTIAL_JOINTS]
    return required, optional


def check_required(joint_map: dict, *, source_name: str = "skeleton", what: str = "joint map") -> None:
    """Refuse a map that leaves required joints unmapped, naming every one of them."""
    required, _ = unmapped(joint_map)
    if required:
        raise Deep4DError(f"{source_name}: cannot retarget, the {what} lacks required joint"
                          f"{'s' if len(required) > 1 else ''} {', '.join(required)} (map "
                          f"{'them' if len(required) > 1 else 'it'} to a source joint)")


def fate(joint: str, joint_map: dict) -> str:
    """What an unmapped optional canonical joint gets in the retarget (see the retarget module docstring)."""
    mapped = {c for c, n in joint_map.items() if n}
    a = _PARENT_NAMES[joint]
    while a is not None and a not in mapped:
        a = _PARENT_NAMES[a]
    d = _NEXT.get(joint)
    while d is not None and d not in mapped:
        d = _NEXT.get(d)
    if a is not None and d is not None:
        return f"interpolated between {a} and {d}"
    if d is None and _NEXT.get(_PARENT_NAMES[joint]) == joint and _PARENT_NAMES[joint] in mapped:
        return f"from the end site of {_PARENT_NAMES[joint]}, else follows it"
    return f"follows its parent{f' {a}' if a else ''}"


def extra_target_joints(target_names) -> list[str]:
    """The capture's joints outside the canonical set (matched as the retarget matches them): they keep an
    identity local rotation, so they follow their parent."""
    _, found = detect(target_names)
    used = set(found.values())
    return [n for n in target_names if n not in used]


def describe(joint_map: dict, target_names=()) -> dict:
    """What a map leaves out, for a panel or a JSON report: {"required": [...], "optional": {joint: what it
    gets}, "capture_extra": [capture joints that follow their parent]}."""
    required, optional = unmapped(joint_map)
    return {"required": required, "optional": {c: fate(c, joint_map) for c in optional},
            "capture_extra": extra_target_joints(list(target_names)) if target_names else []}


# -- preset files ----------------------------------------------------------------------------------------

@dataclass
class Preset:
    """A joint map as a preset file holds it."""
    name: str
    joints: dict[str, str] = field(default_factory=dict)
    source: str | None = None
    version: int = VERSION

    def to_json(self) -> dict:
        d = {"format": FORMAT, "version": VERSION, "name": self.name}
        if self.source:
            d["source"] = self.source
        d["joints"] = {c: self.joints[c] for c in CANONICAL_JOINTS if self.joints.get(c)}
        return d


def _check_joints(joints, where: str) -> dict[str, str]:
    if not isinstance(joints, dict):
        raise Deep4DError(f"{where}: field 'joints' must be an object canonical joint -> source joint name, "
                          f"not a {type(joints).__name__}")
    out = {}
    for c, n in joints.items():
        if c not in _PARENT_NAMES:
            raise Deep4DError(f"{where}: field 'joints.{c}': {c!r} is not a canonical joint "
                              f"({', '.join(CANONICAL_JOINTS)})")
        if not isinstance(n, str):
            raise Deep4DError(f"{where}: field 'joints.{c}' must be a joint name (a string), not "
                              f"{type(n).__name__} {n!r}")
        if n.strip():
            out[c] = n
    return out


def read_preset(path) -> Preset:
    """A preset file, checked: a Deep4DError names the file and the field that is wrong."""
    from ..core.fileio import read_json
    path = Path(path)
    data = read_json(path, what="joint map preset", kind="joint map")
    if data.get("format") != FORMAT:
        raise Deep4DError(f"{path}: field 'format' is {data.get('format')!r}, not {FORMAT!r}: not a Deep4D joint "
                          "map preset")
    v = data.get("version")
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise Deep4DError(f"{path}: field 'version' must be a whole number from 1, not {v!r}")
    if v > VERSION:
        raise Deep4DError(f"{path}: field 'version' is {v}, newer than this Deep4D reads ({VERSION}); update "
                          "Deep4D")
    name = data.get("name", path.stem)
    if not isinstance(name, str):
        raise Deep4DError(f"{path}: field 'name' must be a string, not {type(name).__name__}")
    source = data.get("source")
    if source is not None and not isinstance(source, str):
        raise Deep4DError(f"{path}: field 'source' must be a string, not {type(source).__name__}")
    if "joints" not in data:
        raise Deep4DError(f"{path}: field 'joints' is missing (canonical joint -> source joint name)")
    return Preset(name, _check_joints(data["joints"], str(path)), source, v)


def write_preset(path, joints: dict, *, name: str | None = None, source: str | None = None,
                 overwrite: bool = False, input_folders=(), input_files=()) -> Path:
    """Write a preset file atomically; an existing file is kept unless ``overwrite``.  Returns the path.  The
    path passes the rule of every output (:func:`..fileio.check_output_files`): never a file inside the
    ``input_folders`` (the character's capture and model folders), an input file, or a device or folder."""
    from ..core.fileio import Output, check_output_files, write_json_atomic
    path = Path(path)
    joints = _check_joints(dict(joints), "joint map")
    check_output_files([Output(path, "joint map preset")], input_files=input_files,
                       input_folders=input_folders, overwrite=overwrite, overwrite_hint="ask to overwrite it")
    write_json_atomic(path, Preset(name or path.stem, joints, source).to_json())
    return path
