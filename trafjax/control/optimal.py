"""The optimal-control bound: fuel-optimal AV speed plans behind a replayed drive.

The platoon (``scenarios.platoon``: humans on IDM, no noise, so every rollout is deterministic)
is differentiable with respect to the AVs' accelerations, so the best the AVs could do on a known
drive is found by gradient descent through the whole rollout and the fuel model: an upper bound
on what any AV controller, expert or imitated, can save there.

The control is one speed plan per AV, piecewise linear in time with a knot every ``knot_steps``
simulation steps (1 s at dt 0.1). Each AV tracks its plan dead-beat (``models.speed_to_accel``:
the acceleration that reaches the plan's next value in one step, clipped to the AV's bounds), so
while the plan is feasible the AV's acceleration is the plan's slope: one acceleration per AV per
knot interval, held over its steps. Speeds are optimised rather than accelerations because a
position is then one integral of the unknowns, not two, which conditions the gradient far
better over thousands of seconds, and because the tracker closes the loop again after the
failsafe has braked.

Objective, minimised: ``-log(MPG of all vehicles)`` plus two quadratic penalties:

- **safety**: each AV's gap below ``s_min + h_min v`` (Table 6.2's minimum space and time
  headways, the limits the Ch. 6 expert's safety filter keeps). The simulator's failsafe stays on
  as a hard guard, so no iterate can overlap; where it binds the gradient of the plan is zero,
  which is why the penalty keeps the AVs away from it.
- **distance**: the AVs' mean distance travelled (Table 6.4's distance column) short of the
  all-human baseline's by more than ``max_lag`` (m). Slower driving burns less fuel per mile
  (the RAV4 fit is most economical near 14 m/s), so without it "drive slowly" would be the
  optimum; with it the AVs travel at most about ``max_lag`` less than the humans did, which is
  what makes the bound comparable to Table 6.4's rows (the thesis's expert loses 0.6% of
  ~13.5 km, about 90 m). Only the end counts, not the way there: on the I-24 drives the
  expert itself falls up to a kilometre behind the humans mid-drive to absorb waves, and
  catches up by the end.

The rollout is a scan over chunks of ``chunk_knots`` knots, each chunk under ``jax.checkpoint``,
so the backward pass stores one state per chunk and recomputes the chunk's steps.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from trafjax.rl.optim import gradient_step
from trafjax.sim import controllers, energy, models
from trafjax.sim.scenarios import Scenario
from trafjax.sim.state import AV, HUMAN, TrafficState
from trafjax.sim.step import SimParams
from trafjax.validation import (
    NON_NEGATIVE,
    POSITIVE,
    POSITIVE_INT,
    Validated,
    ValidationError,
    checked,
    validate,
)

FUEL = energy.RAV4_V2


@dataclasses.dataclass(frozen=True)
class BoundConfig(Validated):
    """Static settings: the control grid, the remat chunks, the optimiser."""

    knot_steps: int = checked(10, POSITIVE_INT)  # simulation steps per plan knot (1 s at dt 0.1)
    chunk_knots: int = checked(20, POSITIVE_INT)  # knots per rematerialised chunk
    iterations: int = checked(300, POSITIVE_INT)  # Adam steps
    learning_rate: float = checked(0.05, POSITIVE, "m/s")  # Adam's step on knot speeds
    final_learning_rate: float = checked(0.005, POSITIVE, "m/s")  # after cosine decay
    remat: bool = True  # checkpoint each chunk (False: keep every step for the backward pass)
    # moving-average windows (knots) of the baseline speeds tried as starting plans; the one with
    # the lowest objective starts the descent (1: the baseline itself)
    start_windows: tuple[int, ...] = checked((1, 15, 31, 61), POSITIVE_INT)


@struct.dataclass
class BoundParams(Validated):
    """Traced constraint constants of the bound."""

    max_lag: float = checked(100.0, NON_NEGATIVE, "m")  # allowed shortfall of the AVs' distance
    lag_weight: float = checked(1e-2, NON_NEGATIVE, "1/m^2")
    s_min: float = checked(2.0, NON_NEGATIVE, "m")  # minimum safe gap: IDM's jam distance s0
    h_min: float = checked(0.5, NON_NEGATIVE, "s")  # minimum safe time headway (Table 6.2)
    gap_weight: float = checked(100.0, NON_NEGATIVE, "1/m^2")


class Platoon(NamedTuple):
    """A drive to optimise on: the scenario (AVs on external control), its deterministic params,
    the initial state, the horizon ``num_steps`` and the AV slots (static)."""

    scenario: Scenario
    params: SimParams
    state: TrafficState
    num_steps: int
    av_slots: tuple[int, ...]


@struct.dataclass
class Totals:
    """What one rollout sums up. Per-vehicle arrays (N,); AV arrays (K, A) per knot end."""

    gallons: jnp.ndarray  # (N,) US gal burnt over the horizon
    meters: jnp.ndarray  # (N,) m driven (sum of speed dt, as ``energy.mpg``)
    av_position: jnp.ndarray  # (K, A) m, AV front positions at the end of each knot interval
    av_speed: jnp.ndarray  # (K, A) m/s, AV speeds there
    gap_penalty: jnp.ndarray  # () m^2, mean over AV steps of relu(s_min + h_min v - gap)^2
    min_gap: jnp.ndarray  # () m, the smallest gap of any vehicle at any step
    min_av_headway: jnp.ndarray  # () s, the smallest AV time headway gap / v (v > 1 m/s)
    collisions: jnp.ndarray  # () int, vehicle-steps with a negative gap


def platoon_problem(scenario: Scenario, params: SimParams, num_steps: int,
                    av_slots=None) -> Platoon:
    """Check and set up a drive of ``num_steps`` steps: external AVs in ``av_slots`` (default:
    the scenario's ``av_mask``), the failsafe on, no noise (``ValidationError`` otherwise: the
    bound is defined for the deterministic platoon)."""
    scenario.check_params(params)
    if scenario.sim.network.topology != "platoon":
        raise ValidationError("the optimal-control bound needs a platoon scenario")
    if float(params.noise) != 0.0:
        raise ValidationError(f"noise = {float(params.noise):g}: the bound needs noise = 0 "
                              "(a deterministic rollout)")
    slots = np.flatnonzero(scenario.av_mask()) if av_slots is None else np.asarray(av_slots)
    if slots.size < 1 or not np.all((slots >= 0) & (slots < scenario.num_slots)):
        raise ValidationError(f"av_slots = {slots.tolist()}: needs at least one slot in "
                              f"[0, {scenario.num_slots})")
    if not (isinstance(num_steps, int) and num_steps >= 1):
        raise ValidationError(f"num_steps = {num_steps}: must be an integer >= 1")
    scenario = scenario.replace(sim=scenario.sim.replace(av_controller="external",
                                                         av_failsafe=True))
    state = scenario.init(params)
    is_av = jnp.zeros(scenario.num_slots, bool).at[slots].set(True)
    state = state.replace(
        kind=jnp.where(is_av, AV, HUMAN).astype(jnp.int32),
        controller=jnp.where(is_av, controllers.EXTERNAL, controllers.HUMAN_DRIVEN
                             ).astype(jnp.int32))
    return Platoon(scenario, params, state, num_steps, tuple(int(i) for i in slots))


def num_knots(problem: Platoon, config: BoundConfig) -> int:
    """Knot intervals simulated: the horizon rounded up to whole chunks (the steps beyond
    ``num_steps`` are simulated but not counted)."""
    per_chunk = config.knot_steps * config.chunk_knots
    return -(-problem.num_steps // per_chunk) * config.chunk_knots


def rollout_totals(problem: Platoon, config: BoundConfig, bound: BoundParams, plan=None,
                   human: bool = False) -> Totals:
    """Simulate the drive with the AVs tracking ``plan`` ((K + 1, A) m/s at the knot times) and
    sum fuel, distance and the safety penalty. ``human``: every AV drives as a human (the
    baseline; ``plan`` unused)."""
    validate(config)
    sim = problem.scenario.sim.replace(av_controller="human") if human else problem.scenario.sim
    params, slots, n_k = problem.params, np.asarray(problem.av_slots), num_knots(problem, config)
    dt, per = params.dt, config.knot_steps
    key = jax.random.PRNGKey(0)  # unused: noise is 0
    plan = jnp.zeros((n_k + 1, len(slots))) if plan is None else plan

    def substep(carry, j):
        state, acc, v_from, v_to, k = carry
        target = v_from + (v_to - v_from) * (j + 1) / per
        accel_av = models.speed_to_accel(target, state.speed[slots], dt, params.av_accel_min,
                                         params.av_accel_max)
        state = sim.step(params, state, key, jnp.zeros_like(state.speed).at[slots].set(accel_av))
        counted = k * per + j < problem.num_steps
        weight = counted.astype(jnp.float32)
        v, gap = state.speed[slots], state.gap[slots]
        short = jnp.maximum(bound.s_min + bound.h_min * v - gap, 0.0)
        headway = jnp.where(v > 1.0, gap / jnp.maximum(v, 1.0), jnp.inf)
        acc = dict(
            gallons=acc["gallons"] + weight * energy.gallons_per_hour(
                FUEL, state.speed, state.accel) * dt / 3600.0,
            meters=acc["meters"] + weight * state.speed * dt,
            gap_penalty=acc["gap_penalty"] + weight * jnp.sum(short**2),
            min_gap=jnp.minimum(acc["min_gap"], jnp.where(counted, jnp.min(state.gap), jnp.inf)),
            min_av_headway=jnp.minimum(acc["min_av_headway"],
                                       jnp.where(counted, jnp.min(headway), jnp.inf)),
            collisions=acc["collisions"] + counted * jnp.sum(state.collided),
        )
        return (state, acc, v_from, v_to, k), None

    def knot(carry, inputs):
        state, acc = carry
        k, v_from, v_to = inputs
        (state, acc, *_), _ = jax.lax.scan(substep, (state, acc, v_from, v_to, k),
                                           jnp.arange(per))
        return (state, acc), (state.position[slots], state.speed[slots])

    def chunk(carry, inputs):
        return jax.lax.scan(knot, carry, inputs)

    if config.remat:
        chunk = jax.checkpoint(chunk)
    n = problem.scenario.num_slots
    acc = dict(gallons=jnp.zeros(n), meters=jnp.zeros(n), gap_penalty=jnp.zeros(()),
               min_gap=jnp.full((), jnp.inf), min_av_headway=jnp.full((), jnp.inf),
               collisions=jnp.zeros((), jnp.int32))
    inputs = (jnp.arange(n_k), plan[:-1], plan[1:])
    chunked = jax.tree.map(lambda x: x.reshape(-1, config.chunk_knots, *x.shape[1:]), inputs)
    (_, acc), (position, speed) = jax.lax.scan(chunk, (problem.state, acc), chunked)
    acc["gap_penalty"] = acc["gap_penalty"] / (problem.num_steps * len(slots))
    return Totals(av_position=position.reshape(n_k, -1), av_speed=speed.reshape(n_k, -1), **acc)


def mpg_all(totals: Totals):
    """Miles per gallon of the whole platoon."""
    return jnp.sum(totals.meters) / energy.METERS_PER_MILE / jnp.sum(totals.gallons)


def distance_deficit(totals: Totals, baseline: Totals, problem: Platoon):
    """How much less the AVs travelled than in ``baseline`` (m, mean over the AV slots: Table
    6.4's distance column)."""
    slots = np.asarray(problem.av_slots)
    return jnp.mean(baseline.meters[slots]) - jnp.mean(totals.meters[slots])


def objective(totals: Totals, baseline: Totals, problem: Platoon, bound: BoundParams):
    """-log(MPG of all) + the weighted safety penalty + the weighted squared distance deficit
    beyond ``max_lag``."""
    excess = jnp.maximum(distance_deficit(totals, baseline, problem) - bound.max_lag, 0.0)
    return (-jnp.log(mpg_all(totals)) + bound.gap_weight * totals.gap_penalty
            + bound.lag_weight * excess**2)


class Bound(NamedTuple):
    """The result of ``optimise``: the baseline, the optimised plan, and the history."""

    baseline: Totals  # every AV driving as a human
    initial: Totals  # the AVs tracking the starting plan (iteration 0)
    optimal: Totals  # the AVs tracking the optimised plan
    plan: jnp.ndarray  # (K + 1, A) m/s, the iterate with the lowest objective
    history: jnp.ndarray  # (iterations,) objective of each iterate
    start: str  # which starting plan won: "average W s" or "given i"


def initial_plan(problem: Platoon, av_speed) -> jnp.ndarray:
    """(K + 1, A) knot speeds from the AVs' speeds at the end of each knot interval ((K', A),
    e.g. ``Totals.av_speed`` or a recorded controller's): the initial speed first, the ends
    padded with the last value (or cut) to K = ``av_speed``'s own length."""
    v0 = problem.state.speed[np.asarray(problem.av_slots)]
    return jnp.concatenate([v0[None], jnp.asarray(av_speed)], axis=0)


def smoothed(plan, window: int):
    """Centred moving average of ``plan`` ((K + 1, A) m/s) over ``window`` knots along time,
    the ends padded with their edge values: the same mean speed, without the oscillations."""
    kernel = jnp.ones(window) / window
    padded = jnp.pad(plan, ((window // 2, window - 1 - window // 2), (0, 0)), mode="edge")
    return jax.vmap(lambda x: jnp.convolve(x, kernel, mode="valid"), in_axes=1,
                    out_axes=1)(padded)


def optimise(problem: Platoon, config: BoundConfig | None = None,
             bound: BoundParams | None = None, starts: tuple = ()) -> Bound:
    """Adam (cosine-decayed step) on the knot speeds. The descent starts from the best (lowest
    objective) of the baseline's speeds averaged over each of ``config.start_windows`` and the
    given ``starts`` ((K + 1, A) plans, e.g. a controller's recorded speeds: the bound is then
    at least as good as that controller, up to the knot grid). Returns the iterate with the
    lowest objective (the descent is not monotone: the safety penalty is steep). One compiled
    scan. Defaults:
    ``BoundConfig()`` and ``BoundParams()``."""
    config = BoundConfig() if config is None else config
    bound = BoundParams() if bound is None else bound
    validate(config)
    validate(bound)
    baseline = jax.jit(lambda: rollout_totals(problem, config, bound, human=True))()
    schedule = optax.cosine_decay_schedule(config.learning_rate, config.iterations,
                                           config.final_learning_rate / config.learning_rate)
    tx = optax.adam(schedule)
    evaluate = jax.jit(lambda plan: rollout_totals(problem, config, bound, plan))

    def loss(plan):
        return objective(rollout_totals(problem, config, bound, plan), baseline, problem,
                         bound), None

    def descend(plan):
        def step(carry, _):
            plan, opt_state, best, best_value = carry
            new, opt_state, value, _ = gradient_step(loss, plan, opt_state, tx)
            better = value < best_value
            best = jnp.where(better, plan, best)
            return (new, opt_state, best, jnp.minimum(value, best_value)), value

        init = (plan, tx.init(plan), plan, jnp.asarray(jnp.inf))
        (_, _, best, _), history = jax.lax.scan(step, init, None, config.iterations)
        return best, history

    own = initial_plan(problem, baseline.av_speed)
    dt_knot = config.knot_steps * float(problem.params.dt)
    candidates = {f"average {w * dt_knot:g} s": smoothed(own, w) for w in config.start_windows}
    candidates.update({f"given {i}": jnp.asarray(p) for i, p in enumerate(starts)})
    for name, plan in candidates.items():
        if plan.shape != own.shape:
            raise ValidationError(f"starting plan {name}: shape {plan.shape}, needs {own.shape}")
    values = {name: float(objective(evaluate(p), baseline, problem, bound))
              for name, p in candidates.items()}
    start = min(values, key=values.get)
    plan, history = jax.jit(descend)(candidates[start])
    return Bound(baseline, evaluate(candidates[start]), evaluate(plan), plan, history, start)


def summary(totals: Totals, problem: Platoon, config: BoundConfig,
            baseline: Totals | None = None) -> dict:
    """Table 6.4's columns (distance travelled by the AVs, km; MPG of the AVs and of all) and
    the safety checks, as Python numbers; with ``baseline``, also the AVs' largest lag behind
    their own baseline positions (at whole knots) and their mean distance deficit."""
    slots = np.asarray(problem.av_slots)
    av_miles = jnp.sum(totals.meters[slots]) / energy.METERS_PER_MILE
    out = {
        "distance_km": float(jnp.mean(totals.meters[slots]) / 1000.0),
        "distance_all_km": float(jnp.mean(totals.meters) / 1000.0),
        "mpg_av": float(av_miles / jnp.sum(totals.gallons[slots])),
        "mpg_all": float(mpg_all(totals)),
        "min_gap_m": float(totals.min_gap),
        "min_av_headway_s": float(totals.min_av_headway),
        "collisions": int(totals.collisions),
    }
    if baseline is not None:
        whole = problem.num_steps // config.knot_steps
        lag = baseline.av_position[:whole] - totals.av_position[:whole]
        out["max_lag_m"] = float(jnp.max(lag))
        out["distance_deficit_m"] = float(distance_deficit(totals, baseline, problem))
    return out
