"""The ant of the HRL chapter (Ch. 4.9; efficient-hrl's ``ant.xml``) as an MJCF string.

One torso sphere (radius 0.25 m) and four legs, each a fixed hip link, a thigh on a hip hinge and
a shin on an ankle hinge; capsules of radius 0.08 m, density 5 (MuJoCo units, kg/m^3), joint
armature 1 and damping 1. Leg k points along the diagonal ``LEG_DIRECTIONS[k]``: hip link and
thigh 0.2 sqrt(2) m each, shin 0.4 sqrt(2) m with a foot sphere at its end.

- Timestep 0.02 s, Euler integration (Brax's pipelines support only Euler; efficient-hrl used
  RK4), pyramidal friction cone, friction (1, 0.5, 0.5).
- Joints (radians in qpos; written in degrees here): hips +-30 deg; ankles 30..70 deg on legs 1
  and 4, -70..-30 deg on legs 2 and 3.
- 8 motors, gear 1, ctrlrange +-30 (N m), in the order hip_1, ankle_1, ..., hip_4, ankle_4, so
  action i drives qpos[7 + i].
- Each leg's jointless ``leg_k`` body (efficient-hrl's structure) is fused into the torso when
  MuJoCo compiles the model (``fusestatic``), as Brax's MJCF loader fuses it. The physics is the
  same either way, but with four extra welded bodies MJX sums in another float32 order: the qpos
  of the direct-MJX and the Brax-wrapped pipelines differed by 1e-7 after one env step and, the
  round-off amplified by contacts and random torques, by 0.58 after 50. Fused, the two are
  bit-identical (``docs/ant_physics.md``).
- Contacts: only the torso and the four feet touch the floor (plane); no self-collision and no
  walls. Walls are enforced analytically on the torso (see ``trafjax.ant.walls``), because wall
  geoms colliding with every body made Brax up to 15x slower.
- ``qpos`` (15,) = torso (x, y, z) m, torso quaternion (w, x, y, z), then (hip, ankle) of legs
  1..4 in rad; ``qvel`` (14,) = torso linear (m/s) and angular (rad/s) velocity, then the 8
  joint rates (rad/s).
"""

from __future__ import annotations

import numpy as np

TIMESTEP = 0.02  # s, physics step
FRAME_SKIP = 5  # physics steps per env step (0.1 s)
TORSO_RADIUS = 0.25  # m
INIT_TORSO_Z = 0.55  # m, feet just touch the floor with the initial ankle angles
CTRL_LIMIT = 30.0  # N m, motor range +-30 with gear 1
NQ, NV, NU = 15, 14, 8

LEG_DIRECTIONS = ((1, 1), (-1, 1), (-1, -1), (1, -1))
"""(x, y) sign of leg 1..4's diagonal (front left, front right, back, right back)."""

ANKLE_RANGES_DEG = ((30.0, 70.0), (-70.0, -30.0), (-70.0, -30.0), (30.0, 70.0))
HIP_RANGE_DEG = (-30.0, 30.0)

MAXIMAL_CONSTANTS = {
    "constraint_stiffness": 4000.0,
    "constraint_limit_stiffness": 1000.0,
    "constraint_vel_damping": 20.0,
    "constraint_ang_damping": 10.0,
    "joint_scale_pos": 0.5,
    "joint_scale_ang": 0.2,
    "ang_damping": 0.0,
    "spring_mass_scale": 1.0,
    "spring_inertia_scale": 1.0,
}
"""Brax's ant constants of its maximal-coordinate (spring / positional) pipelines, written as
MJCF ``<custom>`` numerics (MuJoCo and the other pipelines ignore them)."""


def init_qpos() -> np.ndarray:
    """(15,) initial qpos: torso at (0, 0, 0.55) upright, hips at 0, ankles at the middle of
    their range (+-50 deg) so that every joint starts inside its limits."""
    joints = [a for lo, hi in ANKLE_RANGES_DEG for a in (0.0, np.deg2rad(0.5 * (lo + hi)))]
    return np.array([0.0, 0.0, INIT_TORSO_Z, 1.0, 0.0, 0.0, 0.0, *joints], np.float32)


def _leg(k: int) -> str:
    """MJCF of leg ``k`` (1-based): hip link, thigh (hip hinge), shin (ankle hinge) and foot."""
    sx, sy = LEG_DIRECTIONS[k - 1]
    lo, hi = ANKLE_RANGES_DEG[k - 1]
    a, b = 0.2 * sx, 0.2 * sy  # one 0.2 sqrt(2) m segment along the diagonal
    s = 1 if lo > 0 else -1  # axis sign so that the ankle range lowers the shin
    ankle_axis = f"{-s * sy} {s * sx} 0"  # horizontal, normal to the leg
    return f"""
      <body name="leg_{k}" pos="0 0 0">
        <geom name="hip_link_{k}" type="capsule" fromto="0 0 0 {a} {b} 0" size="0.08"/>
        <body name="thigh_{k}" pos="{a} {b} 0">
          <joint name="hip_{k}" type="hinge" axis="0 0 1" range="{HIP_RANGE_DEG[0]} \
{HIP_RANGE_DEG[1]}"/>
          <geom name="thigh_{k}" type="capsule" fromto="0 0 0 {a} {b} 0" size="0.08"/>
          <body name="shin_{k}" pos="{a} {b} 0">
            <joint name="ankle_{k}" type="hinge" axis="{ankle_axis}" range="{lo} {hi}"/>
            <geom name="shin_{k}" type="capsule" fromto="0 0 0 {2 * a} {2 * b} 0" size="0.08"/>
            <geom name="foot_{k}" type="sphere" pos="{2 * a} {2 * b} 0" size="0.08" mass="0"
                  contype="1"/>
          </body>
        </body>
      </body>"""


def ant_xml() -> str:
    """The ant MJCF (a floor plane and the ant; see the module docstring)."""
    q0 = " ".join(f"{v:.6g}" for v in init_qpos())
    constants = "".join(f'\n    <numeric name="{k}" data="{v:g}"/>'
                        for k, v in MAXIMAL_CONSTANTS.items())
    legs = "".join(_leg(k) for k in range(1, 5))
    motors = "\n".join(
        f'    <motor name="{j}_{k}" joint="{j}_{k}" gear="1" ctrllimited="true" '
        f'ctrlrange="{-CTRL_LIMIT} {CTRL_LIMIT}"/>'
        for k in range(1, 5) for j in ("hip", "ankle"))
    return f"""<mujoco model="trafjax_ant">
  <compiler angle="degree" inertiafromgeom="true" fusestatic="true"/>
  <option timestep="{TIMESTEP}" integrator="Euler" cone="pyramidal"/>
  <custom>
    <numeric name="init_qpos" data="{q0}"/>{constants}
  </custom>
  <default>
    <joint limited="true" armature="1" damping="1"/>
    <geom contype="0" conaffinity="0" condim="3" density="5.0" friction="1 0.5 0.5"
          margin="0.01"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" pos="0 0 0" size="100 100 1" conaffinity="1"/>
    <body name="torso" pos="0 0 {INIT_TORSO_Z}">
      <joint name="root" type="free" limited="false" armature="0" damping="0"/>
      <geom name="torso" type="sphere" size="{TORSO_RADIUS}" contype="1"/>{legs}
    </body>
  </worldbody>
  <actuator>
{motors}
  </actuator>
</mujoco>
"""
