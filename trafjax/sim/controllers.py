"""Per-vehicle controllers: which controller drives each vehicle slot.

Every slot carries ``TrafficState.controller`` (N,) int32, an index into ``CONTROLLERS``:

- ``human`` (0): the simulator's human car-following model with noise (also for AVs that drive
  as humans, e.g. during a warm-up);
- ``external`` (1): the acceleration comes from the caller (an RL action, ``av_accel``);
- ``follower_stopper`` (2): FollowerStopper (thesis eq. 5.1, ``models.follower_stopper_speed``);
- ``pi_saturation`` (3): PI with saturation (``models.pi_saturation_speed``).

The *set* of controllers a simulator computes is static (``Simulator.controller_set``), so a
branch no slot can use is never traced: the all-human ring computes the human model only. A slot
whose controller is not in the set drives with the human model. Non-human controllers are
clipped to [av_accel_min, av_accel_max] and then capped by the AV failsafe.
"""

from __future__ import annotations

import typing
from typing import Any, Literal

import jax.numpy as jnp

from trafjax.sim import models
from trafjax.sim.state import AV, TrafficState

ControllerName = Literal["human", "external", "follower_stopper", "pi_saturation"]
CONTROLLERS: tuple[str, ...] = typing.get_args(ControllerName)
"""Controller names; a slot's ``TrafficState.controller`` is an index into this tuple."""
HUMAN_DRIVEN, EXTERNAL, FOLLOWER_STOPPER, PI_SATURATION = range(len(CONTROLLERS))


def controller_id(name: str) -> int:
    """Index of controller ``name`` in ``CONTROLLERS``."""
    return CONTROLLERS.index(name)


def _external(params, state: TrafficState, external):
    if external is None:
        raise ValueError("the 'external' controller needs av_accel in step()")
    accel = jnp.broadcast_to(jnp.asarray(external, jnp.float32), state.speed.shape)
    return jnp.clip(accel, params.av_accel_min, params.av_accel_max), state.pi


def _follower_stopper(params, state: TrafficState, external):
    del external
    v = state.speed
    v_cmd = models.follower_stopper_speed(params.follower_stopper, v, state.leader_speed,
                                          state.gap)
    return models.speed_to_accel(v_cmd, v, params.dt, params.av_accel_min,
                                 params.av_accel_max), state.pi


def _pi_saturation(params, state: TrafficState, external):
    """PI with saturation; its speed memory (``PIState``) advances for every slot."""
    del external
    v, pi = state.speed, state.pi
    h = pi.history.shape[-1]
    history = pi.history.at[:, pi.count % h].set(v)
    v_mean = jnp.sum(history, axis=-1) / jnp.minimum(pi.count + 1, h)
    v_cmd = models.pi_saturation_speed(params.pi, v_mean, pi.v_cmd, state.leader_speed,
                                       state.gap, v)
    accel = models.speed_to_accel(v_cmd, v, params.dt, params.av_accel_min, params.av_accel_max)
    return accel, pi.replace(history=history, count=pi.count + 1, v_cmd=v_cmd)


CONTROLLER_FNS = {"external": _external, "follower_stopper": _follower_stopper,
                  "pi_saturation": _pi_saturation}
"""Name -> fn(params, state, external) -> (accel (N,) m/s^2, PIState) of the non-human ones."""


def controlled_accel(names: tuple[str, ...], params: Any, state: TrafficState, external,
                     failsafe: bool):
    """Accelerations (m/s^2) of the slots driven by the non-human controllers ``names``.

    ``params``: ``SimParams``; ``external``: (N,) or scalar, read by ``external`` slots.
    -> (accel (N,), driven (N,) bool: the slot's controller is one of ``names``, PIState).
    With ``failsafe`` the accelerations are capped by the safe velocity on the gap beyond
    ``params.failsafe_gap`` (touching is not a margin).
    """
    accel = jnp.zeros_like(state.speed)
    driven = jnp.zeros(state.speed.shape, bool)
    pi = state.pi
    for name in names:
        a, pi_new = CONTROLLER_FNS[name](params, state, external)
        if name == "pi_saturation":
            pi = pi_new
        mine = state.controller == controller_id(name)
        accel = jnp.where(mine, a, accel)
        driven = driven | mine
    if failsafe:
        accel = models.apply_failsafe(accel, state.speed, state.leader_speed,
                                      state.gap - params.failsafe_gap, params.dt)
    return accel, driven, pi


def step_controlled(sim, sim_params, state: TrafficState, key, av_accel, controlled):
    """One step in which only the AV slots in ``controlled`` (N,) bool take ``av_accel``; every
    other AV drives as a human this step (and stays an AV). ``sim`` is the ``Simulator``,
    ``sim_params`` its ``SimParams``, ``av_accel`` (N,) m/s^2."""
    drive = jnp.where(controlled & (state.kind == AV), controller_id(sim.av_controller),
                      HUMAN_DRIVEN)
    return sim.step(sim_params, state.replace(controller=drive.astype(jnp.int32)), key, av_accel)
