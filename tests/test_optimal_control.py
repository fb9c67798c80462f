"""The optimal-control bound (trafjax.control.optimal) on a short synthetic drive: the rollout's
sums against the simulator's own rollout and ``energy.mpg``, the gradient against a finite
difference, and a few descent steps that lower the objective with no overlap and the lag
constraint kept."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trafjax.control import optimal as oc
from trafjax.sim import energy, scenarios
from trafjax.sim.step import rollout
from trafjax.validation import ValidationError, validate

DT = 0.1
DURATION = 40.0  # s
STEPS = 400


def synthetic_drive():
    """A 40 s leader drive: 20 m/s, a smooth slowdown to 8 m/s between 10 and 20 s, back."""
    t = np.arange(0.0, DURATION + DT / 2, DT)
    dip = np.where((t > 10) & (t < 20), 0.5 * (1 - np.cos(2 * np.pi * (t - 10) / 10)), 0.0)
    speed = 20.0 - 12.0 * dip
    position = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * DT)])
    return {"time": t.astype(np.float32), "position": position.astype(np.float32),
            "speed": speed.astype(np.float32), "accel": np.gradient(speed, DT).astype(np.float32)}


@pytest.fixture(scope="module")
def problem():
    scenario, params = scenarios.platoon(synthetic_drive(), num_vehicles=10, num_av=2)
    params = params.replace(av_accel_min=-3.0, av_accel_max=1.5)  # the Ch. 6 expert's bounds
    return oc.platoon_problem(scenario, params, STEPS)


CONFIG = oc.BoundConfig(knot_steps=10, chunk_knots=5, iterations=15, learning_rate=0.1,
                        final_learning_rate=0.01, start_windows=(1,))
BOUND = oc.BoundParams(max_lag=5.0, lag_weight=1.0)


@pytest.fixture(scope="module")
def baseline(problem):
    return oc.rollout_totals(problem, CONFIG, BOUND, None, human=True)


def test_smoothed_is_a_centred_moving_average():
    plan = jnp.asarray([[0.0], [0.0], [3.0], [0.0], [0.0]])
    np.testing.assert_allclose(oc.smoothed(plan, 3)[:, 0], [0.0, 1.0, 1.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(oc.smoothed(jnp.full((7, 2), 4.0), 4), 4.0, atol=1e-6)


def test_baseline_sums_match_the_simulators_rollout(problem, baseline):
    """Fuel and distance summed inside the chunked scan = ``energy.mpg`` on ``rollout`` frames."""
    sim = problem.scenario.sim.replace(av_controller="human")
    _, frames = rollout(sim, problem.params, problem.state, jax.random.PRNGKey(0),
                        problem.num_steps)
    expected = energy.mpg(energy.RAV4_V2, frames.speed, frames.accel, DT)
    assert float(oc.mpg_all(baseline)) == pytest.approx(float(expected), rel=1e-5)
    np.testing.assert_allclose(baseline.meters, jnp.sum(frames.speed, 0) * DT, rtol=1e-5)
    slots = np.asarray(problem.av_slots)
    np.testing.assert_allclose(baseline.av_position[-1], frames.position[-1, slots], rtol=1e-6)
    assert int(baseline.collisions) == 0


def test_av_slots_are_driven_by_the_plan():
    """AVs in slots the scenario itself has no AVs in (``av_slots``) still follow the plan."""
    scenario, params = scenarios.platoon(synthetic_drive(), num_vehicles=10, num_av=0)
    problem = oc.platoon_problem(scenario, params, STEPS, av_slots=(9, 4))
    config = dataclasses.replace(CONFIG, knot_steps=10, chunk_knots=40)
    totals = oc.rollout_totals(problem, config, BOUND, jnp.full((41, 2), 15.0))
    np.testing.assert_allclose(totals.av_speed[-1], 15.0, atol=1e-3)


def test_tracking_the_baselines_speeds_reproduces_it(problem, baseline):
    """The AVs tracking their own baseline speeds (1 s knots) stay within centimetres of it; the
    fuel differs by about 1% (holding each acceleration over 1 s rounds off the humans' sharpest
    braking in this drive's 2.4 m/s^2 slowdown)."""
    plan = oc.initial_plan(problem, baseline.av_speed)
    totals = oc.rollout_totals(problem, CONFIG, BOUND, plan)
    assert abs(oc.summary(totals, problem, CONFIG, baseline)["max_lag_m"]) < 0.5
    assert float(oc.mpg_all(totals)) == pytest.approx(float(oc.mpg_all(baseline)), rel=2e-2)


def test_gradient_matches_a_finite_difference(problem, baseline):
    plan = oc.initial_plan(problem, baseline.av_speed)
    # a smooth direction (one slow oscillation per AV), so that the perturbed plans stay inside
    # the acceleration bounds and away from the kinks of the fuel floor
    t = jnp.linspace(0.0, 1.0, plan.shape[0])[:, None]
    direction = jnp.sin(2 * jnp.pi * t + jnp.arange(plan.shape[1]))

    def value(p):
        return oc.objective(oc.rollout_totals(problem, CONFIG, BOUND, p), baseline, problem,
                            BOUND)

    grad = jax.jit(jax.grad(value))(plan)
    eps = 0.05
    f = jax.jit(value)
    fd = (f(plan + eps * direction) - f(plan - eps * direction)) / (2 * eps)
    ad = jnp.vdot(grad, direction)
    assert float(ad) == pytest.approx(float(fd), rel=2e-2)
    no_remat = dataclasses.replace(CONFIG, remat=False)
    grad_plain = jax.jit(jax.grad(lambda p: oc.objective(oc.rollout_totals(
        problem, no_remat, BOUND, p), baseline, problem, BOUND)))(plan)
    np.testing.assert_allclose(grad, grad_plain, rtol=1e-4, atol=1e-7)


def test_descent_lowers_fuel_without_overlap_and_keeps_the_distance(problem):
    bound = oc.optimise(problem, CONFIG, BOUND)
    first, last = bound.history[0], bound.history[-1]
    assert np.all(np.isfinite(bound.history))
    assert float(last) < float(first) - 1e-3
    best = oc.objective(bound.optimal, bound.baseline, problem, BOUND)  # the best iterate kept
    assert float(best) == pytest.approx(float(np.min(bound.history)), abs=1e-5)
    assert float(oc.mpg_all(bound.optimal)) > float(oc.mpg_all(bound.initial))
    assert float(oc.mpg_all(bound.optimal)) > float(oc.mpg_all(bound.baseline))
    result = oc.summary(bound.optimal, problem, CONFIG, bound.baseline)
    assert result["collisions"] == 0 and result["min_gap_m"] > 0.0
    assert result["distance_deficit_m"] <= BOUND.max_lag + 0.5


def test_refuses_a_noisy_or_a_ring_scenario():
    scenario, params = scenarios.platoon(synthetic_drive(), num_vehicles=10, num_av=2,
                                         noise=0.2)
    with pytest.raises(ValidationError, match="noise"):
        oc.platoon_problem(scenario, params, STEPS)
    ring, ring_params = scenarios.ring(5, num_av=1, noise=0.0)
    with pytest.raises(ValidationError, match="platoon"):
        oc.platoon_problem(ring, ring_params, STEPS)
    with pytest.raises(ValidationError, match="av_slots"):
        oc.platoon_problem(scenario, params.replace(noise=0.0), STEPS, av_slots=[10])
    with pytest.raises(ValidationError, match="knot_steps"):
        validate(oc.BoundConfig(knot_steps=0))
