"""The shared base of the traffic envs over the simulator, and the capabilities envs declare.

``TrafficEnv`` holds what every traffic env repeats, so that an env file holds only its
observation, action and reward:

- the warm-start reset: ``Scenario.init``, then ``warmup_steps`` simulator steps with every AV
  driving as a human (the waves or queues have formed when control starts);
- the agent rows: up to ``max_av`` AVs under control (``state.rows``, slot indices, ``num_slots``
  where empty). A row keeps its vehicle until that vehicle leaves (Flow's ``rl_veh`` queue); a
  freed row takes the front-most uncontrolled AV. AVs beyond ``max_av`` drive as humans.
  ``agent_mask`` / ``info["av_mask"]`` (max_av,) say which rows hold a vehicle;
- action repeat: one action held for ``sub_steps`` simulator steps (Flow's ``sims_per_step``);
- crash handling: a collision in any sub-step, or a numerically invalid state, terminates the
  episode with reward 0 (and a zero observation when invalid);
- truncation at ``horizon`` control steps;
- the outflow memory: vehicles leaving the road in each of the last ``exit_window`` simulator
  steps (``state.exits``), for outflow rewards and observations;
- the info dict: ``mean_speed`` (m/s over active vehicles), ``exits`` (vehicles that left in the
  step), ``num_vehicles``, ``collisions``, ``numerically_invalid``, ``invalid_actions``,
  ``av_mask`` and what ``extra_info`` adds.

A subclass (a frozen dataclass) gives the static fields ``horizon``, ``warmup_steps``,
``sub_steps``, ``max_av``, ``exit_window`` and ``controller`` (``"policy"``: the action drives
the AVs; ``"human"``: every AV drives as a human and the action is ignored, the baseline on the
same episode), a ``build()`` -> (Scenario, SimParams), params holding the simulator's as
``sim`` (or ``sim_params``), and ``observe``, ``reward``, ``action_shape``, ``action_bounds``,
``control`` (and optionally ``adjust``, ``initial_traffic``, ``advance``, ``extra_info``).

The capability protocols (``HasHorizon``, ``HasScenario``, ``HasHumanBaseline``) are what the
runner, the CLIs and the learners test for (``isinstance``), instead of probing attributes.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar, Literal, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.envs.base import Box, Env, finite_action, invalid_outcome
from trafjax.sim import metrics
from trafjax.sim.scenarios import Scenario
from trafjax.sim.state import AV, TrafficState
from trafjax.sim.step import SimParams, Simulator
from trafjax.validation import fail, validate

Controller = Literal["policy", "human"]
POSITION_SLACK = 1e-3  # m: a row's vehicle never moves back more than float32 rounding


@runtime_checkable
class HasHorizon(Protocol):
    """An env whose episodes last a fixed number of control steps (``horizon``, an int): what
    the periodic evaluation, the imitation learners and the time-space plots need."""

    horizon: int


@runtime_checkable
class HasScenario(Protocol):
    """An env over the traffic simulator: ``scenario`` (static) and states with ``.traffic``."""

    @property
    def scenario(self) -> Scenario: ...


@runtime_checkable
class HasHumanBaseline(Protocol):
    """An env with an all-human baseline: ``human_twin()`` is the same env with every AV
    driving as a human and the action ignored, so that with the same params and keys its
    episodes are the policy's episodes without the policy (what ``evaluate --run`` compares
    with)."""

    def human_twin(self): ...


class HumanTwinByField:
    """``HasHumanBaseline`` for a frozen-dataclass env whose static field ``human_field`` (a
    class attribute naming it: ``controller`` by default, ``av_controller`` on the ring tasks)
    picks who drives the AVs: the twin sets it to ``"human"``."""

    human_field: ClassVar[str] = "controller"

    def human_twin(self):
        return dataclasses.replace(self, **{self.human_field: "human"})


def fixed_horizon(env) -> int | None:
    """``env.horizon`` when ``env`` declares ``HasHorizon`` with an int horizon, else None."""
    if isinstance(env, HasHorizon) and isinstance(env.horizon, int):
        return env.horizon
    return None


@struct.dataclass
class TrafficEnvState:
    traffic: TrafficState
    t: jnp.ndarray  # () int32, control steps since the warm-up
    rows: jnp.ndarray  # (max_av,) int32, the slot of each agent row (num_slots: empty)
    row_position: jnp.ndarray  # (max_av,) m, each row's vehicle position (slot reuse check)
    exits: jnp.ndarray  # (exit_window,) int32 vehicles out per sim step, ring buffer by count
    sim_steps: jnp.ndarray  # () int32, simulator steps so far (warm-up included)


def count_window(exits, sim_steps, window: int) -> jnp.ndarray:
    """Vehicles out over the last ``window`` (<= len(exits), static) simulator steps of the ring
    buffer ``exits`` written at ``sim_steps % len(exits)`` (fewer steps if fewer were run)."""
    size = exits.shape[-1]
    age = (sim_steps - 1 - jnp.arange(size)) % size  # 0 = the newest entry
    return jnp.sum(jnp.where((age < window) & (age < sim_steps), exits, 0), dtype=jnp.int32)


def refill_rows(traffic: TrafficState, rows, row_position, eligible):
    """Flow's sticky agent rows: keep each row's vehicle while it is active, eligible and has not
    moved back (its slot was reused by a new vehicle); fill empty rows with the eligible AVs not
    in a row, front-most first. ``rows`` (A,) int32 slots (N = empty), ``row_position`` (A,) m,
    ``eligible`` (N,) bool. -> (rows, row_position)."""
    n = traffic.num_slots
    safe = jnp.clip(rows, 0, n - 1)
    keep = ((rows < n) & eligible[safe]
            & (traffic.position[safe] >= row_position - POSITION_SLACK))
    rows = jnp.where(keep, rows, n)
    held = jnp.zeros(n, bool).at[rows].set(True, mode="drop")
    free = eligible & ~held
    order = jnp.argsort(jnp.where(free, -traffic.position, jnp.inf))
    empty = rows >= n
    rank = jnp.cumsum(empty) - 1
    take = empty & (rank < jnp.sum(free))
    rows = jnp.where(take, order[jnp.clip(rank, 0, n - 1)], rows).astype(jnp.int32)
    position = jnp.where(rows < n, traffic.position[jnp.clip(rows, 0, n - 1)], 0.0)
    return rows, position


class TrafficEnv(HumanTwinByField, Env):
    """Base of the traffic benchmark envs (see the module docstring)."""

    horizon: int
    warmup_steps: int
    sub_steps: int
    max_av: int
    exit_window: int
    controller: Controller

    def check_static(self) -> None:
        """Validate the static fields (call from ``__post_init__``)."""
        validate(self)
        if self.controller not in ("policy", "human"):
            raise fail("controller", self.controller, "one of policy, human")
        _ = self._built  # build now, never lazily inside a jit trace

    # -- what a subclass gives -------------------------------------------------------------
    def build(self) -> tuple[Scenario, SimParams]:
        raise NotImplementedError

    def observe(self, params, state: TrafficEnvState) -> jnp.ndarray:
        raise NotImplementedError

    def reward(self, params, state: TrafficEnvState, action) -> jnp.ndarray:
        """() reward of the step that led to ``state`` (``action``: the sanitised action)."""
        raise NotImplementedError

    @property
    def action_shape(self) -> tuple[int, ...]:
        """The static shape of one action."""
        raise NotImplementedError

    def action_bounds(self, params) -> tuple:
        """(low, high) of every action entry (traced under ``jit``)."""
        raise NotImplementedError

    def action_space(self, params) -> Box:
        low, high = (np.float32(b) for b in self.action_bounds(params))
        return Box(low, high, self.action_shape)

    def control(self, params, state: TrafficEnvState, action):
        """-> (traffic with the action applied to its AVs, av_accel (N,) m/s^2 or None) for the
        ``sub_steps`` steps of one action; ``action`` is sanitised (finite, in bounds)."""
        raise NotImplementedError

    def adjust(self, params, traffic: TrafficState) -> TrafficState:
        """Env rules applied after every simulator step (default: none)."""
        return traffic

    def initial_traffic(self, params) -> TrafficState:
        """The traffic an episode starts from, before the warm-up (default: ``Scenario.init``)."""
        return self.scenario.init(self.sim_params(params))

    def advance(self, sim: Simulator, params, traffic: TrafficState, key, av_accel):
        """One simulator step of ``sim`` (default: ``Simulator.step``; an env whose network
        adds rules of its own, such as a crossing, steps through them here)."""
        return sim.step(self.sim_params(params), traffic, key, av_accel)

    def eligible(self, params, traffic: TrafficState) -> jnp.ndarray:
        """(N,) bool: slots an agent row may hold (default: active AVs)."""
        return traffic.active & (traffic.kind == AV)

    def extra_info(self, params, state: TrafficEnvState) -> dict:
        return {}

    # -- shared ----------------------------------------------------------------------------
    @functools.cached_property
    def _built(self) -> tuple[Scenario, SimParams]:
        return self.build()

    @property
    def scenario(self) -> Scenario:
        return self._built[0]

    def sim_params(self, params) -> SimParams:
        return params.sim

    def check_params(self, params) -> None:
        validate(params)
        self.scenario.check_params(self.sim_params(params))

    def agent_mask(self, state: TrafficEnvState, params) -> jnp.ndarray:
        """(max_av,) bool: which agent rows hold a vehicle under control now."""
        return state.rows < state.traffic.num_slots

    def _sim_step(self, sim: Simulator, params, state: TrafficEnvState, key, av_accel):
        before = state.traffic.num_exited
        traffic = self.adjust(params, self.advance(sim, params, state.traffic, key, av_accel))
        exits = state.exits.at[state.sim_steps % self.exit_window].set(
            traffic.num_exited - before)
        return state.replace(traffic=traffic, exits=exits, sim_steps=state.sim_steps + 1)

    def _refill(self, params, state: TrafficEnvState) -> TrafficEnvState:
        rows, position = refill_rows(state.traffic, state.rows, state.row_position,
                                     self.eligible(params, state.traffic))
        return state.replace(rows=rows, row_position=position)

    def reset(self, key, params):
        n = self.scenario.num_slots
        traffic = self.adjust(params, self.initial_traffic(params))
        state = TrafficEnvState(
            traffic=traffic, t=jnp.zeros((), jnp.int32),
            rows=jnp.full(self.max_av, n, jnp.int32), row_position=jnp.zeros(self.max_av),
            exits=jnp.zeros(self.exit_window, jnp.int32), sim_steps=jnp.zeros((), jnp.int32))
        warmup = self.scenario.sim.replace(controllers=("human",))

        def body(s, k):
            return self._sim_step(warmup, params, s, k, None), None

        state, _ = jax.lax.scan(body, state, jax.random.split(key, self.warmup_steps))
        state = self._refill(params, state)
        return self.observe(params, state), state

    def step(self, key, state: TrafficEnvState, action, params):
        low, high = self.action_bounds(params)
        action, bad = finite_action(jnp.reshape(action, self.action_shape), low, high)
        traffic, av_accel = self.control(params, state, action)
        exited_before = state.traffic.num_exited
        sim = self.scenario.sim

        def body(carry, k):
            s, crashed = carry
            s = self._sim_step(sim, params, s, k, av_accel)
            return (s, crashed | jnp.any(s.traffic.collided)), None

        start = (state.replace(traffic=traffic), jnp.zeros((), bool))
        (state, crashed), _ = jax.lax.scan(body, start, jax.random.split(key, self.sub_steps))
        state = self._refill(params, state.replace(t=state.t + 1))
        traffic = state.traffic
        terminated = crashed | traffic.invalid
        obs, reward = invalid_outcome(traffic.invalid, self.observe(params, state),
                                      jnp.where(terminated, 0.0, self.reward(params, state,
                                                                              action)))
        truncated = (state.t >= self.horizon) & ~terminated
        info = {"mean_speed": metrics.mean_speed(traffic.speed, traffic.active),
                "exits": traffic.num_exited - exited_before,
                "num_vehicles": jnp.sum(traffic.active, dtype=jnp.int32),
                "collisions": traffic.num_collisions, "numerically_invalid": traffic.invalid,
                "invalid_actions": bad, "av_mask": self.agent_mask(state, params),
                **self.extra_info(params, state)}
        return obs, state, reward, terminated, truncated, info

