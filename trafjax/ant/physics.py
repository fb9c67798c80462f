"""Physics of the ant: one env step = 0.1 s of a pipeline, with torso walls.

Pipelines (``PIPELINES``; the env option ``pipeline``), measured against MuJoCo's C engine on the
same model by ``benchmarks/ant_throughput.py`` (``docs/ant_physics.md`` says what comes from
MuJoCo's MJX, what from Brax and what is trafjax's own):

- ``mjx`` (default): MuJoCo's own equations in JAX, called directly (``mujoco.mjx``: the model
  compiled by MuJoCo, ``mjx.put_model``, ``mjx.make_data``, ``mjx.forward``, ``mjx.step``), at
  the model's 0.02 s timestep, 5 substeps; Newton solver with 1 iteration and 4 line-search
  steps and implicit Euler damping off (Brax's settings for its ant). With Euler damping on
  (MuJoCo's default) and 1 iteration, 16 of 64 random-torque rollouts of 5 s went NaN; with it
  off none did, and the torso heights match MuJoCo C's (mean 0.57 m both). The same model as
  the MuJoCo reference, and the fastest sound pipeline on CPU. Needs no Brax.
- ``brax-mjx``: Brax's wrapper (``brax.mjx``) around the same MJX model and options; its
  observations are bit-identical to ``mjx`` (``benchmarks/ant_throughput.py``, part
  ``agreement``). Kept only to check that agreement.
- ``spring`` and ``positional`` (Brax): maximal-coordinate impulse / position-based pipelines,
  run as Brax runs its ant on them: 20 substeps of 0.005 s with Brax's ant constraint constants
  (``trafjax.ant.model.MAXIMAL_CONSTANTS``). Both stay finite but sag: under random torques the
  torso rides 0.17-0.19 m lower than in MuJoCo C, so the benchmark counts them unsound.
- ``generalized`` (Brax): NaN within a few steps at 0.02 s; it runs 20 substeps of 0.005 s, is
  sound there and about 80x slower than ``mjx`` (under 200 env steps/s).

Brax is imported only when one of its pipelines is chosen (``BRAX_PIPELINES``); the default
``mjx`` runs with Brax uninstalled.

A pipeline state offers ``PhysicsState``: ``q`` (15,) and ``qd`` (14,), which is all the envs
read. On ``mjx`` it is an ``MjxState`` around MJX's ``Data``; on the Brax pipelines it is Brax's
own state.

Walls act on the torso only and analytically (``trafjax.ant.walls.push_out``) after every env
step: the torso (x, y) is projected out of the wall boxes inflated by ``wall_radius`` and its
velocity into the wall is removed. The whole ant moves with the torso (free-joint qpos), legs
may overlap walls.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib
import io
import warnings
from typing import Literal, Protocol

import jax
import jax.numpy as jnp
import mujoco

from trafjax.ant.model import CTRL_LIMIT, FRAME_SKIP, TIMESTEP, ant_xml
from trafjax.envs.base import finite_action

# MJX prints "Failed to import warp" (and "mujoco_warp") when the optional NVIDIA Warp backend is
# absent; trafjax uses MJX's JAX implementation, so the message is not actionable.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

Pipeline = Literal["mjx", "brax-mjx", "spring", "positional", "generalized"]

PIPELINES = {"mjx": 1, "brax-mjx": 1, "spring": 4, "positional": 4, "generalized": 4}
"""Pipeline name -> physics substeps per model timestep of 0.02 s."""

BRAX_PIPELINES = ("brax-mjx", "spring", "positional", "generalized")
"""The pipelines that need Brax (imported on first use)."""

BRAX_INSTALL = "pip install 'brax>=0.14.2,<0.15'"


class PhysicsState(Protocol):
    """What the ant envs read from a pipeline state (batched under ``vmap``)."""

    @property
    def q(self) -> jax.Array:
        """(15,) generalized position (qpos; ``trafjax.ant.model``)."""

    @property
    def qd(self) -> jax.Array:
        """(14,) generalized velocity (qvel)."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MjxState:
    """State of the ``mjx`` pipeline: MJX's ``Data`` under the ant's state interface.

    ``q`` and ``qpos`` name one array, ``data.qpos`` (15,); ``qd`` and ``qvel`` name
    ``data.qvel`` (14,). ``mjx.step`` recomputes every derived quantity from them (and from
    ``data.qacc_warmstart``, the solver's start), so replacing them is a complete change of state.
    """

    data: mjx.Data

    @property
    def q(self) -> jax.Array:
        return self.data.qpos

    @property
    def qd(self) -> jax.Array:
        return self.data.qvel

    qpos = q
    qvel = qd

    def replace(self, **changes) -> MjxState:
        """A copy with ``data``, ``q`` (or its alias ``qpos``) and ``qd`` (or ``qvel``) replaced;
        an alias pair given twice must be the same array."""
        data = changes.pop("data", self.data)
        updates = {}
        for name, aliases in (("qpos", ("q", "qpos")), ("qvel", ("qd", "qvel"))):
            given = [changes.pop(a) for a in aliases if a in changes]
            if len(given) == 2 and given[0] is not given[1]:
                raise ValueError(f"{' and '.join(aliases)} name one array; got two different ones")
            if given:
                updates[name] = given[0]
        if changes:
            raise TypeError(f"MjxState has no field {', '.join(map(repr, changes))}; "
                            "use data, q / qpos or qd / qvel")
        return MjxState(data.replace(**updates) if updates else data)


def mj_model() -> mujoco.MjModel:
    """The ant compiled by MuJoCo with the ``mjx`` options (0.02 s, Newton, 1 iteration, 4
    line-search steps, implicit Euler damping off). A new model per call (MjModel is mutable)."""
    model = mujoco.MjModel.from_xml_string(ant_xml())
    model.opt.timestep = TIMESTEP
    model.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    model.opt.iterations = 1
    model.opt.ls_iterations = 4
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    return model


@functools.cache
def mjx_model() -> mjx.Model:
    """The MJX model of ``mj_model()`` (cached; concrete arrays even when first built under
    ``jit``)."""
    with jax.ensure_compile_time_eval():
        return mjx.put_model(mj_model())


@functools.cache
def brax_pipeline(name: str):
    """Brax's pipeline module ``brax.<name>.pipeline`` for ``name`` in ``BRAX_PIPELINES``
    (imported on first use; an ImportError names the install)."""
    module = {"brax-mjx": "brax.mjx.pipeline"}.get(name, f"brax.{name}.pipeline")
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"the ant pipeline {name!r} is Brax's and needs Brax ({e}); install "
                          f"it with {BRAX_INSTALL}, or use the default pipeline 'mjx'") from e


@functools.cache
def brax_system(pipeline: str):
    """The Brax ``System`` of the ant for a Brax pipeline (cached; physics timestep set; on
    ``brax-mjx`` the ``mjx`` options)."""
    brax_pipeline(pipeline)  # a missing Brax fails here, with the install line
    from brax.io import mjcf

    # Brax warns on every model load that its pipelines are unmaintained; trafjax uses them only
    # to compare pipelines (docs/ant_physics.md).
    with jax.ensure_compile_time_eval(), warnings.catch_warnings():  # concrete arrays under jit
        warnings.filterwarnings("ignore", message="Brax System, piplines and environments")
        sys = mjcf.loads(ant_xml())
        sys = sys.tree_replace({"opt.timestep": TIMESTEP / PIPELINES[pipeline]})
        if pipeline == "brax-mjx":
            sys = sys.tree_replace({"opt.solver": mujoco.mjtSolver.mjSOL_NEWTON,
                                    "opt.iterations": 1, "opt.ls_iterations": 4,
                                    "opt.disableflags": mujoco.mjtDisableBit.mjDSBL_EULERDAMP})
    return sys


@dataclasses.dataclass(frozen=True)
class AntPhysics:
    """Static handle on one pipeline: ``init(q, qd)``, ``step(state, ctrl)`` (0.1 s),
    ``set_root(state, xy, vxy)``. ``q`` (15,) and ``qd`` (14,) as in ``trafjax.ant.model``;
    states offer ``PhysicsState``."""

    pipeline: Pipeline = "mjx"

    def __post_init__(self):
        if self.pipeline not in PIPELINES:
            raise ValueError(f"unknown pipeline {self.pipeline!r}; "
                             f"use one of {', '.join(PIPELINES)}")
        if self.pipeline in BRAX_PIPELINES:
            brax_pipeline(self.pipeline)  # fail at construction, not inside a trace

    @property
    def substeps(self) -> int:
        """Physics steps per env step (0.1 s)."""
        return FRAME_SKIP * PIPELINES[self.pipeline]

    def init(self, q, qd) -> PhysicsState:
        """Pipeline state at generalized position ``q`` (15,) and velocity ``qd`` (14,)."""
        if self.pipeline == "mjx":
            model = mjx_model()
            data = mjx.make_data(model).replace(qpos=q, qvel=qd)
            return MjxState(mjx.forward(model, data))
        return brax_pipeline(self.pipeline).init(brax_system(self.pipeline), q, qd)

    def step(self, state: PhysicsState, ctrl) -> PhysicsState:
        """Advance 0.1 s with motor torques ``ctrl`` (8,) N m held constant."""
        if self.pipeline == "mjx":
            model = mjx_model()

            def one(data, _):
                return mjx.step(model, data), None

            data = state.data.replace(ctrl=ctrl)
            return MjxState(jax.lax.scan(one, data, None, self.substeps)[0])

        sys, module = brax_system(self.pipeline), brax_pipeline(self.pipeline)

        def one_brax(s, _):
            return module.step(sys, s, ctrl), None

        return jax.lax.scan(one_brax, state, None, self.substeps)[0]

    def set_root(self, state: PhysicsState, xy, vxy) -> PhysicsState:
        """The state with torso position (x, y) = ``xy`` and velocity ``vxy``, the rest of the
        ant moved rigidly with it. On ``mjx`` / ``brax-mjx`` only qpos / qvel change
        (``mjx.step`` recomputes everything from them); the other pipelines are re-initialised
        from (q, qd), which on ``spring`` / ``positional`` also closes any joint gaps of their
        maximal coordinates."""
        q = state.q.at[:2].set(xy)
        qd = state.qd.at[:2].set(vxy)
        if self.pipeline in ("mjx", "brax-mjx"):
            return state.replace(q=q, qd=qd, qpos=q, qvel=qd)
        return self.init(q, qd)


def clip_ctrl(action) -> jnp.ndarray:
    """Action (8,) -> motor torques clipped to the +-30 N m range, float32; a non-finite entry
    is read as ``envs.base.finite_action`` reads it (NaN -> 0, +-inf -> the bound), so a bad
    action never reaches the physics."""
    return finite_action(action, -CTRL_LIMIT, CTRL_LIMIT)[0]
