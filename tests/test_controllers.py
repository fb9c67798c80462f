"""Per-vehicle controllers (``sim/controllers.py``), the inflow's AV rule and the fused normal
generator (``sim/noise.py``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.extend.random import threefry2x32_p
from scipy import stats

from trafjax.envs.hrl_traffic import HighwayHRLEnv
from trafjax.sim import controllers, models, noise, scenarios
from trafjax.sim.state import AV
from trafjax.sim.step import inflow_is_av
from trafjax.validation import ValidationError

C = controllers
MIXED = {0: C.EXTERNAL, 7: C.FOLLOWER_STOPPER, 14: C.PI_SATURATION}  # slot -> controller


def _mixed_ring(**sim_options):
    """A 22-vehicle ring in stop-and-go traffic whose slots 0, 7, 14 are driven by the external
    action, FollowerStopper and PI; the others by IDM."""
    scenario, params = scenarios.ring(22, 0, 260.0, av_controller="human", **sim_options)
    state = scenario.warm_start(params, jax.random.PRNGKey(3), 600)
    controller = np.zeros(22, np.int32)
    for slot, c in MIXED.items():
        controller[slot] = c
    return scenario, params, state.replace(controller=jnp.asarray(controller))


def test_controller_set_is_static_and_checked():
    def sim(**kw):
        return scenarios.ring(av_controller=kw.pop("av", "external"), num_av=1, **kw)[0].sim

    assert sim(av="human").controller_set == ("human",)
    assert sim().controller_set == ("human", "external")
    assert sim(controllers=("pi_saturation", "external")).controller_set == (
        "human", "external", "pi_saturation")
    with pytest.raises(ValidationError, match="controllers"):
        sim(controllers=("human", "mpc"))
    with pytest.raises(ValidationError, match="noise_generator"):
        sim(noise_generator="ziggurat")


def test_each_slot_is_driven_by_its_own_controller():
    scenario, params, state = _mixed_ring(controllers=tuple(C.CONTROLLERS))
    sim, key = scenario.sim, jax.random.PRNGKey(0)
    external = jnp.full(22, 0.3)
    new = jax.jit(lambda s: sim.step(params, s, key, external))(state)
    human = jax.jit(lambda s: scenario.sim.replace(controllers=("human",)).step(params, s, key))(
        state)
    v, vl, gap, dt = (np.asarray(x, np.float64) for x in
                      (state.speed, state.leader_speed, state.gap, params.dt))
    lo, hi = params.av_accel_min, params.av_accel_max

    def failsafe(a, i):
        return float(models.apply_failsafe(a, v[i], vl[i], gap[i] - params.failsafe_gap, dt))

    fs = models.follower_stopper_speed(params.follower_stopper, v[7], vl[7], gap[7])
    expect = {0: failsafe(0.3, 0), 7: failsafe(np.clip((fs - v[7]) / dt, lo, hi), 7)}
    # PI's first command: its speed memory holds only the current speed
    pi = models.pi_saturation_speed(params.pi, v[14], 0.0, vl[14], gap[14], v[14])
    expect[14] = failsafe(np.clip((pi - v[14]) / dt, lo, hi), 14)
    for slot, a in expect.items():
        assert float(new.accel[slot]) == pytest.approx(max(a, -v[slot] / dt), abs=1e-5), slot
    others = np.setdiff1d(np.arange(22), list(MIXED))
    np.testing.assert_array_equal(np.asarray(new.accel)[others], np.asarray(human.accel)[others])
    assert int(new.pi.count) == 1 and float(new.pi.v_cmd[14]) == pytest.approx(float(pi), rel=1e-5)


def test_controllers_outside_the_set_drive_as_humans_and_cost_nothing():
    scenario, params, state = _mixed_ring()  # av_controller human: the set is ("human",)
    sim, key = scenario.sim, jax.random.PRNGKey(0)
    as_set = sim.step(params, state, key)
    all_human = sim.step(params, state.replace(controller=jnp.zeros(22, jnp.int32)), key)
    np.testing.assert_array_equal(np.asarray(as_set.accel), np.asarray(all_human.accel))
    # the all-human step never reads the controller array: no branch of it is traced
    leaves, _ = jax.tree.flatten(state)
    index = next(i for i, x in enumerate(leaves) if x is state.controller)
    jaxpr = jax.make_jaxpr(lambda ls: sim.step(params, jax.tree.unflatten(
        jax.tree.structure(state), ls), key))(leaves).jaxpr
    var = jaxpr.invars[index]
    assert not any(var in e.invars for e in jaxpr.eqns)
    mixed = scenario.sim.replace(controllers=tuple(C.CONTROLLERS))
    count = len(jax.make_jaxpr(lambda s: mixed.step(params, s, key, 0.0))(state).jaxpr.eqns)
    assert len(jaxpr.eqns) < count


def test_mixed_ring_invariants_and_no_recompilation():
    scenario, params, state = _mixed_ring(controllers=tuple(C.CONTROLLERS))
    traces = []

    def run(s, key):
        traces.append(1)

        def body(s, k):
            s = scenario.sim.step(params, s, k, jnp.zeros(22))
            return s, (s.speed, s.gap)

        return jax.lax.scan(body, s, jax.random.split(key, 500))

    run = jax.jit(run)
    final, (speed, gap) = run(state, jax.random.PRNGKey(1))
    reassigned = state.replace(controller=jnp.roll(state.controller, 3))
    final2, _ = run(reassigned, jax.random.PRNGKey(1))
    assert len(traces) == 1  # the assignment is traced, not static
    assert not np.allclose(np.asarray(final.speed), np.asarray(final2.speed))
    assert np.all(np.isfinite(np.asarray(speed))) and np.all(np.asarray(speed) >= 0.0)
    assert np.all(np.asarray(gap) > 0.0) and int(final.num_collisions) == 0


# ------------------------------------------------------------------------- inflow


def test_inflow_av_rule_is_every_kth_vehicle():
    k = jnp.arange(1, 5001)
    for m in range(1, 101):
        got = np.asarray(inflow_is_av(k, jnp.float32(1.0 / m)))
        np.testing.assert_array_equal(got, np.asarray(k) % m == 0, err_msg=f"1 in {m}")
    assert not np.asarray(inflow_is_av(k, 0.0)).any()
    # 30%: floor(3k/10) AVs among the first k, never two in a row
    got = np.asarray(inflow_is_av(k, jnp.float32(0.3)))
    np.testing.assert_array_equal(np.cumsum(got), (3 * np.asarray(k)) // 10)
    assert not np.any(got[1:] & got[:-1])


def test_inflow_avs_get_the_simulators_av_controller():
    scenario, params = scenarios.open_road(num_slots=120, inflow_rate=3000.0, av_fraction=0.25,
                                           av_controller="follower_stopper")
    state = scenario.init(params)
    state, _ = jax.jit(lambda s: jax.lax.scan(
        lambda s, k: (scenario.sim.step(params, s, k), None), s,
        jax.random.split(jax.random.PRNGKey(0), 200)))(state)  # 80 s: nobody has left
    inserted = int(state.num_inserted)
    assert 30 < inserted < 120 and int(state.num_exited) == 0
    order = 120 - np.arange(1, inserted + 1)  # the k-th vehicle took slot N - k
    is_av = np.arange(1, inserted + 1) % 4 == 0
    np.testing.assert_array_equal(np.asarray(state.kind)[order] == AV, is_av)
    expect = np.where(is_av, C.FOLLOWER_STOPPER, C.HUMAN_DRIVEN)
    np.testing.assert_array_equal(np.asarray(state.controller)[order], expect)


def test_highway_controls_exactly_its_five_avs():
    env = HighwayHRLEnv(warmup_steps=800)
    p = env.default_params()
    _, state = jax.jit(env.reset)(jax.random.PRNGKey(0), p)
    s = state.traffic
    is_av = np.asarray(s.active & (s.kind == AV))
    assert is_av.sum() > 5  # more AVs than the policy controls
    assert np.all(np.asarray(s.controller)[is_av] == C.EXTERNAL)  # as the inflow made them
    slots, valid = env.controlled(s)
    key = jax.random.PRNGKey(1)
    _, s2, *_ = jax.jit(env.step)(key, state, -jnp.ones(5), p)
    t = s2.traffic
    ctrl = np.zeros(env.num_slots, bool)
    ctrl[np.asarray(slots)[np.asarray(valid)]] = True
    assert np.array_equal(np.asarray(t.controller)[np.asarray(s.active)] == C.EXTERNAL,
                          ctrl[np.asarray(s.active)])
    # the uncontrolled AVs drove as humans: as in the same step with no AV controlled
    human = env.scenario.sim.step(p.sim, s.replace(controller=jnp.zeros_like(s.controller)), key,
                                  jnp.zeros(env.num_slots))
    free = is_av & ~ctrl
    np.testing.assert_allclose(np.asarray(t.accel)[free], np.asarray(human.accel)[free],
                               rtol=1e-5, atol=1e-6)  # jit vs eager rounding
    assert np.all(np.asarray(t.accel)[ctrl] <= -0.5 + 1e-5)
    assert np.array_equal(np.asarray(t.kind)[np.asarray(s.active)],
                          np.asarray(s.kind)[np.asarray(s.active)])


# -------------------------------------------------------------------------- noise


def test_unrolled_threefry_is_jaxs_hash():
    k1, k2 = jnp.uint32(0x12345678), jnp.uint32(0x9ABCDEF0)
    x1 = jnp.arange(1000, dtype=jnp.uint32)
    x2 = x1 * jnp.uint32(2654435761)
    ours = noise.threefry2x32(k1, k2, x1, x2)
    theirs = threefry2x32_p.bind(k1, k2, x1, x2)
    for a, b in zip(ours, theirs, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_box_muller_normals_are_standard_normal():
    n = 1 << 18
    z = np.asarray(jax.jit(lambda k: noise.normal(k, (n,)))(jax.random.PRNGKey(0)), np.float64)
    assert stats.kstest(z, "norm").pvalue > 1e-3
    assert abs(z.mean()) < 5.0 / np.sqrt(n) and abs(z.var() - 1.0) < 5.0 * np.sqrt(2.0 / n)
    assert abs(stats.skew(z)) < 0.02 and abs(stats.kurtosis(z)) < 0.04
    assert np.abs(z).max() <= np.sqrt(-2.0 * np.log(2.0 ** -23)) + 1e-5  # tails cut at 5.65
    # the two draws of one hash (i and n/2 + i) are independent, not merely uncorrelated
    c, s = z[: n // 2], z[n // 2:]
    for a, b in ((c, s), (c**2, s**2), (np.abs(c), np.abs(s))):
        assert abs(np.corrcoef(a, b)[0, 1]) < 0.01
    # ... and so are the draws of different keys (a vmapped batch of 22-vehicle rings)
    keys = jax.random.split(jax.random.PRNGKey(1), 4096)
    batch = np.asarray(jax.jit(jax.vmap(lambda k: noise.normal(k, (22,))))(keys), np.float64)
    np.testing.assert_allclose(batch[5], np.asarray(noise.normal(keys[5], (22,))),
                               rtol=1e-6, atol=1e-6)  # one ring's draws, jit vs eager
    assert stats.kstest(batch.reshape(-1), "norm").pvalue > 1e-3
    corr = np.corrcoef(batch.T)[np.triu_indices(22, 1)]
    assert np.abs(corr).max() < 5.0 / np.sqrt(4096)
    assert noise.normal(keys[0], (3, 5)).shape == (3, 5)


def test_threefry_generator_is_jax_random_normal():
    scenario, params = scenarios.ring(22, 0, 260.0, av_controller="human",
                                      noise_generator="threefry")
    state, key = scenario.init(params), jax.random.PRNGKey(4)
    quiet = params.replace(noise=0.0)
    diff = scenario.sim.human_accel(params, state, key) - scenario.sim.human_accel(
        quiet, state, key)
    expect = jnp.sqrt(params.dt) * params.noise * jax.random.normal(key, (22,))
    np.testing.assert_allclose(np.asarray(diff), np.asarray(expect), atol=1e-6)
