"""The ant tasks of the HRL chapter (Ch. 4.9; efficient-hrl / h-baselines) on MuJoCo's MJX:
``ant-maze-v0``, ``ant-four-rooms-v0`` and ``ant-gather-v0``.

Common to all three (numbers from the thesis, Ch. 4.9.1, and the tasks' usual definitions):

- Physics: the ant of ``trafjax.ant.model`` on the pipeline of the static option ``pipeline``
  (default ``mjx``, MuJoCo's MJX; Brax's pipelines for comparison; see ``trafjax.ant.physics``
  and ``docs/ant_physics.md``); the envs read only the state's ``q`` and ``qd``; one env step
  = 5 steps of 0.02 s = 0.1 s; horizon 500 steps (``truncated`` at t = 500).
- Action (8,) motor torques in N m, clipped to [-30, 30], ordered hip_1, ankle_1, ..., ankle_4.
- Reset: qpos = initial pose (torso at (0, 0, 0.55), hips 0, ankles mid-range) + U(-0.1, 0.1)
  on each of the 15 entries (quaternion renormalised), qvel = 0.1 N(0, 1).
- Observation starts with qpos (15,) = torso x, y, z (m), quaternion (w, x, y, z), 8 joint
  angles (rad), then qvel (14,) (m/s, rad/s): x and y are obs[0] and obs[1].
- ``goal_indices`` = (0, ..., 14): a manager goal covers qpos[:15]; ``goal_space(params)`` is
  the range of a *relative* goal: +-10, +-10 m (x, y), +-0.5 m (z), +-1 for each quaternion
  entry, then +-0.5 rad (hips) and +-0.3 rad (ankles) alternating.
- Walls act on the torso only (``trafjax.ant.walls.push_out`` after each env step, disc of
  radius ``wall_radius``), legs may overlap them. Measured by ``benchmarks/ant_throughput.py``
  against the maze without walls on ``mjx``: no measurable cost (+0.0% time per step for the
  maze's 6 boxes, -0.3% for Four Rooms' 14 at batch 256; +0.2% / +0.9% at batch 64), where
  wall geoms colliding with every body made Brax's pipelines up to 15x slower.

Maze and Four Rooms (``AntNavigationEnv``): observation (31,) = qpos, qvel, goal (x, y) (m);
reward ``-reward_scale * ||xy - goal||`` (0.1 per m); ``info["success"]`` = distance < 5 m (the
task's success is its value at the last step); no termination (a flipped ant stays flipped, as in
efficient-hrl). Training goals: ``params.goal_index = -1`` draws one per episode (Maze: uniform in
[-4, 20]^2; Four Rooms: one of the three corners); ``goal_index = k`` fixes evaluation goal
``params.eval_goals[k]``, a traced choice (``with_goal``), so one compiled program evaluates all.

Gather (``AntGatherEnv``): observation (49,) = qpos, qvel, 10 apple and 10 bomb range-sensor bins.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.ant.model import CTRL_LIMIT, NQ, NU, NV, init_qpos
from trafjax.ant.physics import AntPhysics, PhysicsState, Pipeline, clip_ctrl
from trafjax.ant.walls import (
    FOUR_ROOMS_CELL,
    FOUR_ROOMS_LAYOUT,
    MAZE_CELL,
    MAZE_LAYOUT,
    arena_boxes,
    layout_boxes,
    push_out,
)
from trafjax.envs.base import Box, Env
from trafjax.validation import (
    FINITE,
    NON_NEGATIVE,
    NON_NEGATIVE_INT,
    POSITIVE,
    POSITIVE_INT,
    Range,
    Validated,
    checked,
    fail,
    format_value,
    validate,
)

HORIZON = 500
GOAL_RANGE = np.array([10.0, 10.0, 0.5, 1.0, 1.0, 1.0, 1.0] + [0.5, 0.3] * 4, np.float32)
"""(15,) half-width of a relative goal on qpos[:15] (m for x, y, z; quaternion; rad)."""

GOAL_INDEX = Range(-1, integer=True)
"""-1 (training goals) or an index into ``eval_goals``."""

SENSOR_SPAN = Range(0.0, 2.0 * np.pi, low_open=True)
"""Angular width of the range sensors' fan (bearings are read in [-pi, pi))."""


def _reset_physics(key, physics: AntPhysics, qpos_noise, qvel_noise) -> PhysicsState:
    """Noisy initial pipeline state (see the module docstring)."""
    key_q, key_v = jax.random.split(key)
    q = jnp.asarray(init_qpos()) + jax.random.uniform(key_q, (NQ,), minval=-qpos_noise,
                                                       maxval=qpos_noise)
    q = q.at[3:7].set(q[3:7] / jnp.linalg.norm(q[3:7]))
    qd = qvel_noise * jax.random.normal(key_v, (NV,))
    return physics.init(q, qd)


def _step_physics(physics: AntPhysics, pstate: PhysicsState, action, boxes: np.ndarray,
                  wall_radius) -> PhysicsState:
    """0.1 s of physics, then the torso pushed out of the wall ``boxes``."""
    pstate = physics.step(pstate, clip_ctrl(action))
    xy, vxy, _ = push_out(pstate.q[:2], pstate.qd[:2], boxes, wall_radius)
    return physics.set_root(pstate, xy, vxy)


class AntSpaces:
    """Action, goal and goal-index description shared by the ant tasks."""

    goal_indices: tuple[int, ...] = tuple(range(NQ))
    pipeline: str

    @property
    def physics(self) -> AntPhysics:
        """The physics of the env's ``pipeline``."""
        return AntPhysics(self.pipeline)

    def action_space(self, params) -> Box:
        return Box(np.float32(-CTRL_LIMIT), np.float32(CTRL_LIMIT), (NU,))

    def goal_space(self, params) -> Box:
        """Range of a relative goal on qpos[:15], shape (15,) (see ``GOAL_RANGE``)."""
        g = np.asarray(params.goal_range, np.float32)
        return Box(-g, g, (NQ,))


# ---------------------------------------------------------------------------------------------
# ant-maze-v0 and ant-four-rooms-v0
# ---------------------------------------------------------------------------------------------


@struct.dataclass
class AntNavigationParams(Validated):
    """Traced constants of Ant Maze / Ant Four Rooms, each with its valid range."""

    eval_goals: jnp.ndarray = checked(allowed=FINITE, unit="m")  # (K, 2) (Four Rooms: training)
    goal_low: jnp.ndarray = checked(allowed=FINITE, unit="m")  # (2,) uniform training goals
    goal_high: jnp.ndarray = checked(allowed=FINITE, unit="m")  # (2,), >= goal_low
    goal_range: jnp.ndarray = checked(allowed=POSITIVE)  # (15,) half-width of a relative goal
    goal_index: int = checked(-1, GOAL_INDEX)  # -1: training goal per episode; k: eval_goals[k]
    reward_scale: float = checked(0.1, POSITIVE, "per m")  # reward = -reward_scale * distance
    success_distance: float = checked(5.0, POSITIVE, "m")
    wall_radius: float = checked(0.25, NON_NEGATIVE, "m")  # torso radius used against walls
    qpos_noise: float = checked(0.1, NON_NEGATIVE)  # U(-a, a) on qpos at reset
    qvel_noise: float = checked(0.1, NON_NEGATIVE)  # std of N(0, s^2) on qvel at reset

    def check(self) -> None:
        if not np.all(np.asarray(self.goal_low) <= np.asarray(self.goal_high)):
            raise fail("goal_high", self.goal_high, f">= goal_low = {format_value(self.goal_low)}")
        num_goals = np.shape(self.eval_goals)[-2]
        if not np.all(np.asarray(self.goal_index) < num_goals):
            raise fail("goal_index", self.goal_index,
                       f"-1 or an index of the {num_goals} eval_goals")


@struct.dataclass
class AntNavigationState:
    physics: PhysicsState  # pipeline state: q (15,), qd (14,)
    goal: jnp.ndarray  # (2,) m
    t: jnp.ndarray  # () int32, env steps taken


@dataclasses.dataclass(frozen=True)
class AntNavigationEnv(AntSpaces, Env):
    """Goal-reaching ant in a maze of wall cells (see the module docstring).

    Static: ``layout`` rows (1 wall, r start), ``cell`` (m), ``goal_sampling`` ("uniform" in
    [goal_low, goal_high] or "choice" among ``eval_goals``), ``eval_goals``, ``pipeline``.
    """

    layout: tuple[str, ...] = MAZE_LAYOUT
    cell: float = checked(MAZE_CELL, POSITIVE, "m")
    goal_sampling: Literal["uniform", "choice"] = "uniform"
    eval_goals: tuple[tuple[float, float], ...] = checked(
        ((16.0, 0.0), (16.0, 16.0), (0.0, 16.0)), FINITE, "m")
    goal_low: float = checked(-4.0, FINITE, "m")
    goal_high: float = checked(20.0, FINITE, "m")  # >= goal_low
    pipeline: Pipeline = "mjx"
    horizon: int = checked(HORIZON, POSITIVE_INT, "steps")
    name: str = "ant-navigation"

    def __post_init__(self):
        validate(self)
        if self.goal_sampling not in ("uniform", "choice"):
            raise fail("goal_sampling", self.goal_sampling, "one of 'uniform', 'choice'")
        if not self.eval_goals or np.shape(self.eval_goals)[1:] != (2,):
            raise fail("eval_goals", self.eval_goals, "one or more (x, y) goals")
        if self.goal_high < self.goal_low:
            raise fail("goal_high", self.goal_high, f">= goal_low = {self.goal_low:g}")
        AntPhysics(self.pipeline)  # validates the name

    @property
    def walls(self) -> np.ndarray:
        """(N, 4) wall boxes (x_min, x_max, y_min, y_max), m."""
        return layout_boxes(self.layout, self.cell)

    def default_params(self) -> AntNavigationParams:
        return AntNavigationParams(
            eval_goals=jnp.asarray(self.eval_goals, jnp.float32),
            goal_low=jnp.full(2, self.goal_low, jnp.float32),
            goal_high=jnp.full(2, self.goal_high, jnp.float32),
            goal_range=jnp.asarray(GOAL_RANGE),
        )

    @staticmethod
    def with_goal(params: AntNavigationParams, index) -> AntNavigationParams:
        """Params whose episodes all use evaluation goal ``index`` (-1: training goals)."""
        return params.replace(goal_index=index)

    def observation_space(self, params) -> Box:
        return Box(-np.inf, np.inf, (NQ + NV + 2,))

    def draw_goal(self, key, params: AntNavigationParams) -> jnp.ndarray:
        """(2,) goal in m: the training distribution, or ``eval_goals[goal_index]``."""
        goals = jnp.asarray(params.eval_goals, jnp.float32)
        if self.goal_sampling == "uniform":
            train = jax.random.uniform(key, (2,), minval=params.goal_low, maxval=params.goal_high)
        else:
            train = goals[jax.random.randint(key, (), 0, goals.shape[0])]
        index = jnp.asarray(params.goal_index)
        fixed = goals[jnp.clip(index, 0, goals.shape[0] - 1)]
        return jnp.where(index >= 0, fixed, train)

    def obs(self, state: AntNavigationState) -> jnp.ndarray:
        """(31,) qpos, qvel, goal."""
        p = state.physics
        return jnp.concatenate([p.q, p.qd, state.goal]).astype(jnp.float32)

    def reset(self, key, params: AntNavigationParams):
        key_phys, key_goal = jax.random.split(key)
        physics = _reset_physics(key_phys, self.physics, params.qpos_noise, params.qvel_noise)
        state = AntNavigationState(physics=physics, goal=self.draw_goal(key_goal, params),
                                   t=jnp.zeros((), jnp.int32))
        return self.obs(state), state

    def step(self, key, state: AntNavigationState, action, params: AntNavigationParams):
        physics = _step_physics(self.physics, state.physics, action, self.walls,
                                params.wall_radius)
        state = state.replace(physics=physics, t=state.t + 1)
        distance = jnp.linalg.norm(physics.q[:2] - state.goal)
        reward = -params.reward_scale * distance
        truncated = state.t >= self.horizon
        info = {"distance": distance, "success": distance < params.success_distance,
                "xy": physics.q[:2]}
        return self.obs(state), state, reward, jnp.zeros((), bool), truncated, info


@dataclasses.dataclass(frozen=True)
class AntMazeEnv(AntNavigationEnv):
    """``ant-maze-v0``: U-shaped maze of 8 m cells (free cell centres (0, 0) (8, 0) (16, 0)
    (16, 8) (16, 16) (8, 16) (0, 16)); training goals uniform in [-4, 20]^2, evaluation goals
    (16, 0), (16, 16), (0, 16)."""

    name: str = "ant-maze-v0"


@dataclasses.dataclass(frozen=True)
class AntFourRoomsEnv(AntNavigationEnv):
    """``ant-four-rooms-v0``: 13 x 13 cells of 2 m, start (0, 0); goals (20, 0), (0, 20),
    (20, 20), one drawn per training episode."""

    layout: tuple[str, ...] = FOUR_ROOMS_LAYOUT
    cell: float = checked(FOUR_ROOMS_CELL, POSITIVE, "m")
    goal_sampling: Literal["uniform", "choice"] = "choice"
    eval_goals: tuple[tuple[float, float], ...] = checked(
        ((20.0, 0.0), (0.0, 20.0), (20.0, 20.0)), FINITE, "m")
    name: str = "ant-four-rooms-v0"


# ---------------------------------------------------------------------------------------------
# ant-gather-v0
# ---------------------------------------------------------------------------------------------


@struct.dataclass
class AntGatherParams(Validated):
    """Traced constants of Ant Gather, each with its valid range."""

    goal_range: jnp.ndarray = checked(allowed=POSITIVE)  # (15,) half-width of a relative goal
    catch_radius: float = checked(1.0, POSITIVE, "m")
    sensor_range: float = checked(6.0, POSITIVE, "m")
    sensor_span: float = checked(2.0 * np.pi, SENSOR_SPAN, "rad")  # h-baselines; rllab: pi
    fall_z_min: float = checked(0.3, FINITE, "m")  # torso height outside [min, max] terminates
    fall_z_max: float = checked(1.0, FINITE, "m")  # > fall_z_min
    wall_radius: float = checked(0.25, NON_NEGATIVE, "m")
    qpos_noise: float = checked(0.1, NON_NEGATIVE)
    qvel_noise: float = checked(0.1, NON_NEGATIVE)

    def check(self) -> None:
        if not np.all(np.asarray(self.fall_z_min) < np.asarray(self.fall_z_max)):
            raise fail("fall_z_max", self.fall_z_max,
                       f"> fall_z_min = {format_value(self.fall_z_min)}")


@struct.dataclass
class AntGatherState:
    physics: PhysicsState  # pipeline state: q (15,), qd (14,)
    objects: jnp.ndarray  # (num_apples + num_bombs, 2) m, apples first
    collected: jnp.ndarray  # (num_apples + num_bombs,) bool
    t: jnp.ndarray  # () int32


@dataclasses.dataclass(frozen=True)
class AntGatherEnv(AntSpaces, Env):
    """``ant-gather-v0``: 20 x 20 arena (walls at +-11 m), ``num_apples`` apples (+1) and
    ``num_bombs`` bombs (-1) at distinct even integer coordinates in [-10, 8]^2, at least 2 m
    from the origin, drawn per episode; caught within 1 m of the torso, once each.

    Observation (49,) = qpos (15,), qvel (14,), ``num_bins`` apple then ``num_bins`` bomb sensor
    readings: an uncollected object at distance d < 6 m and bearing b (relative to the torso's
    heading, in [-span/2, span/2)) lights bin floor((b + span/2) / (span / num_bins)) with
    intensity 1 - d / 6, the brightest object per bin counting. Reward: +1 per apple and -1 per
    bomb caught this step; a fall (torso z outside [0.3, 1.0] m) terminates with reward 0; the
    episode also terminates when every object is caught, truncates at 500 steps.
    """

    num_apples: int = checked(8, NON_NEGATIVE_INT)
    num_bombs: int = checked(8, NON_NEGATIVE_INT)
    num_bins: int = checked(10, POSITIVE_INT)  # per sensor (apples, bombs)
    pipeline: Pipeline = "mjx"
    horizon: int = checked(HORIZON, POSITIVE_INT, "steps")
    name: str = "ant-gather-v0"

    def __post_init__(self):
        validate(self)
        cells = len(self.candidate_cells)
        if not 1 <= self.num_apples + self.num_bombs <= cells:
            raise fail("num_apples + num_bombs", self.num_apples + self.num_bombs,
                       f"an integer in [1, {cells}] (the free even-coordinate cells)")
        AntPhysics(self.pipeline)  # validates the name

    @property
    def walls(self) -> np.ndarray:
        return arena_boxes()

    @property
    def candidate_cells(self) -> np.ndarray:
        """(99, 2) even integer points of [-10, 8]^2 at least 2 m from the origin."""
        g = np.arange(-10, 9, 2, dtype=np.float32)
        pts = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
        return pts[np.linalg.norm(pts, axis=-1) >= 2.0]

    @property
    def is_apple(self) -> np.ndarray:
        """(num_objects,) bool: apples first, then bombs."""
        return np.arange(self.num_apples + self.num_bombs) < self.num_apples

    def default_params(self) -> AntGatherParams:
        return AntGatherParams(goal_range=jnp.asarray(GOAL_RANGE))

    def observation_space(self, params) -> Box:
        return Box(-np.inf, np.inf, (NQ + NV + 2 * self.num_bins,))

    def sensors(self, q, objects, collected, params: AntGatherParams) -> jnp.ndarray:
        """(2 num_bins,) apple then bomb readings from torso pose ``q`` (15,)."""
        w, x, y, z = q[3], q[4], q[5], q[6]
        yaw = jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        rel = objects - q[:2]
        dist = jnp.linalg.norm(rel, axis=-1)
        bearing = jnp.arctan2(rel[:, 1], rel[:, 0]) - yaw
        bearing = (bearing + np.pi) % (2.0 * np.pi) - np.pi  # [-pi, pi)
        half = 0.5 * params.sensor_span
        width = params.sensor_span / self.num_bins
        bins = jnp.floor((bearing + half) / width).astype(jnp.int32)
        seen = (~collected) & (dist < params.sensor_range) & (bearing >= -half) & (bearing < half)
        intensity = jnp.where(seen, 1.0 - dist / params.sensor_range, 0.0)
        onehot = (bins[:, None] == jnp.arange(self.num_bins)) & seen[:, None]
        per_bin = jnp.where(onehot, intensity[:, None], 0.0)  # (num_objects, num_bins)
        apple = jnp.asarray(self.is_apple)[:, None]
        return jnp.concatenate([jnp.max(jnp.where(apple, per_bin, 0.0), axis=0),
                                jnp.max(jnp.where(apple, 0.0, per_bin), axis=0)])

    def obs(self, state: AntGatherState, params: AntGatherParams) -> jnp.ndarray:
        p = state.physics
        readings = self.sensors(p.q, state.objects, state.collected, params)
        return jnp.concatenate([p.q, p.qd, readings]).astype(jnp.float32)

    def draw_objects(self, key) -> jnp.ndarray:
        """(num_objects, 2) distinct candidate cells, apples first."""
        n = self.num_apples + self.num_bombs
        cells = jnp.asarray(self.candidate_cells)
        return cells[jax.random.permutation(key, cells.shape[0])[:n]]

    def reset(self, key, params: AntGatherParams):
        key_phys, key_obj = jax.random.split(key)
        physics = _reset_physics(key_phys, self.physics, params.qpos_noise, params.qvel_noise)
        n = self.num_apples + self.num_bombs
        state = AntGatherState(physics=physics, objects=self.draw_objects(key_obj),
                               collected=jnp.zeros(n, bool), t=jnp.zeros((), jnp.int32))
        return self.obs(state, params), state

    def step(self, key, state: AntGatherState, action, params: AntGatherParams):
        physics = _step_physics(self.physics, state.physics, action, self.walls,
                                params.wall_radius)
        z = physics.q[2]
        fell = (z < params.fall_z_min) | (z > params.fall_z_max)
        dist = jnp.linalg.norm(state.objects - physics.q[:2], axis=-1)
        caught = (~state.collected) & (dist < params.catch_radius) & ~fell
        sign = jnp.where(jnp.asarray(self.is_apple), 1.0, -1.0)
        reward = jnp.sum(jnp.where(caught, sign, 0.0))
        collected = state.collected | caught
        state = state.replace(physics=physics, collected=collected, t=state.t + 1)
        terminated = fell | jnp.all(collected)
        truncated = (state.t >= self.horizon) & ~terminated
        info = {
            "apples": jnp.sum(collected & self.is_apple, dtype=jnp.int32),
            "bombs": jnp.sum(collected & ~self.is_apple, dtype=jnp.int32),
            "fell": fell,
            "xy": physics.q[:2],
        }
        return self.obs(state, params), state, reward, terminated, truncated, info
