"""MOBIL evaluated only for the slots whose decision is due (``change_lanes(..., capacity)``):
the capacity bound against a brute-force count of due slots, the decisions equal to evaluating
every slot (also when more are eligible than the capacity holds, and under vmap with some
roads over it), and trajectories bit for bit equal to the full evaluation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trafjax.sim import highways, lane_change
from trafjax.sim.step import update_leaders


@pytest.mark.parametrize("num_slots, dt", [(1200, 0.4), (400, 0.5), (200, 0.2), (300, 0.1)])
def test_capacity_bounds_the_due_slots_of_every_step(num_slots, dt):
    lc = lane_change.LaneChangeParams()
    cap = lane_change.decision_capacity(num_slots, dt, 1.0)
    # the simulator's float32 clock, 4000 steps
    time = np.cumsum(np.full(4000, dt, np.float32), dtype=np.float32)
    due = jax.jit(jax.vmap(lambda t: jnp.sum(lane_change.decision_due(
        lc, t, jnp.float32(dt), num_slots))))(jnp.asarray(time))
    most = int(jnp.max(due))
    assert most <= cap <= most + 4  # enough, and tight
    assert abs(most - num_slots * dt) <= 6  # the golden phases spread the decisions evenly
    assert lane_change.decision_capacity(num_slots, 1.0, 1.0) == num_slots
    assert lane_change.decision_capacity(num_slots, 0.5, 0.4) == num_slots


def _bottleneck_states(steps, num_slots=160):
    """Bottleneck states (lane ends: mandatory changes) after ``steps`` steps of each of
    4 seeds, stacked (4, ...)."""
    scenario, params = highways.bottleneck(1, num_slots=num_slots, inflow=3600.0)
    sim = scenario.sim

    def run(key):
        return jax.lax.scan(lambda s, k: (sim.step(params, s, k), None), scenario.init(params),
                            jax.random.split(key, steps))[0]

    states = jax.jit(jax.vmap(run))(jax.random.split(jax.random.PRNGKey(4), 4))
    return scenario, params, states


def test_decisions_equal_full_evaluation_within_and_over_capacity():
    scenario, params, states = _bottleneck_states(300)
    net, fn = scenario.sim.network, scenario.sim.accel_fn
    rng = np.random.default_rng(0)
    # shuffle lanes and last changes so that many are eligible and many changes are wanted
    lanes_ = jnp.asarray(rng.integers(0, 4, states.lane.shape), jnp.int32)
    states = states.replace(lane=lanes_, lane_memory=states.lane_memory.replace(
        last_change=jnp.asarray(rng.uniform(-5, 0, states.lane.shape), jnp.float32)
        + states.time[:, None]))
    states = jax.vmap(lambda s: update_leaders(net, params.road, s))(states)
    eligible = jax.vmap(lambda s: lane_change._eligible(net, params, s))(states)
    counts = np.asarray(jnp.sum(eligible, axis=1))
    assert counts.min() > 5

    def decide(capacity):
        out = jax.jit(jax.vmap(lambda s: lane_change.change_lanes(fn, net, params, s,
                                                                   capacity)))(states)
        return out.lane, out.lane_memory.last_change, out.lane_memory.count

    full = decide(None)
    assert int(jnp.sum(full[2] - states.lane_memory.count)) > 0  # some changes made
    # every road over (the exact fallback); some roads over, the others within
    assert counts.min() <= int(np.median(counts)) < counts.max()
    for capacity in (3, int(np.median(counts))):
        for a, b in zip(decide(capacity), full, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("name, steps", [("i210", 500), ("merge", 600)])
def test_trajectories_equal_full_evaluation(name, steps):
    kwargs = {"length": 800.0, "num_slots": 400} if name == "i210" else {}
    scenario, params = highways.SCENARIOS[name](**kwargs)
    assert scenario.sim.lane_change_capacity < scenario.sim.network.num_slots
    full_sim = scenario.sim.replace(lane_change_capacity=None)

    def run(sim):
        def body(s, k):
            s = sim.step(params, s, k)
            return s, (s.position, s.lane, s.active, s.gap)
        return jax.jit(lambda key: jax.lax.scan(body, scenario.init(params),
                                                jax.random.split(key, steps)))

    final, frames = run(scenario.sim)(jax.random.PRNGKey(2))
    _, reference = run(full_sim)(jax.random.PRNGKey(2))
    for a, b in zip(frames, reference, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(jnp.sum(final.active)) > 20 and int(final.num_collisions) == 0


def test_merge_change_zone_holds_every_slot_that_could_change():
    """On the merge only the 50 m join (x in [600, 650) m, both lanes) is open to changes: 100
    lane-metres at 7 m a vehicle, ceil(100 / 7) + 1 = 16 slots (the simulator's capacity). Over
    a saturated ramp's episodes, with every slot's decision due every step, ``_eligible`` marks
    the active slots whose front is in the join and that fit beside it (checked against NumPy),
    never more than 16."""
    scenario, params = highways.merge(ramp_inflow=900.0)
    assert highways.change_zone_capacity(params.road) == 16 == scenario.sim.lane_change_capacity
    sim, net = scenario.sim, scenario.sim.network
    every_step = params.replace(lane_change=params.lane_change.replace(
        decision_period=params.dt, min_interval=0.0))

    def body(s, k):
        s = sim.step(params, s, k)
        return s, (s.position, s.lane, s.length, s.active,
                   lane_change._eligible(net, every_step, s))

    run = jax.jit(jax.vmap(lambda key: jax.lax.scan(body, scenario.init(params),
                                                    jax.random.split(key, 750))[1]))
    x, lane, length, active, eligible = map(np.asarray, run(jax.random.split(
        jax.random.PRNGKey(0), 3)))
    in_join = (x >= 600.0) & (x < 650.0)
    fits_beside = np.where(lane == 0, x < 700.0, (x - length >= 400.0) & (x < 650.0))
    np.testing.assert_array_equal(eligible, active & in_join & fits_beside)
    assert 0 < eligible.sum(axis=-1).max() <= 16
