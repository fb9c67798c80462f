"""``bottleneck_single``: the capacity-restricted single-lane bottleneck of thesis Ch. 6.5.

An open single-lane road fed by an inflow above the bottleneck's capacity (the thesis's
"infinite platoon"); beyond ``start`` (12 km) the humans' desired time headway rises from 1.24 s
to ``T`` (1.4-1.8 s), which lowers the capacity there, so a queue with stop-and-go waves builds
upstream. IDM v0 35, T 1.24, a 1.3, b 2.0, noise 0.3 (Table 6.1), dt 0.1; every 25th inflow
vehicle is an AV (4%). Control and evaluation cover [0, start): AVs beyond it drive as humans.

    scenario, params = bottleneck_single(T=1.5)
    state = warm_up(scenario, params, key, steps=36000)       # 3600 s, every AV a human
    state = bottleneck_step(scenario, params, state, key, av_accel, controlled)

The position-dependent T is written into the drivers' parameters before each step (the
simulator itself knows one T per vehicle); vehicles enter at x = 0 with ``params.sim.human``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from trafjax.sim import controllers, models, scenarios
from trafjax.sim.state import TrafficState
from trafjax.sim.step import SimParams
from trafjax.validation import POSITIVE, Range, Validated, checked, fail, validate

HEADWAY = Range(0.0, 10.0)


@struct.dataclass
class BottleneckParams(Validated):
    """Traced constants of the bottleneck: the simulation's and where and how capacity drops."""

    sim: SimParams
    start: float = checked(12000.0, POSITIVE, "m")  # x_BN: the bottleneck's upstream end
    T: float = checked(1.5, HEADWAY, "s")  # humans' desired time headway beyond ``start``

    def check(self):
        if not self.start < self.sim.road.length:
            raise fail("start", self.start, f"< the road length {self.sim.road.length:g} m")


def bottleneck_single(
    T: float = 1.5,
    *,
    length: float = 14000.0,
    start: float = 12000.0,
    num_slots: int = 1200,
    inflow_rate: float = 2100.0,
    inflow_speed: float = 20.0,
    av_fraction: float = 0.04,
    dt: float = 0.1,
    noise: float = 0.3,
) -> tuple[scenarios.Scenario, BottleneckParams]:
    """The Ch. 6.5 bottleneck (defaults) or a smaller one (shorter ``length`` and ``start``,
    fewer ``num_slots``) for tests. The road starts full: vehicles evenly spaced at the
    upstream equilibrium gap for ``inflow_speed`` (one in 1/av_fraction an AV). The inflow,
    2100 veh/h, exceeds the capacity of every T in [1.4, 1.8] (about 1960 to 1600 veh/h for
    IDM at equilibrium) and stays below the upstream capacity (T 1.24: about 2160)."""
    human = {"v0": 35.0, "T": 1.24}
    scenario, sim = scenarios.open_road(
        num_slots, length, limits=((0.0, 1e3),), inflow_rate=inflow_rate,
        inflow_speed=inflow_speed, av_fraction=av_fraction, dt=dt, noise=noise, human=human,
        av_controller="external")
    h = models.IDMParams(**human)  # IDM's equilibrium gap, (s0 + v T) / sqrt(1 - (v/v0)^delta)
    gap = (h.s0 + inflow_speed * h.T) / np.sqrt(1.0 - (inflow_speed / h.v0) ** h.delta)
    num_initial = min(int(length / (gap + scenarios.VEHICLE_LENGTH)), num_slots)
    scenario = scenario.replace(num_initial=num_initial,
                                num_av=int(num_initial * av_fraction))
    params = BottleneckParams(sim=sim, start=start, T=T)
    scenario.check_params(sim)
    validate(params)
    return scenario, params


def with_bottleneck_headway(params: BottleneckParams, state: TrafficState) -> TrafficState:
    """The drivers' T set by position: ``params.T`` beyond ``start``, the upstream T before."""
    T = jnp.where(state.position >= params.start, params.T, params.sim.human.T)
    return state.replace(driver=state.driver.replace(T=T.astype(state.driver.T.dtype)))


def bottleneck_step(scenario, params: BottleneckParams, state: TrafficState, key,
                    av_accel=None, controlled=None) -> TrafficState:
    """One step of the bottleneck; ``controlled`` None: every AV drives as a human."""
    state = with_bottleneck_headway(params, state)
    if controlled is None:
        controlled = jnp.zeros(state.num_slots, bool)
        av_accel = jnp.zeros(state.num_slots)
    return controllers.step_controlled(scenario.sim, params.sim, state, key, av_accel,
                                       controlled)


def warm_up(scenario, params: BottleneckParams, key, steps: int) -> TrafficState:
    """``scenario.init`` then ``steps`` steps with every AV a human (one ``lax.scan``), the clock
    reset to 0: the congested state control starts from (3600 s = 36000 steps in Ch. 6.5)."""

    def body(traffic, k):
        return bottleneck_step(scenario, params, traffic, k), None

    traffic, _ = jax.lax.scan(body, scenario.init(params.sim), jax.random.split(key, steps))
    return traffic.replace(time=jnp.zeros_like(traffic.time))
