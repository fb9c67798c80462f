"""The figure eight: the crossing's geometry and right of way (hand-built cases and a NumPy
reference of the holding rules), invariants over long random rollouts under jit (no conflict in
the crossing, no overlap, no NaN), the reward formula, the Gymnasium checker on the registered
names, bad input and no recompilation when only params change."""

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import trafjax  # noqa: F401  (registers the gymnasium envs)
from trafjax.envs import make
from trafjax.envs.rewards import desired_velocity_reward
from trafjax.sim import crossing as cr
from trafjax.sim.step import update_leaders
from trafjax.validation import ValidationError

R = 30.0


def test_geometry_hand_values():
    assert cr.figure_eight_length(R) == pytest.approx(4 * 30 + 2 * 1.5 * np.pi * 30)  # 402.74
    assert cr.figure_eight_length(R) == pytest.approx(402.743, abs=1e-3)
    minor, major = cr.figure_eight_crossings(R)
    assert (minor, major) == (30.0, pytest.approx(30 + 30 + 141.372 + 30, abs=1e-3))
    assert major - minor == pytest.approx(cr.figure_eight_length(R) / 2)  # half a lap apart


def _two_vehicles(position, speed, noise=0.0):
    """A two-human figure eight (no noise) with slot positions/speeds set by hand."""
    loop, params = cr.figure_eight(2, 0, noise=noise, av_controller="human")
    state = loop.init(params)
    state = state.replace(position=jnp.asarray(position, jnp.float32),
                          speed=jnp.asarray(speed, jnp.float32))
    return loop, params, update_leaders(loop.scenario.sim.network, params.sim.road, state)


def _run(loop, params, state, steps):
    final, (frames, conflict) = jax.jit(
        lambda s: loop.rollout(params, s, jax.random.PRNGKey(0), steps))(state)
    return np.asarray(frames.position), np.asarray(frames.speed), np.asarray(conflict)


def test_yielding_vehicle_stops_then_passes_when_the_priority_approach_clears():
    c = cr.CrossingParams()
    minor_entry, major_entry = c.minor - c.width / 2, c.major - c.width / 2
    # slot 0 creeps to the minor passage 3 m out at 1 m/s, slot 1 comes to the major one 50 m out
    # at 10 m/s: close enough (< 10 m + 10 m/s x (t_clear + 1 s)) to hold slot 0
    loop, params, state = _two_vehicles([minor_entry - 3.0, major_entry - 50.0], [1.0, 10.0])
    x, v, conflict = _run(loop, params, state, 400)
    assert not conflict.any()
    held = (v[:, 0] < 0.05) & (x[:, 0] < minor_entry)
    assert held.any(), "the yielding vehicle never stopped"
    first_stop = np.argmax(held)
    assert x[first_stop, 0] > minor_entry - 2.5  # at the line, less IDM's jam gap s0 = 2 m
    # while it waited, the priority vehicle drove through the crossing
    in_major = (x[:, 1] > major_entry) & (x[:, 1] - 5.0 < c.major + c.width / 2)
    assert (held & in_major).any()
    assert np.all(x[:first_stop + 1, 0] <= minor_entry + 1e-4)
    exit_minor = c.minor + c.width / 2 + 5.0
    passed = np.flatnonzero(x[:, 0] > exit_minor)
    assert passed.size, "the yielding vehicle never passed"
    # it went only once the priority vehicle was out of the window (beyond the major exit)
    entered = np.argmax(x[:, 0] > minor_entry)
    assert x[entered, 1] > c.major + c.width / 2
    # and the priority vehicle never braked for it
    assert np.all(np.diff(v[:first_stop, 1]) > -0.15)


def test_priority_vehicle_waits_for_an_occupied_crossing():
    c = cr.CrossingParams()
    # slot 0 stands inside the minor passage, slot 1 comes to the major one at 10 m/s, 25 m out
    loop, params, state = _two_vehicles([c.minor + 1.0, c.major - c.width / 2 - 25.0], [0.0, 10.0])
    x, v, conflict = _run(loop, params, state, 300)
    assert not conflict.any()
    assert v[5, 1] < 10.0  # it brakes for the occupied crossing
    # it enters only after slot 0's rear has left the minor passage
    entered = np.argmax(x[:, 1] > c.major - c.width / 2)
    assert entered > 0 and x[entered, 0] - 5.0 > c.minor + c.width / 2


def _held_reference(c, position, speed, active, length, veh_len=5.0):
    """Plain-NumPy loops over vehicles and pairs: which vehicles the crossing holds."""
    n = len(position)

    def inside(center, i):
        past = (position[i] - (center - c.width / 2)) % length
        return active[i] and past < c.width + veh_len

    in_minor = [inside(c.minor, i) for i in range(n)]
    in_major = [inside(c.major, i) for i in range(n)]
    minor_held, major_held = np.zeros(n, bool), np.zeros(n, bool)
    for y in range(n):
        d_y = (c.minor - c.width / 2 - position[y]) % length
        dist = d_y + c.width + veh_len
        t_clear = (np.sqrt(speed[y] ** 2 + 2 * c.clear_accel * dist) - speed[y]) / c.clear_accel
        blocked = any(in_major)
        for p in range(n):
            d_p = (c.major - c.width / 2 - position[p]) % length
            if p != y and active[p] and d_p < c.window_gap + speed[p] * (t_clear + c.accept_time):
                blocked = True
        minor_held[y] = blocked and not in_minor[y]
        major_held[y] = any(in_minor) and not in_major[y]
    return minor_held, major_held


def test_holding_rules_match_a_numpy_reference():
    loop, params = cr.figure_eight(14, 0, av_controller="human")
    c, length = params.crossing, float(params.sim.road.length)
    state = loop.init(params)
    rng = np.random.default_rng(0)
    held = jax.jit(lambda s: cr.held(c, s, length))
    for _ in range(30):
        x = np.sort(rng.uniform(0, length, 14)).astype(np.float32)
        v = rng.uniform(0, 20, 14).astype(np.float32)
        s = state.replace(position=jnp.asarray(x), speed=jnp.asarray(v))
        got = held(s)
        want = _held_reference(c, x.astype(np.float64), v.astype(np.float64), np.ones(14, bool),
                               length)
        np.testing.assert_array_equal(np.asarray(got[0]), want[0])
        np.testing.assert_array_equal(np.asarray(got[1]), want[1])


@pytest.mark.parametrize("name, generator", [("figureeight0-v0", "threefry"),
                                             ("figureeight2-v0", "threefry"),
                                             ("figureeight0-v0", "box_muller")])
def test_long_random_rollout_no_conflict_no_overlap_no_nan(name, generator):
    env, params = make(name, noise_generator=generator)
    steps, batch = 3000, 4  # 300 s, twice the horizon

    def episode(key):
        k_reset, k_run = jax.random.split(key)
        _, state = env.reset(k_reset, params)

        def body(s, k):
            k_act, k_step = jax.random.split(k)
            action = jax.random.uniform(k_act, (env.num_av,), minval=-3.0, maxval=3.0)
            _, s, r, _, _, info = env.step(k_step, s, action, params)
            t = s.traffic
            return s, (info["crossing_conflicts"], jnp.min(t.gap), r,
                       jnp.all(jnp.isfinite(t.position) & jnp.isfinite(t.speed)))

        return jax.lax.scan(body, state, jax.random.split(k_run, steps))[1]

    conflict, min_gap, reward, finite = jax.jit(jax.vmap(episode))(
        jax.random.split(jax.random.PRNGKey(3), batch))
    assert not np.asarray(conflict).any()
    assert np.asarray(min_gap).min() >= 0.0
    assert np.asarray(finite).all()
    r = np.asarray(reward)
    assert np.all((r >= 0.0) & (r <= 1.0))


def test_reward_formula_hand_values():
    on = jnp.ones(2, bool)
    assert float(desired_velocity_reward(jnp.array([20.0, 20.0]), on, 20.0)) == pytest.approx(1.0)
    assert float(desired_velocity_reward(jnp.array([0.0, 0.0]), on, 20.0)) == pytest.approx(0.0)
    # ||(20, 20)|| = 28.284, ||(10, 20) - 20|| = 10 -> (28.284 - 10) / 28.284 = 0.64645
    got = desired_velocity_reward(jnp.array([10.0, 20.0]), on, 20.0)
    assert float(got) == pytest.approx(0.646447, abs=1e-5)
    # far above v_des: clipped at 0; an inactive slot does not count
    assert float(desired_velocity_reward(jnp.array([50.0, 50.0]), on, 20.0)) == 0.0
    one = desired_velocity_reward(jnp.array([10.0, 99.0]), jnp.array([True, False]), 20.0)
    assert float(one) == pytest.approx(0.5)


def test_env_reward_is_the_formula_on_the_new_speeds_and_obs_layout():
    env, params = make("figureeight1-v0")
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    obs, state = reset(jax.random.PRNGKey(0), params)
    assert obs.shape == (28,) and env.action_space(params).shape == (7,)
    np.testing.assert_allclose(np.asarray(obs[:14]), 0.0)  # at rest
    x = np.asarray(state.traffic.position) / float(params.loop().sim.road.length)
    np.testing.assert_allclose(np.asarray(obs[14:]), x, rtol=1e-6)
    for k in range(3):
        obs, state, r, *_ = step(jax.random.PRNGKey(k), state, jnp.full(7, 2.0), params)
    v = np.asarray(state.traffic.speed, np.float64)
    want = max(20 * np.sqrt(14) - np.linalg.norm(v - 20), 0) / (20 * np.sqrt(14))
    assert float(r) == pytest.approx(want, rel=1e-5)
    np.testing.assert_allclose(np.asarray(obs[:14]), v / 30.0, rtol=1e-5)


@pytest.mark.parametrize("name", ["figureeight0-v0", "figureeight1-v0", "figureeight2-v0"])
def test_gymnasium_env_checker(name):
    env = gymnasium.make(f"trafjax/{name}")
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_bad_input_is_one_line():
    with pytest.raises(ValidationError, match="num_av"):
        make("figureeight0-v0", num_av=15)
    with pytest.raises(ValidationError, match="unknown option"):
        make("figureeight0-v0", lanes=2)
    with pytest.raises(ValidationError, match="noise_generator"):
        make("figureeight0-v0", noise_generator="mersenne")
    env, params = make("figureeight0-v0")
    with pytest.raises(ValidationError, match="radius"):
        env.check_params(params.replace(radius=1.0))
    with pytest.raises(ValidationError, match="window_gap"):
        env.check_params(params.replace(crossing=params.crossing.replace(window_gap=2.0)))
    with pytest.raises(ValidationError, match="start inside the crossing"):
        cr.figure_eight(13)  # an odd count puts a vehicle on the major crossing point


def test_no_recompilation_when_only_params_change():
    env, params = make("figureeight0-v0")
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    key = jax.random.PRNGKey(0)
    variants = [params, params.replace(radius=35.0, target_speed=15.0),
                params.replace(crossing=params.crossing.replace(accept_time=2.0, window_gap=15.0),
                               sim=params.sim.replace(noise=0.1))]
    for p in variants:
        _, s = reset(key, p)
        step(key, s, jnp.zeros(1), p)
    assert reset._cache_size() == 1 and step._cache_size() == 1
