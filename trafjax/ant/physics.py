"""Brax physics of the ant: one env step = 0.1 s of a Brax pipeline, with torso walls.

Pipelines (``PIPELINES``; the env option ``pipeline``), measured against MuJoCo's C engine on the
same model by ``benchmarks/ant_throughput.py``:

- ``mjx`` (default): MuJoCo's own equations in JAX (``brax.mjx``), at the model's 0.02 s
  timestep, 5 substeps; Newton solver with 1 iteration and 4 line-search steps and implicit
  Euler damping off (Brax's settings for its ant). With Euler damping on (MuJoCo's default)
  and 1 iteration, 16 of 64 random-torque rollouts of 5 s went NaN; with it off none did, and
  the torso heights match MuJoCo C's (mean 0.57 m both). The same model as the MuJoCo
  reference, and the fastest sound pipeline on CPU.
- ``spring`` and ``positional``: maximal-coordinate impulse / position-based pipelines, run as
  Brax runs its ant on them: 20 substeps of 0.005 s with Brax's ant constraint constants
  (``trafjax.ant.model.MAXIMAL_CONSTANTS``). Both stay finite but sag: under random torques the
  torso rides 0.17-0.19 m lower than in MuJoCo C, so the benchmark counts them unsound.
- ``generalized``: NaN within a few steps at 0.02 s; it runs 20 substeps of 0.005 s, is sound
  there and about 80x slower than ``mjx`` (under 200 env steps/s).

``benchmarks/ant_throughput.py`` checks each against MuJoCo C (standing height, random-torque
torso heights) and times them.

Walls act on the torso only and analytically (``trafjax.ant.walls.push_out``) after every env
step: the torso (x, y) is projected out of the wall boxes inflated by ``wall_radius`` and its
velocity into the wall is removed. The whole ant moves with the torso (free-joint qpos), legs
may overlap walls.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import warnings
from typing import Literal

import jax
import jax.numpy as jnp
import mujoco

from trafjax.ant.model import CTRL_LIMIT, FRAME_SKIP, TIMESTEP, ant_xml
from trafjax.envs.base import finite_action

# MJX prints "Failed to import warp" twice when the optional NVIDIA Warp backend is absent (it is
# not used on CPU), and Brax warns on every model load that its pipelines are unmaintained (see
# docs/ant_physics.md for what trafjax takes from Brax and from MJX): neither is actionable.
with contextlib.redirect_stdout(io.StringIO()):
    from brax.generalized import pipeline as generalized_pipeline
    from brax.io import mjcf
    from brax.mjx import pipeline as mjx_pipeline
    from brax.positional import pipeline as positional_pipeline
    from brax.spring import pipeline as spring_pipeline

Pipeline = Literal["mjx", "spring", "positional", "generalized"]

PIPELINES = {
    "mjx": (mjx_pipeline, 1),
    "spring": (spring_pipeline, 4),
    "positional": (positional_pipeline, 4),
    "generalized": (generalized_pipeline, 4),
}
"""Pipeline name -> (Brax pipeline module, physics substeps per model timestep of 0.02 s)."""

@functools.cache
def system(pipeline: Pipeline):
    """The Brax ``System`` of the ant for ``pipeline`` (cached; physics timestep set)."""
    with jax.ensure_compile_time_eval(), warnings.catch_warnings():  # concrete arrays under jit
        warnings.filterwarnings("ignore", message="Brax System, piplines and environments")
        sys = mjcf.loads(ant_xml())
        substeps = PIPELINES[pipeline][1]
        sys = sys.tree_replace({"opt.timestep": TIMESTEP / substeps})
        if pipeline == "mjx":
            sys = sys.tree_replace({"opt.solver": mujoco.mjtSolver.mjSOL_NEWTON,
                                    "opt.iterations": 1, "opt.ls_iterations": 4,
                                    "opt.disableflags": mujoco.mjtDisableBit.mjDSBL_EULERDAMP})
    return sys


@dataclasses.dataclass(frozen=True)
class AntPhysics:
    """Static handle on one pipeline: ``init(q, qd)``, ``step(state, ctrl)`` (0.1 s),
    ``set_root(state, xy, vxy)``. ``q`` (15,) and ``qd`` (14,) as in ``trafjax.ant.model``."""

    pipeline: Pipeline = "mjx"

    def __post_init__(self):
        if self.pipeline not in PIPELINES:
            raise ValueError(f"unknown pipeline {self.pipeline!r}; "
                             f"use one of {', '.join(PIPELINES)}")

    @property
    def _module(self):
        return PIPELINES[self.pipeline][0]

    @property
    def substeps(self) -> int:
        """Physics steps per env step (0.1 s)."""
        return FRAME_SKIP * PIPELINES[self.pipeline][1]

    def init(self, q, qd):
        """Brax pipeline state at generalized position ``q`` (15,) and velocity ``qd`` (14,)."""
        return self._module.init(system(self.pipeline), q, qd)

    def step(self, state, ctrl):
        """Advance 0.1 s with motor torques ``ctrl`` (8,) N m held constant."""
        sys, module = system(self.pipeline), self._module

        def one(s, _):
            return module.step(sys, s, ctrl), None

        return jax.lax.scan(one, state, None, self.substeps)[0]

    def set_root(self, state, xy, vxy):
        """The state with torso position (x, y) = ``xy`` and velocity ``vxy``, the rest of the
        ant moved rigidly with it. On ``mjx`` only qpos / qvel change (``mjx.step`` recomputes
        everything from them); the other pipelines are re-initialised from (q, qd), which on
        ``spring`` / ``positional`` also closes any joint gaps of their maximal coordinates."""
        q = state.q.at[:2].set(xy)
        qd = state.qd.at[:2].set(vxy)
        if self.pipeline == "mjx":
            return state.replace(q=q, qd=qd, qpos=q, qvel=qd)
        return self.init(q, qd)


def clip_ctrl(action) -> jnp.ndarray:
    """Action (8,) -> motor torques clipped to the +-30 N m range, float32; a non-finite entry
    is read as ``envs.base.finite_action`` reads it (NaN -> 0, +-inf -> the bound), so a bad
    action never reaches the physics."""
    return finite_action(action, -CTRL_LIMIT, CTRL_LIMIT)[0]
