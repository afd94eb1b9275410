"""A pose sampler for Anny with joint limits, from everyday to wide poses.

Limits are (min, max) degrees about Anny's world-aligned local axes (x: flexion,
y: ab/adduction, z: twist), written for the left side; the right side mirrors y and z.
Signs were measured on Anny 0.6.2: +x at the knee bends it backwards (flexion), -x at the
hip lifts the leg forward, -y at the left shoulder raises the arm sideways.
"""
from __future__ import annotations

import numpy as np
import torch

# bone: ((xmin, xmax), (ymin, ymax), (zmin, zmax))
JOINT_LIMITS_DEG = {
    "spine01": ((-8, 15), (-8, 8), (-10, 10)),
    "spine02": ((-8, 15), (-8, 8), (-10, 10)),
    "spine03": ((-8, 15), (-8, 8), (-10, 10)),
    "spine04": ((-5, 10), (-5, 5), (-8, 8)),
    "neck01": ((-20, 30), (-20, 20), (-35, 35)),
    "head": ((-15, 20), (-10, 10), (-20, 20)),
    "clavicle.L": ((-5, 5), (-10, 5), (-10, 10)),
    "upperarm01.L": ((-120, 40), (-100, 25), (-50, 50)),
    "lowerarm01.L": ((-130, 0), (0, 0), (-20, 20)),
    "wrist.L": ((-45, 45), (-20, 20), (-30, 30)),
    "upperleg01.L": ((-90, 20), (-40, 10), (-30, 30)),
    "lowerleg01.L": ((0, 120), (0, 0), (-10, 10)),
    "foot.L": ((-25, 30), (-10, 10), (-10, 10)),
}


def mirrored_limits(overrides: dict | None = None) -> dict:
    """JOINT_LIMITS_DEG, updated by ``overrides`` (the same form: the left side and the centre), with the right side
    added (y and z mirrored)."""
    out = {}
    for bone, (lx, ly, lz) in {**JOINT_LIMITS_DEG, **(overrides or {})}.items():
        out[bone] = (lx, ly, lz)
        if bone.endswith(".L"):
            mir = lambda r: (-r[1], -r[0])
            out[bone[:-2] + ".R"] = (lx, mir(ly), mir(lz))
    return out


def sample_pose_angles(rng: np.random.Generator, wideness: float = 0.5) -> dict:
    """{bone: (3,) radians}: each axis uniform in ``wideness`` times its limit range around 0.

    wideness 0 is the rest pose, ~0.3 everyday poses, 1.0 the full joint range.
    """
    out = {}
    for bone, lims in mirrored_limits().items():
        ang = []
        for lo, hi in lims:
            ang.append(np.deg2rad(rng.uniform(lo * wideness, hi * wideness)))
        out[bone] = np.array(ang)
    return out


STANCES = ("tpose", "sitting", "squat", "arms_up", "walking")  # structured poses (not the sampler's), for held-out scans
FIRST_STANCES = STANCES  # those of session 27's held-out sets
# Stances whose limbs are aimed at directions in the body's frame (+x left, -y forward, +z up), the left side given,
# the right side mirrored in x: {bone: direction (3,) its bone (head to its child's head) points along}. The bones of a
# chain are listed parent first; a bone not listed keeps its rest direction relative to its parent. A bent elbow or knee
# bends in its own plane (:func:`aimed_angles`, since session 42).
AIMED_STANCES = {
    "arms_crossed": {"upperarm01": (0.12, -0.45, -1.0), "lowerarm01": (-1.0, -0.45, 0.12)},  # forearms across the chest
    "hands_on_hips": {"upperarm01": (1.0, 0.35, -0.75), "lowerarm01": (-0.75, -0.25, -0.9)},
    "hands_behind_head": {"upperarm01": (1.0, 0.15, 0.65), "lowerarm01": (-0.8, 0.6, 0.3)},
    "kneeling": {"upperleg01": (0.0, 0.0, -1.0), "lowerleg01": (0.0, 1.0, -0.05)},  # upright on the knees
    "lunge": {"upperleg01": (0.05, -0.8, -0.6), "lowerleg01": (0.0, 0.1, -1.0)},  # left leg; the right trails: see stance_angles
    "bending": {"spine04": (0.0, -0.5, 1.0), "spine03": (0.0, -0.9, 1.0), "spine02": (0.0, -1.0, 0.8), "spine01": (0.0, -1.0, 0.6),
                "upperarm01": (0.05, -0.25, -1.0), "lowerarm01": (0.0, -0.25, -1.0)},
    "knee_up": {"upperleg01": (0.05, -1.0, -0.1), "lowerleg01": (0.0, 0.1, -1.0)},  # left knee raised, standing on the right
    "reach_up": {"upperarm01": (0.15, -0.1, 1.0), "lowerarm01": (0.1, -0.1, 1.0)},  # the left arm straight up
}
ONE_SIDED = {"lunge": {"upperleg01": (0.05, 0.5, -0.9), "lowerleg01": (0.0, 0.85, -0.6)},  # the right side's own aims
             "knee_up": {}, "reach_up": {}}
STANCES = STANCES + tuple(AIMED_STANCES)


def stance_angles(name: str, phenotype=None) -> dict:
    """{bone: (3,) radians} of a structured pose: ``tpose`` (upper arms horizontal, measured on this
    phenotype's (6,) rest skeleton), ``sitting`` (hips and knees at 90 degrees, forearms raised 60),
    ``squat`` (knees at 120 degrees, thighs apart, arms forward, the back bent), ``arms_up`` (both arms
    raised sideways 100 degrees above Anny's rest, elbows bent 30) or ``walking`` (a stride, the arms
    swinging against the legs), or one of :data:`AIMED_STANCES` (:func:`aimed_angles`; first used in session 40)."""
    if name not in STANCES:
        raise ValueError(f"unknown stance '{name}'; choose one of {', '.join(STANCES)}")
    if name in AIMED_STANCES:
        return aimed_angles(name, phenotype)
    if name == "tpose":
        from meshreg import body
        from meshreg.anny_params import named_pose

        rv, labels = named_pose("tpose", phenotype), body.bone_labels()
        return {b: rv[labels.index(b)] for b in ("upperarm01.L", "upperarm01.R")}
    d = np.deg2rad
    out = {"spine02": [d(15), 0, 0]} if name == "squat" else {}
    for side, sign in (("L", 1.0), ("R", -1.0)):  # y and z mirror on the right side
        front = side == "L"  # walking: the left leg forward
        out.update({
            "sitting": {f"upperleg01.{side}": [d(-90), 0, 0], f"lowerleg01.{side}": [d(90), 0, 0], f"lowerarm01.{side}": [d(-60), 0, 0]},
            "squat": {f"upperleg01.{side}": [d(-90), d(-25) * sign, 0], f"lowerleg01.{side}": [d(120), 0, 0], f"upperarm01.{side}": [d(-80), 0, 0]},
            "arms_up": {f"upperarm01.{side}": [0, d(-100) * sign, 0], f"lowerarm01.{side}": [d(-30), 0, 0]},
            "walking": {f"upperleg01.{side}": [d(-30 if front else 15), 0, 0], f"lowerleg01.{side}": [d(20 if front else 40), 0, 0],
                        f"upperarm01.{side}": [d(25 if front else -30), 0, 0], f"lowerarm01.{side}": [d(-20 if front else -40), 0, 0]},
        }[name])
    return {b: np.array(v, np.float64) for b, v in out.items()}


AIM_END = {"upperarm01": "lowerarm01", "lowerarm01": "wrist", "upperleg01": "lowerleg01", "lowerleg01": "foot",
           "spine04": "spine03", "spine03": "spine02", "spine02": "spine01", "spine01": "neck01"}  # a bone's direction: its head to this bone's


HINGED = {"upperarm01": "lowerarm01", "upperleg01": "lowerleg01"}  # a limb's bone and the child bent by its hinge
HINGE_STRAIGHT_DEG = 10.0  # a limb's two aims within this of each other: no twist added (:func:`_hinge_twist`)


def _minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking direction a (3,) to direction b (3,)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-9:  # opposite: half a turn about any axis normal to a
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def hinge_axis(child: str, limb_dir: np.ndarray) -> np.ndarray:
    """(3,) unit axis about which the hinge at the head of ``child`` (an elbow's or knee's bone, sided) flexes at rest: the
    joint limits' flexion axis (x, signed as the limits' x range flexes) made normal to the limb's bone above it,
    ``limb_dir`` (3,) at rest. On Anny's arm (its elbow bent 42 degrees at rest) it is within 2-4 degrees of the rest bend's
    normal; on the leg (nearly straight at rest) the knee's left-right axis."""
    lo, hi = mirrored_limits()[child][0]
    a = np.asarray(limb_dir, np.float64) / np.linalg.norm(limb_dir)
    h = np.array([1.0, 0.0, 0.0]) - a[0] * a
    return np.sign(hi + lo) * h / np.linalg.norm(h)


def _hinge_twist(hinge: np.ndarray, parent_dir: np.ndarray, child_dir: np.ndarray) -> np.ndarray:
    """(3, 3) the turn about ``parent_dir`` (3,) that takes the (3,) axis ``hinge`` (normal to it) along the normal of
    the plane from ``parent_dir`` to ``child_dir``, both (3,): a hinge about it then bends the child along its direction,
    within the limb's plane. Identity where the two directions are within ``HINGE_STRAIGHT_DEG`` of each other (the
    limb nearly straight: any twist bends it so)."""
    a = parent_dir / np.linalg.norm(parent_dir)
    w = np.cross(a, child_dir / np.linalg.norm(child_dir))
    if np.linalg.norm(w) < np.sin(np.deg2rad(HINGE_STRAIGHT_DEG)):
        return np.eye(3)
    h = hinge - (hinge @ a) * a
    return _minimal_rotation(h, w)  # both normal to a: the turn is about a


def aimed_angles(name: str, phenotype=None) -> dict:
    """{bone: (3,) radians} of an :data:`AIMED_STANCES` stance on this phenotype's (6,) rest skeleton: each listed
    bone turned by the smallest rotation that points it along its direction, its parent's turn kept; an upper arm or
    thigh whose forearm or shin is aimed too is then twisted about its own direction so that the elbow or knee bends in
    its own plane (about :func:`hinge_axis`), as a human one does, not sideways (before session 42 the elbows of arms
    crossed, hands on hips and hands behind the head bent 62-130 degrees sideways)."""
    from meshreg import body
    from meshreg.rotations import rotmat_to_rotvec

    m = body.anny_model()
    heads, labels, parents = body.rest_bone_heads(phenotype), m.bone_labels, m.bone_parents
    angles = {}
    turned = {}  # bone index -> its turn in the body's frame (3, 3)
    for side, sign in (("L", 1.0), ("R", -1.0)):
        aims = AIMED_STANCES[name] if side == "L" or name not in ONE_SIDED else ONE_SIDED[name]
        for bone, direction in aims.items():
            full = bone if bone.startswith("spine") else f"{bone}.{side}"
            if full in angles:  # a bone of the middle (the spine): aimed once
                continue
            i = labels.index(full)
            end = AIM_END[bone] if bone.startswith("spine") else f"{AIM_END[bone]}.{side}"
            p = int(parents[i])
            while p > 0 and p not in turned:  # the nearest turned ancestor
                p = int(parents[p])
            up = turned.get(p, np.eye(3))
            rest_dir = up @ (heads[labels.index(end)] - heads[i])
            target = np.asarray(direction, np.float64) * np.array([sign, 1.0, 1.0])
            turned[i] = _minimal_rotation(rest_dir, target) @ up
            child = HINGED.get(bone)
            if child in aims:  # the limb's twist that lets its hinge (elbow, knee) bend the child along its own aim
                hinge = hinge_axis(f"{child}.{side}", heads[labels.index(end)] - heads[i])
                turned[i] = _hinge_twist(turned[i] @ hinge, target, np.asarray(aims[child], np.float64) * [sign, 1.0, 1.0]) @ turned[i]
            angles[full] = rotmat_to_rotvec(torch.as_tensor(up.T @ turned[i])).numpy()
    return angles


def angles_to_pose(angles: dict, bone_labels: list[str], dtype=torch.float64) -> torch.Tensor:
    """{bone: rotation vector (3,)} -> (1, J, 4, 4) local-ref transforms."""
    from meshreg.rotations import rotvec_to_rotmat

    pose = torch.eye(4, dtype=dtype)[None].repeat(len(bone_labels), 1, 1)
    for bone, rv in angles.items():
        if bone in bone_labels:
            pose[bone_labels.index(bone), :3, :3] = rotvec_to_rotmat(torch.as_tensor(rv, dtype=dtype))
    return pose[None]


def within_limits(angles: dict, slack_deg: float = 1e-6) -> bool:
    lim = mirrored_limits()
    for bone, rv in angles.items():
        for a, (lo, hi) in zip(np.rad2deg(rv), lim[bone]):
            if a < lo - slack_deg or a > hi + slack_deg:
                return False
    return True
