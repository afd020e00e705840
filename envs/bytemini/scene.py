"""The shoe-lacing scene: table, shoe with eyelet rings, a capsule-chain lace.

Everything is one ROOT MJCF model (render settings on a composer child model
would be dropped). The physics settings follow what was measured to thread a
lace without tunnelling on MuJoCo 4.0: 2 ms steps, ``implicitfast``, Newton,
elliptic cones, stiff contact ``solref``/``solimp``; the lace
is a chain of capsules with ball joints (the 4.0 flexcomp rod tunnelled).

Frames and mirror structure (shoe frame: x toward the toe, y to the shoe's
left, z up; the shoe's sagittal plane is its y = 0 plane):

* eyelets are standing octagonal rings of 8 capsules on the shoe's upper, in a
  left row (y > 0) and a right row (y < 0), index 0 nearest the toe; ring axes
  point inward (-y on the left row, +y on the right row): an end is threaded
  when it goes through from the outside of the row toward the shoe's middle;
* the lace root body ``lace_mid`` is the middle segment (free joint), with a
  left chain ``lace_l1..`` along its local +y and a right chain ``lace_r1..``
  along -y, each the exact mirror image of the other. The *left end* is the
  end of the left chain (it leaves the left lower eyelet), whatever side of the
  table it lies on;
* every gripper has a (disabled) weld to every lace body and one to the shoe;
  the grasp logic in :mod:`bytemini.task` enables one when a closed gripper
  pinches a segment, or the shoe's heel tab.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from .robot import SIDES, RobotGeometry, robot_xml

__all__ = ["SceneGeometry", "scene_xml", "lace_body_names", "SHOE_COLOURS", "SHOE_SCALES"]

#: Shoe sizes, as a scale of the reference shoe (a model is compiled per size).
SHOE_SCALES = (0.92, 1.0, 1.08)
#: Shoe upper colours (rgba), picked per episode.
SHOE_COLOURS = (
    (0.85, 0.2, 0.15, 1.0),
    (0.15, 0.35, 0.8, 1.0),
    (0.9, 0.9, 0.9, 1.0),
    (0.15, 0.15, 0.15, 1.0),
    (0.2, 0.65, 0.3, 1.0),
)


@dataclass(frozen=True)
class SceneGeometry:
    """Sizes of the scene, metres.

    Keyword Args:
        table_top (float): height of the table surface.
        table_x (tuple): near and far table edges along the robot's x.
        table_half_width (float): table half extent along y.
        num_eyelets (int): eyelets per row.
        eyelet_radius (float): ring centre-line radius.
        eyelet_rod (float): radius of the ring capsules.
        lace_segments_per_side (int): chain links on each side of the middle one
            (total segments ``2 * n + 1``).
        lace_segment (float): length of one lace segment.
        lace_radius (float): lace thickness (radius).
    """

    table_top: float = 0.75
    table_x: tuple = (0.36, 1.06)
    table_half_width: float = 0.6
    num_eyelets: int = 5
    eyelet_radius: float = 0.011
    eyelet_rod: float = 0.0015
    eyelet_pitch: float = 0.03
    eyelet_row_y: float = 0.034
    eyelet_x0: float = 0.06
    eyelet_height: float = 0.085  # ring centre above the shoe bottom
    upper_top: float = 0.07
    # 21 links: the solver cost grows steeply with the chain length (25 links
    # of 3 cm cost ~2x the time per step for the same lace)
    lace_segments_per_side: int = 10
    lace_segment: float = 0.036
    lace_radius: float = 0.003
    lace_mass: float = 0.003  # per segment
    # impratio 10 (as first measured) made 3 g lace links in contact with the
    # shoe blow up within a second; 1 and 3 were stable in random-action runs.
    impratio: float = 1.0
    # heel tab half sizes (x: thickness across the shoe's length, y, z); 12 mm
    # thick, twice the lace, so a pinch of either is told apart by the jaw gap
    heel_tab_half: tuple = (0.006, 0.014, 0.015)
    robot: RobotGeometry = field(default_factory=RobotGeometry)

    def __post_init__(self):
        # the lace must fit through a ring, and the rings of the smallest shoe (eyelet centres
        # scale with the shoe, the rings do not) must not touch their neighbours
        if not self.eyelet_radius > self.eyelet_rod + self.lace_radius:
            raise ValueError(f"SceneGeometry.eyelet_radius={self.eyelet_radius} leaves no room for the lace: it "
                             f"must exceed eyelet_rod + lace_radius = {self.eyelet_rod + self.lace_radius}.")
        gap = min(SHOE_SCALES) * self.eyelet_pitch - 2 * (self.eyelet_radius + self.eyelet_rod)
        if not gap > 0:
            raise ValueError(f"SceneGeometry: rings of eyelet_radius={self.eyelet_radius} overlap at eyelet_pitch="
                             f"{self.eyelet_pitch} on the smallest shoe (scale {min(SHOE_SCALES)}): need "
                             f"2 * (eyelet_radius + eyelet_rod) < {min(SHOE_SCALES)} * eyelet_pitch.")

    #: the shoe's front (sole and toe) ahead of its origin, at scale 1 (m)
    shoe_front: ClassVar[float] = 0.13

    @property
    def num_lace_bodies(self) -> int:
        return 2 * self.lace_segments_per_side + 1

    def eyelet_centres(self, scale: float) -> np.ndarray:
        """Ring centres in the shoe frame, shape ``[2, num_eyelets, 3]`` (left row, right row)."""
        k = np.arange(self.num_eyelets)
        x = scale * (self.eyelet_x0 - self.eyelet_pitch * k)
        out = np.zeros((2, self.num_eyelets, 3))
        out[..., 0] = x
        out[0, :, 1] = scale * self.eyelet_row_y
        out[1, :, 1] = -scale * self.eyelet_row_y
        out[..., 2] = self.eyelet_height
        return out


def lace_body_names(geom: SceneGeometry) -> list[str]:
    """Lace bodies ordered from the left tip to the right tip."""
    n = geom.lace_segments_per_side
    return [f"lace_l{i}" for i in range(n, 0, -1)] + ["lace_mid"] + [f"lace_r{i}" for i in range(1, n + 1)]


def _f(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _shoe_xml(geom: SceneGeometry, scale: float) -> str:
    s = scale
    rod = geom.eyelet_rod
    rc = geom.eyelet_radius
    shoe_geom = 'contype="4" conaffinity="9" friction="1.0 0.01 0.001" solref="0.004 1" solimp="0.95 0.99 0.001"'
    ring_geom = 'contype="4" conaffinity="9" friction="0.3 0.005 0.0001" solref="0.004 1" solimp="0.95 0.99 0.001"'
    parts = [
        f'<geom name="sole" type="box" pos="0 0 0.01" size="{geom.shoe_front * s} {0.05 * s} 0.01" rgba="0.95 0.95 0.92 1" {shoe_geom}/>',
        f'<geom name="upper" type="box" pos="{-0.01 * s} 0 0.045" size="{0.10 * s} {0.04 * s} 0.025" rgba="0.8 0.2 0.15 1" {shoe_geom}/>',
        f'<geom name="toe" type="cylinder" pos="{0.09 * s} 0 0.035" size="{0.04 * s} 0.015" rgba="0.8 0.2 0.15 1" {shoe_geom}/>',
    ]
    centres = geom.eyelet_centres(s)
    theta = np.pi / 8 + np.arange(9) * np.pi / 4
    for r, row in enumerate(("left", "right")):
        for k in range(geom.num_eyelets):
            c = centres[r, k]
            # Ring in the shoe's x-z plane: identical for both rows, so the
            # right row is the mirror image of the left one.
            pts = c[None] + rc * np.stack([np.cos(theta), np.zeros(9), np.sin(theta)], -1)
            for i in range(8):
                parts.append(
                    f'<geom name="eyelet_{row}{k}_{i}" type="capsule" fromto="{_f(pts[i])} {_f(pts[i + 1])}" '
                    f'size="{rod}" rgba="0.75 0.75 0.78 1" {ring_geom}/>'
                )
            bottom = c[2] - rc * np.cos(np.pi / 8)
            parts.append(
                f'<geom name="post_{row}{k}" type="capsule" fromto="{_f((c[0], c[1], geom.upper_top))} '
                f'{_f((c[0], c[1], bottom))}" size="{rod}" rgba="0.75 0.75 0.78 1" {ring_geom}/>'
            )
            parts.append(f'<site name="eyelet_{row}{k}" pos="{_f(c)}" size="0.002" group="3"/>')
    inner = "\n      ".join(parts)
    # The heel tab (a pull loop, like a sneaker's) the robot grasps to pull the
    # shoe closer or turn it: a stiff plate standing up from the heel, across
    # the shoe's x axis, on a body of its own without mass or joints (fixed to
    # the shoe, whose inertia and collision geometry stay what they were). Off
    # as compiled (no collision, hidden, transparent): the simulator turns it
    # on (conaffinity 8: the grippers alone touch it; group 1, opaque) only in
    # episodes whose shoe the robot has to move, where a closed gripper
    # pinching it welds to the shoe (see bytemini.task).
    tx, tz = heel_tab_pos(geom, s)
    hx, hy, hz = geom.heel_tab_half
    tab = (f'<body name="shoe_tab" pos="{_f((tx, 0.0, tz))}">'
           f'<inertial pos="0 0 0" mass="0" diaginertia="0 0 0"/>'
           f'<geom name="heel_tab" type="box" size="{_f((hx, hy, hz))}" rgba="0.2 0.2 0.22 0" contype="0" '
           f'conaffinity="0" group="4" friction="1.5 0.02 0.001" solref="0.004 1" solimp="0.95 0.99 0.001"/>'
           f'<site name="heel_tab" pos="0 0 0" size="0.002" group="3"/></body>')
    return f"""
    <body name="shoe" pos="0.58 0 {geom.table_top}">
      <freejoint name="shoe"/>
      <inertial pos="0 0 0.03" mass="0.35" diaginertia="0.002 0.0025 0.0025"/>
      {inner}
      {tab}
    </body>"""


def heel_tab_pos(geom: SceneGeometry, scale: float) -> tuple:
    """Centre ``(x, z)`` of the heel tab in the shoe frame (``y = 0``): at the back
    of the upper, standing above its top."""
    return -0.108 * scale, geom.upper_top + geom.heel_tab_half[2] - 0.003


def _lace_xml(geom: SceneGeometry) -> str:
    L = geom.lace_segment
    r = geom.lace_radius
    n = geom.lace_segments_per_side
    lace_geom = (
        f'type="capsule" size="{r}" contype="2" conaffinity="15" condim="3" '
        'friction="0.4 0.005 0.0001" solref="0.004 1" solimp="0.95 0.99 0.001"'
    )
    # The axial inertia of a thin capsule is tiny; boosting it keeps the
    # chain stable at 2 ms without changing how the lace bends.
    I_t = geom.lace_mass * L * L / 12
    inertial = f'mass="{geom.lace_mass}" diaginertia="{I_t:.3g} {I_t / 3:.3g} {I_t:.3g}"'
    joint = 'type="ball" damping="0.0004" stiffness="0.003" armature="1e-6"'
    # the aglet and the link behind it are stiff (a plastic tip and a
    # stiffened end), so that a held end can be pushed through an eyelet
    aglet_joint = 'type="ball" damping="0.002" stiffness="0.06" armature="1e-6"'

    def chain(prefix: str, sgn: float) -> str:
        xml = ""
        for i in range(n, 0, -1):
            pos = (0.0, sgn * L / 2, 0.0) if i == 1 else (0.0, sgn * L, 0.0)
            colour = "0.95 0.85 0.2 1" if i == n else "0.95 0.95 0.95 1"
            extra = ""
            if i == n:
                extra = f'<site name="lace_{prefix}_tip" pos="0 {sgn * L} 0" size="0.002" group="3"/>'
            body = (
                f'<body name="lace_{prefix}{i}" pos="{_f(pos)}">'
                f'<joint name="lace_{prefix}{i}" {aglet_joint if i >= n - 1 else joint}/>'
                f'<inertial pos="0 {sgn * L / 2} 0" {inertial}/>'
                f'<geom name="lace_{prefix}{i}" fromto="0 0 0 0 {sgn * L} 0" rgba="{colour}" {lace_geom}/>'
                f'<site name="lace_{prefix}{i}_c" pos="0 {sgn * L / 2} 0" size="0.001" group="3"/>'
                f"{extra}{{inner}}</body>"
            )
            xml = body if not xml else body.replace("{inner}", xml)
        return xml.replace("{inner}", "")

    return f"""
    <body name="lace_mid" pos="0.58 0 {geom.table_top + geom.eyelet_height}">
      <freejoint name="lace_mid"/>
      <inertial pos="0 0 0" {inertial}/>
      <geom name="lace_mid" fromto="0 {-L / 2} 0 0 {L / 2} 0" rgba="0.95 0.95 0.95 1" {lace_geom}/>
      <site name="lace_mid_c" pos="0 0 0" size="0.001" group="3"/>
      {chain("l", 1.0)}
      {chain("r", -1.0)}
    </body>"""


def scene_xml(geom: SceneGeometry | None = None, *, shoe_scale: float = 1.0) -> str:
    """The complete root MJCF of robot + scene for one shoe size."""
    g = geom or SceneGeometry()
    robot = robot_xml(g.robot)
    x0, x1 = g.table_x
    tx, thw = (x0 + x1) / 2, (x1 - x0) / 2
    welds = []
    for side in SIDES:
        for b in lace_body_names(g):
            welds.append(
                f'    <weld name="grasp_{side}_{b}" body1="{side}_link7" body2="{b}" active="false" '
                'solref="0.004 1" solimp="0.95 0.99 0.001"/>'
            )
    # the shoe welds come after all the lace welds (their ids stay what they were)
    for side in SIDES:
        welds.append(
            f'    <weld name="grasp_{side}_shoe" body1="{side}_link7" body2="shoe" active="false" '
            'solref="0.004 1" solimp="0.95 0.99 0.001"/>'
        )
    return f"""<mujoco model="bytemini_shoelace">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" solver="Newton" cone="elliptic" impratio="{g.impratio}"
          iterations="30" ls_iterations="12" tolerance="1e-8">
    <flag warmstart="enable"/>
  </option>
  <size memory="16M"/>
  <visual>
    <!-- fast rendering, set on the ROOT model: no multisampling, shadows or
         skybox, coarse tessellation -->
    <quality shadowsize="0" offsamples="0" numslices="8" numstacks="4" numquads="1"/>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.6 0.6 0.6" specular="0 0 0"/>
    <rgba haze="0 0 0 0"/>
  </visual>
  <default>
    <joint armature="0.05" damping="2.0"/>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001"/>
  </default>
  <worldbody>
    <light name="top" pos="0.5 0 2.5" dir="0 0 -1" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.45 0.45 0.48 1" contype="1" conaffinity="0"/>
    <geom name="table" type="box" pos="{tx} 0 {g.table_top - 0.025}" size="{thw} {g.table_half_width} 0.025"
          rgba="0.55 0.42 0.3 1" contype="1" conaffinity="0" friction="0.8 0.01 0.001"/>
    <geom name="table_leg" type="box" pos="{tx + 0.1} 0 {(g.table_top - 0.05) / 2}" size="0.05 0.3 {(g.table_top - 0.05) / 2}"
          rgba="0.4 0.3 0.2 1" contype="0" conaffinity="0"/>
    {robot["worldbody"]}
    {_shoe_xml(g, shoe_scale)}
    {_lace_xml(g)}
  </worldbody>
  <equality>
{chr(10).join(welds)}
  </equality>
  <actuator>
{robot["actuator"]}
  </actuator>
</mujoco>
"""
