"""Write the simplified PR2 models (``pr2_right_arm.sdf``, ``pr2_base.sdf``) from the PR2's published geometry.

Run from anywhere (standard library only); the files land beside this script::

    python models/pr2/generate_pr2_sdf.py [OUT_DIR]

The output is deterministic, so a regenerated file diffs clean against the committed one.

Modelling choices (why, briefly):

* Two models. ``pr2_base`` is the mobile base, welded to the world at the base footprint.
  ``pr2`` starts at ``torso_lift_link``; :func:`drake_grasp.robot.add_pr2` welds it at the torso height
  of the scenario, so one file serves every torso height without a locked prismatic joint.
* All link frames sit at their joint origins with zero rpy (the PR2 convention in the table of
  its published geometry): at q = 0 the arm points straight ahead along +x.
* Masses are the published values; inertias are those of solid boxes/cylinders filling the link's
  bounding volume, which is all a simplified model needs.
* Collision geometry is boxes and cylinders (point contact) except the gripper. The fingertip pads
  are soft compliant hydroelastic boxes with high friction, so grasps get a pressure-distributed
  patch. The palm, the fingertips behind the pads and the proximal fingers are stiff compliant
  hydroelastic boxes: Drake resolves point contact against a mesh through the mesh's convex hull,
  which fills a bowl or a mug, so with point contact the inner finger of a rim pinch could never enter
  the container; hydroelastic contact meets the object's true (rigid hydroelastic) surface.
* The four-bar gripper is two prismatic fingers whose joint coordinate is the distance of the pad's
  inner face from the grasp-frame x-z plane (half the opening). The right finger is coupled to the
  left one in :mod:`drake_grasp.robot` (a coupler constraint), so one actuator closes the gripper.
* Collision filter groups remove pairs that the simplified shapes make overlap but the real links'
  shapes and joint limits keep apart (shoulder housing vs. upper arm, upper arm vs. forearm at the
  elbow, forearm vs. wrist and gripper).
"""

from __future__ import annotations

import math
from pathlib import Path

HERE = Path(__file__).resolve().parent

# --- facts (the PR2's published geometry) -------------------------------------------------------------------

#: Shoulder pan joint in the base-footprint frame with the torso down; the torso lift adds to z.
SHOULDER_PAN_IN_BASE = (-0.05, -0.188, 0.7907)
TORSO_IN_BASE = (-0.05, 0.0, 0.7907)  # torso_lift_link frame, at the shoulders' height

# name, parent, child, origin in parent, axis, (lower, upper) or None for continuous, effort,
# PD gains (p, d), viscous damping.
ARM_JOINTS = [
    ("r_shoulder_pan_joint", "torso_lift_link", "r_shoulder_pan_link", (0, -0.188, 0), (0, 0, 1),
     (-2.2854, 0.7146), 30.0, (800.0, 80.0), 1.0),
    ("r_shoulder_lift_joint", "r_shoulder_pan_link", "r_shoulder_lift_link", (0.1, 0, 0), (0, 1, 0),
     (-0.5236, 1.3963), 30.0, (800.0, 80.0), 1.0),
    ("r_upper_arm_roll_joint", "r_shoulder_lift_link", "r_upper_arm_roll_link", (0, 0, 0), (1, 0, 0),
     (-3.9, 0.8), 30.0, (400.0, 30.0), 0.5),
    ("r_elbow_flex_joint", "r_upper_arm_roll_link", "r_elbow_flex_link", (0.4, 0, 0), (0, 1, 0),
     (-2.3213, 0.0), 30.0, (400.0, 30.0), 0.5),
    ("r_forearm_roll_joint", "r_elbow_flex_link", "r_forearm_roll_link", (0, 0, 0), (1, 0, 0),
     None, 30.0, (150.0, 8.0), 0.2),
    ("r_wrist_flex_joint", "r_forearm_roll_link", "r_wrist_flex_link", (0.321, 0, 0), (0, 1, 0),
     (-2.18, 0.0), 10.0, (150.0, 5.0), 0.1),
    ("r_wrist_roll_joint", "r_wrist_flex_link", "r_wrist_roll_link", (0, 0, 0), (1, 0, 0),
     None, 10.0, (100.0, 3.0), 0.1),
]

#: Tool (grasp) frame G ahead of the wrist roll link.
TOOL_OFFSET = 0.18
MAX_OPENING = 0.09
#: Finger joint range: distance of each pad's inner face from the grasp plane.
FINGER_RANGE = (0.0, MAX_OPENING / 2)
#: Actuator effort of the gripper motor (N) as written in the file; add_pr2 sets it from the grip force.
FINGER_EFFORT = 80.0
FINGER_GAINS = (20000.0, 150.0)

# Gripper boxes in the wrist-roll frame (x range, y range, z half-extent).
PALM = ((0.04, 0.138), (-0.0755, 0.0755), 0.026)
PAD_X = (TOOL_OFFSET - 0.018, TOOL_OFFSET + 0.018)  # 0.036 long, centred on G
PAD_HALF_Z = 0.011  # 0.022 tall
PAD_THICKNESS = 0.006
FINGER_THICKNESS = 0.033  # |y| 0.0425-0.0755 at the default opening
FINGER_HALF_Z = 0.0115
PROXIMAL_X = (0.138, PAD_X[0])

# Pad contact material.
PAD_MODULUS = 2.0e6  # Pa
PAD_DISSIPATION = 3.0  # s/m
PAD_MU = 1.0
LINK_MU = 0.5
# Gripper link contact material: much stiffer than the pads (the links are hard plastic and metal), soft
# enough for a 2 ms step.
GRIPPER_LINK_MODULUS = 2.0e7  # Pa

WHITE = (0.85, 0.85, 0.85, 1.0)
GREY = (0.45, 0.47, 0.5, 1.0)
DARK = (0.15, 0.15, 0.17, 1.0)
RED = (0.7, 0.12, 0.1, 1.0)


# --- small builders -------------------------------------------------------------------------------


def _f(x: float) -> str:
    s = f"{x:.6f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def _v(*xs: float) -> str:
    return " ".join(_f(x) for x in xs)


def box_inertia(m, sx, sy, sz):
    return (m * (sy**2 + sz**2) / 12, m * (sx**2 + sz**2) / 12, m * (sx**2 + sy**2) / 12)


def cylinder_inertia(m, r, length, axis):
    """Principal moments (ixx, iyy, izz) of a solid cylinder along ``axis`` ('x', 'y' or 'z')."""
    along = m * r**2 / 2
    across = m * (3 * r**2 + length**2) / 12
    return tuple(along if a == axis else across for a in "xyz")


# Cylinder orientations (rpy) that turn the SDF cylinder's z axis onto x or y.
_CYL_RPY = {"x": (0, math.pi / 2, 0), "y": (math.pi / 2, 0, 0), "z": (0, 0, 0)}


class Shape:
    """A box or cylinder at a pose in its link, used for the visual and (optionally) the collision."""

    def __init__(self, name, kind, size, xyz, rgba, collide=True, axis="z", pad=False, visual=True,
                 hydroelastic=False):
        self.name, self.kind, self.size, self.xyz = name, kind, size, xyz
        self.rgba, self.collide, self.axis, self.pad, self.visual = rgba, collide, axis, pad, visual
        self.hydroelastic = hydroelastic  # stiff compliant hydroelastic (gripper links); pads are soft

    def geometry(self) -> str:
        if self.kind == "box":
            return f"<box><size>{_v(*self.size)}</size></box>"
        r, length = self.size
        return f"<cylinder><radius>{_f(r)}</radius><length>{_f(length)}</length></cylinder>"

    def pose(self) -> str:
        rpy = _CYL_RPY[self.axis] if self.kind == "cylinder" else (0, 0, 0)
        return f"<pose>{_v(*self.xyz, *rpy)}</pose>"

    def sdf(self) -> str:
        out = []
        if self.visual:
            out.append(
                f'      <visual name="{self.name}_visual">{self.pose()}<geometry>{self.geometry()}</geometry>'
                f"<material><diffuse>{_v(*self.rgba)}</diffuse></material></visual>"
            )
        if self.collide:
            if self.pad:
                props = (
                    "<drake:proximity_properties>"
                    "<drake:compliant_hydroelastic/>"
                    f"<drake:hydroelastic_modulus>{PAD_MODULUS:.6g}</drake:hydroelastic_modulus>"
                    "<drake:mesh_resolution_hint>0.005</drake:mesh_resolution_hint>"
                    f"<drake:hunt_crossley_dissipation>{_f(PAD_DISSIPATION)}</drake:hunt_crossley_dissipation>"
                    f"<drake:mu_dynamic>{_f(PAD_MU)}</drake:mu_dynamic>"
                    f"<drake:mu_static>{_f(PAD_MU)}</drake:mu_static>"
                    "</drake:proximity_properties>"
                )
            elif self.hydroelastic:
                props = (
                    "<drake:proximity_properties>"
                    "<drake:compliant_hydroelastic/>"
                    f"<drake:hydroelastic_modulus>{GRIPPER_LINK_MODULUS:.6g}</drake:hydroelastic_modulus>"
                    "<drake:mesh_resolution_hint>0.005</drake:mesh_resolution_hint>"
                    f"<drake:hunt_crossley_dissipation>{_f(PAD_DISSIPATION)}</drake:hunt_crossley_dissipation>"
                    f"<drake:mu_dynamic>{_f(LINK_MU)}</drake:mu_dynamic>"
                    f"<drake:mu_static>{_f(LINK_MU)}</drake:mu_static>"
                    "</drake:proximity_properties>"
                )
            else:
                props = (
                    "<drake:proximity_properties>"
                    f"<drake:mu_dynamic>{_f(LINK_MU)}</drake:mu_dynamic>"
                    f"<drake:mu_static>{_f(LINK_MU)}</drake:mu_static>"
                    "</drake:proximity_properties>"
                )
            out.append(
                f'      <collision name="{self.name}_collision">{self.pose()}'
                f"<geometry>{self.geometry()}</geometry>{props}</collision>"
            )
        return "\n".join(out)


def box_from_ranges(name, xr, yr, zr, rgba, **kw) -> Shape:
    size = (xr[1] - xr[0], yr[1] - yr[0], zr[1] - zr[0])
    xyz = ((xr[0] + xr[1]) / 2, (yr[0] + yr[1]) / 2, (zr[0] + zr[1]) / 2)
    return Shape(name, "box", size, xyz, rgba, **kw)


def link_sdf(name, mass, com, moments, shapes, pose=None) -> str:
    ixx, iyy, izz = moments
    lines = [f'    <link name="{name}">']
    if pose is not None:
        lines.append(f"      <pose>{_v(*pose, 0, 0, 0)}</pose>")
    lines.append(
        f"      <inertial><pose>{_v(*com, 0, 0, 0)}</pose><mass>{_f(mass)}</mass>"
        f"<inertia><ixx>{ixx:.6g}</ixx><ixy>0</ixy><ixz>0</ixz><iyy>{iyy:.6g}</iyy><iyz>0</iyz>"
        f"<izz>{izz:.6g}</izz></inertia></inertial>"
    )
    lines += [s.sdf() for s in shapes]
    lines.append("    </link>")
    return "\n".join(lines)


# --- the arm model ---------------------------------------------------------------------------------


def arm_links() -> list[str]:
    """Links of the ``pr2`` model, each with its frame at its joint origin in the q = 0 pose."""
    links = []
    # Torso: a column below and behind the shoulders (the shoulders hang on its sides), and a head
    # housing behind the head camera (visual only: the camera sits at its front face).
    # The column reaches down into the base at every torso height (the lift telescopes).
    torso = box_from_ranges("torso", (-0.25, 0.0), (-0.1, 0.1), (-0.8, 0.15), WHITE)
    neck = box_from_ranges("neck", (-0.06, 0.0), (-0.03, 0.03), (0.15, 0.42), GREY, collide=False)
    head = box_from_ranges("head", (-0.1, 0.1), (-0.15, 0.15), (0.42, 0.57), GREY, collide=False)
    links.append(link_sdf("torso_lift_link", 20.0, (-0.125, 0, -0.325),
                          box_inertia(20.0, 0.25, 0.2, 0.95), [torso, neck, head]))

    # Positions of each link frame in the q = 0 pose, accumulated along the chain, so the SDF can
    # state link poses relative to the model frame (= torso_lift_link).
    origin = {"torso_lift_link": (0.0, 0.0, 0.0)}
    for joint, parent, child, xyz, *_ in ARM_JOINTS:
        p = origin[parent]
        origin[child] = (p[0] + xyz[0], p[1] + xyz[1], p[2] + xyz[2])
    origin["r_gripper_palm_link"] = origin["r_wrist_roll_link"]

    def cyl(name, r, length, axis, rgba, xyz=(0, 0, 0)):
        return Shape(name, "cylinder", (r, length), xyz, rgba, axis=axis)

    spec = [
        # link, mass, com, moments, shapes
        ("r_shoulder_pan_link", 25.8, (0, 0, -0.05), cylinder_inertia(25.8, 0.1, 0.4, "z"),
         [cyl("shoulder_pan", 0.1, 0.4, "z", WHITE, (0, 0, -0.05))]),
        ("r_shoulder_lift_link", 2.75, (0, 0, 0), cylinder_inertia(2.75, 0.07, 0.16, "y"),
         [cyl("shoulder_lift", 0.07, 0.16, "y", GREY)]),
        # The upper arm is carried by the roll link; its box is the published bounding box.
        ("r_upper_arm_roll_link", 6.02, (0.215, 0, 0), box_inertia(6.02, 0.535, 0.152, 0.169),
         [box_from_ranges("upper_arm", (-0.05, 0.485), (-0.076, 0.076), (-0.0845, 0.0845), WHITE)]),
        ("r_elbow_flex_link", 1.90, (0, 0, 0), cylinder_inertia(1.9, 0.06, 0.14, "y"),
         [cyl("elbow_flex", 0.06, 0.14, "y", GREY)]),
        # The forearm's published bounding box is its visual; its collision is the motor housing
        # plus the slimmer wrist end, so the hand can work a few centimetres above a table.
        ("r_forearm_roll_link", 2.58, (0.225, 0, 0), box_inertia(2.58, 0.27, 0.12, 0.12),
         [box_from_ranges("forearm", (0.09, 0.36), (-0.06, 0.06), (-0.06, 0.06), WHITE, collide=False),
          box_from_ranges("forearm_housing", (0.09, 0.27), (-0.06, 0.06), (-0.06, 0.06), WHITE,
                          visual=False),
          box_from_ranges("forearm_wrist_end", (0.27, 0.36), (-0.045, 0.045), (-0.04, 0.04), WHITE,
                          visual=False)]),
        ("r_wrist_flex_link", 0.61, (0, 0, 0), cylinder_inertia(0.61, 0.04, 0.09, "y"),
         [cyl("wrist_flex", 0.04, 0.09, "y", GREY)]),
        ("r_wrist_roll_link", 0.1, (0.02, 0, 0), cylinder_inertia(0.1, 0.035, 0.04, "x"),
         [cyl("wrist_roll", 0.035, 0.04, "x", GREY, (0.02, 0, 0))]),
    ]
    for name, mass, com, moments, shapes in spec:
        links.append(link_sdf(name, mass, com, moments, shapes, pose=origin[name]))

    palm_shape = box_from_ranges("palm", PALM[0], PALM[1], (-PALM[2], PALM[2]), DARK, hydroelastic=True)
    sx, sy = PALM[0][1] - PALM[0][0], PALM[1][1] - PALM[1][0]
    links.append(link_sdf("r_gripper_palm_link", 0.58, (0.089, 0, 0),
                          box_inertia(0.58, sx, sy, 2 * PALM[2]), [palm_shape],
                          pose=origin["r_gripper_palm_link"]))

    # Fingers: frame = palm frame shifted by the joint coordinate along the closing axis, so at
    # q = 0 the pad's inner face lies on the grasp plane y = 0.
    for side, sign in (("l", 1.0), ("r", -1.0)):
        def yr(a, b):
            lo, hi = sign * a, sign * b
            return (min(lo, hi), max(lo, hi))

        shapes = [
            box_from_ranges(f"{side}_pad", PAD_X, yr(0.0, PAD_THICKNESS), (-PAD_HALF_Z, PAD_HALF_Z),
                            RED, pad=True),
            box_from_ranges(f"{side}_fingertip", PAD_X, yr(PAD_THICKNESS, FINGER_THICKNESS),
                            (-FINGER_HALF_Z, FINGER_HALF_Z), DARK, hydroelastic=True),
            # Recessed 2 mm so objects meet the pads first.
            box_from_ranges(f"{side}_finger", PROXIMAL_X, yr(0.002, FINGER_THICKNESS),
                            (-FINGER_HALF_Z, FINGER_HALF_Z), DARK, hydroelastic=True),
        ]
        mass = 0.17 + 0.044
        length = PAD_X[1] - PROXIMAL_X[0]
        com = ((PAD_X[1] + PROXIMAL_X[0]) / 2, sign * FINGER_THICKNESS / 2, 0)
        links.append(link_sdf(f"r_gripper_{side}_finger_link", mass, com,
                              box_inertia(mass, length, FINGER_THICKNESS, 2 * FINGER_HALF_Z), shapes,
                              pose=origin["r_gripper_palm_link"]))
    return links


def arm_joints() -> list[str]:
    out = []
    for name, parent, child, _xyz, axis, limits, effort, gains, damping in ARM_JOINTS:
        if limits is None:
            kind, limit = "continuous", f"<limit><effort>{_f(effort)}</effort></limit>"
        else:
            kind = "revolute"
            limit = (f"<limit><lower>{_f(limits[0])}</lower><upper>{_f(limits[1])}</upper>"
                     f"<effort>{_f(effort)}</effort></limit>")
        out.append(
            f'    <joint name="{name}" type="{kind}"><parent>{parent}</parent><child>{child}</child>'
            f"<axis><xyz>{_v(*axis)}</xyz>{limit}<dynamics><damping>{_f(damping)}</damping></dynamics>"
            f"</axis><drake:controller_gains p=\"{_f(gains[0])}\" d=\"{_f(gains[1])}\"/></joint>"
        )
    out.append('    <joint name="r_gripper_palm_joint" type="fixed"><parent>r_wrist_roll_link</parent>'
               "<child>r_gripper_palm_link</child></joint>")
    for side, sign in (("l", 1), ("r", -1)):
        # Only the left finger has a motor; the right one follows through the coupler constraint.
        effort = FINGER_EFFORT if side == "l" else 0.0
        gains = (f'<drake:controller_gains p="{_f(FINGER_GAINS[0])}" d="{_f(FINGER_GAINS[1])}"/>'
                 if side == "l" else "")
        out.append(
            f'    <joint name="r_gripper_{side}_finger_joint" type="prismatic">'
            f"<parent>r_gripper_palm_link</parent><child>r_gripper_{side}_finger_link</child>"
            f"<axis><xyz>{_v(0, sign, 0)}</xyz><limit><lower>{_f(FINGER_RANGE[0])}</lower>"
            f"<upper>{_f(FINGER_RANGE[1])}</upper><effort>{_f(effort)}</effort></limit>"
            f"<dynamics><damping>0.5</damping></dynamics></axis>{gains}</joint>"
        )
    return out


FILTER_GROUPS = {
    # Simplified shapes overlap near these joints; the real links and joint limits keep them apart.
    "shoulder": ["torso_lift_link", "r_shoulder_pan_link", "r_shoulder_lift_link", "r_upper_arm_roll_link"],
    "elbow": ["r_upper_arm_roll_link", "r_elbow_flex_link", "r_forearm_roll_link"],
    "wrist": ["r_forearm_roll_link", "r_wrist_flex_link", "r_wrist_roll_link", "r_gripper_palm_link",
              "r_gripper_l_finger_link", "r_gripper_r_finger_link"],
}


def filter_groups() -> list[str]:
    out = []
    for group, members in FILTER_GROUPS.items():
        m = "".join(f"<drake:member>{x}</drake:member>" for x in members)
        out.append(
            f'    <drake:collision_filter_group name="{group}">{m}'
            f"<drake:ignored_collision_filter_group>{group}</drake:ignored_collision_filter_group>"
            "</drake:collision_filter_group>"
        )
    return out


# The header is an XML comment, which drake_grasp.execution.robot.model_digest leaves out of the hash.
HEADER = """<?xml version="1.0"?>
<!-- Generated by models/pr2/generate_pr2_sdf.py from the PR2's published geometry (the script's notes and
     docs/station.md); edit the script, not this file. -->
<sdf version="1.9" xmlns:drake="http://drake.mit.edu">
"""


def arm_sdf() -> str:
    body = arm_links() + arm_joints() + filter_groups()
    grasp = (f'    <frame name="grasp_frame" attached_to="r_wrist_roll_link">'
             f"<pose relative_to=\"r_wrist_roll_link\">{_v(TOOL_OFFSET, 0, 0, 0, 0, 0)}</pose></frame>")
    return (HEADER + '  <model name="pr2">\n' + "\n".join(body) + "\n" + grasp + "\n  </model>\n</sdf>\n")


def base_sdf() -> str:
    base = box_from_ranges("base", (-0.334, 0.334), (-0.334, 0.334), (0.05, 0.33), GREY)
    link = link_sdf("base_footprint", 100.0, (0, 0, 0.19), box_inertia(100.0, 0.668, 0.668, 0.28), [base])
    return HEADER + '  <model name="pr2_base">\n' + link + "\n  </model>\n</sdf>\n"


def main(out_dir: Path = HERE) -> None:
    out_dir = Path(out_dir)
    (out_dir / "pr2_right_arm.sdf").write_text(arm_sdf())
    (out_dir / "pr2_base.sdf").write_text(base_sdf())
    print(f"wrote {out_dir / 'pr2_right_arm.sdf'} and {out_dir / 'pr2_base.sdf'}")


if __name__ == "__main__":
    import sys

    main(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE)
