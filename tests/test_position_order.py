"""The position order kept between steps on multi-lane open roads (``trafjax.sim.order``):
repairs and insertions against NumPy's lexsort, the kept order's steps bit for bit equal to
sorting afresh, no sort left in the compiled step, and a checkpoint saved before the field
existed still restores."""

import jax
import jax.numpy as jnp
import numpy as np

from trafjax.checkpoint import Checkpointer
from trafjax.sim import highways, order


def _reference(x, active):
    """Active slots by (position, slot) (NumPy), the reference for the active prefix."""
    idx = np.flatnonzero(active)
    return idx[np.lexsort((idx, x[idx]))]


def _check(slots, x, active):
    slots = np.asarray(slots)
    m = int(active.sum())
    np.testing.assert_array_equal(np.sort(slots), np.arange(len(x)))  # a permutation
    np.testing.assert_array_equal(slots[:m], _reference(x, active))  # actives first, in order


def test_repair_sorts_any_order_exactly():
    rng = np.random.default_rng(0)
    scenario, params = highways.i210(length=500.0, num_slots=60)
    state = scenario.init(params)
    repair = jax.jit(order.repair)
    for shuffle in (False, True):
        x = rng.choice(np.arange(0.0, 500.0, 10.0), 60).astype(np.float32)  # many ties
        active = rng.random(60) < 0.8
        base = np.lexsort((np.arange(60), np.where(active, x, np.inf)))
        stored = rng.permutation(60) if shuffle else base[::-1].copy()  # far from sorted
        s = repair(state.replace(position=jnp.asarray(x), active=jnp.asarray(active),
                                 position_order=jnp.asarray(stored, jnp.int32)))
        _check(s.position_order, x, active)


def test_insert_merges_entering_vehicles_at_their_places():
    rng = np.random.default_rng(1)
    n = 30
    for _ in range(5):
        x = rng.choice(np.arange(0.0, 100.0, 5.0), n).astype(np.float32)
        active = rng.random(n) < 0.6
        free = np.flatnonzero(~active)
        new_slot = np.full(4, n, np.int32)
        new = rng.random(4) < 0.7
        new_slot[: min(4, len(free))] = free[:4]
        new &= new_slot < n
        new_x = rng.choice([0.0, 5.0, 50.0], 4).astype(np.float32)  # ties with old and new
        slots = np.asarray(order.sort(_state(x, active))[0])
        key = np.where(active, x, np.inf)[slots]
        merged = order.insert(jnp.asarray(slots), jnp.asarray(key), jnp.asarray(new_slot),
                              jnp.asarray(new_x), jnp.asarray(new))
        x2, active2 = x.copy(), active.copy()
        x2[new_slot[new]] = new_x[new]
        active2[new_slot[new]] = True
        _check(merged, x2, active2)


def _state(x, active):
    scenario, params = highways.i210(length=500.0, num_slots=len(x))
    return scenario.init(params).replace(position=jnp.asarray(x), active=jnp.asarray(active))


def test_kept_order_steps_equal_sorting_afresh_and_compile_no_sort():
    scenario, params = highways.bottleneck(1, num_slots=120)
    state = scenario.init(params)

    @jax.jit
    def run(s, key):
        def body(s, k):
            s = scenario.sim.step(params, s, k)
            return s, (s.position, s.lane, s.active, s.gap)
        return jax.lax.scan(body, s, jax.random.split(key, 300))

    kept, frames = run(state, jax.random.PRNGKey(0))
    _, fresh = run(state.replace(position_order=None), jax.random.PRNGKey(0))
    for a, b in zip(frames, fresh, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(jnp.sum(kept.active)) > 50 and int(kept.num_collisions) == 0
    _check(kept.position_order, np.asarray(kept.position), np.asarray(kept.active))
    text = jax.jit(lambda s, k: scenario.sim.step(params, s, k)).lower(
        kept, jax.random.PRNGKey(1)).compile().as_text()
    assert " sort(" not in text


def test_a_checkpoint_saved_before_the_kept_order_restores(tmp_path):
    scenario, params = highways.merge(num_slots=40)
    state = scenario.init(params)
    older = state.replace(position_order=None)  # as the code before the field saved it
    ckpt = Checkpointer(tmp_path)
    try:
        ckpt.save(1, {"traffic": older})
        got = ckpt.restore({"traffic": state})["traffic"]
    finally:
        ckpt.close()
    np.testing.assert_array_equal(np.asarray(got.position), np.asarray(state.position))
    np.testing.assert_array_equal(np.asarray(got.position_order),
                                  np.asarray(state.position_order))  # the template's
