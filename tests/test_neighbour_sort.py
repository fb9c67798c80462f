"""The multi-lane neighbour search's one sort: the counting sort by lane against NumPy's lexsort,
and one ``sort`` in the compiled multi-lane ring step (the lane-change step and the leader search
share it)."""

import jax
import jax.numpy as jnp
import numpy as np

from trafjax.sim import neighbours, scenarios


def test_counting_sort_matches_lexsort_with_ties_and_free_slots():
    rng = np.random.default_rng(0)
    n, num_lanes = 40, 3
    scenario, params = scenarios.multilane_ring(n, num_lanes, 500.0)
    state = scenario.init(params)
    sort = jax.jit(neighbours.sort_lanes, static_argnums=0)
    for _ in range(3):
        x = rng.choice(np.arange(0.0, 500.0, 25.0), n).astype(np.float32)  # many equal positions
        lane = rng.integers(0, num_lanes, n).astype(np.int32)
        active = rng.random(n) < 0.8
        s = sort(num_lanes, state.replace(position=jnp.asarray(x), lane=jnp.asarray(lane),
                                          active=jnp.asarray(active)))
        key = np.where(active, lane, num_lanes)
        want = np.lexsort((np.arange(n), x, key))  # by lane, then position, then slot
        m = int(active.sum())
        np.testing.assert_array_equal(np.asarray(s.order)[:m], want[:m])
        np.testing.assert_array_equal(np.asarray(s.rank)[want[:m]], np.arange(m))
        np.testing.assert_array_equal(np.asarray(s.first),
                                      np.searchsorted(key[want], np.arange(num_lanes + 1)))
        upper = np.asarray(s.upper)[active]  # active vehicles at or behind each active one
        np.testing.assert_array_equal(upper, [(active & (x <= xi)).sum() for xi in x[active]])


def test_one_sort_per_multilane_step():
    scenario, params = scenarios.multilane_ring(30, 3, 600.0)
    state = scenario.init(params)
    step = jax.jit(lambda s, k: scenario.sim.step(params, s, k))
    text = step.lower(state, jax.random.PRNGKey(0)).compile().as_text()
    assert text.count(" sort(") == 1


def test_packed_lane_counts_match_numpy_in_both_packings():
    """The running lane counts (two lanes per uint32 below 2^16 slots, one above) read back by
    ``lanes_behind`` equal NumPy's cumsum of the lanes along the position order."""
    rng = np.random.default_rng(1)
    for n, num_lanes in ((50, 5), (50, 4), (2**16 + 10, 3)):
        scenario, params = scenarios.multilane_ring(30, num_lanes, 600.0)
        state = scenario.init(params)
        x = rng.uniform(0.0, 600.0, n).astype(np.float32)
        lane = rng.integers(0, num_lanes, n).astype(np.int32)
        active = rng.random(n) < 0.8
        state = state.replace(position=jnp.asarray(x), lane=jnp.asarray(lane),
                              active=jnp.asarray(active), length=jnp.full(n, 5.0))
        s = jax.jit(neighbours.sort_lanes, static_argnums=0)(num_lanes, state)
        by_position = np.lexsort((np.arange(n), np.where(active, x, np.inf)))
        lane_p = np.where(active, lane, num_lanes)[by_position]
        want = np.cumsum(lane_p[:, None] == np.arange(num_lanes), axis=0)
        q = rng.integers(1, n + 1, 200)
        for k in range(num_lanes):
            got = neighbours.lanes_behind(s.behind, jnp.asarray(q), jnp.full(q.shape, k))
            np.testing.assert_array_equal(np.asarray(got), want[q - 1, k])
        m = int(active.sum())
        key = np.where(active, lane, num_lanes)
        np.testing.assert_array_equal(np.asarray(s.order)[:m],
                                      np.lexsort((np.arange(n), x, key))[:m])
