"""The functional-env wrappers of ``trafjax.envs.base`` on a short ring-v0."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trafjax.envs import AutoReset, EpisodeStats, FrameStack, Vmap, make

HORIZON = 20
NUM_ENVS = 3


@pytest.fixture(scope="module")
def ring():
    return make("ring-v0", warmup_steps=50, horizon=HORIZON)


def zero_action(env, params, batch=()):
    return jnp.zeros(batch + env.action_space(params).shape)


def test_vmap_adds_batch_axis_and_keys_differ(ring):
    env, params = ring
    batched = Vmap(env, 8)
    obs, state = jax.jit(batched.reset)(jax.random.key(0), params)
    assert obs.shape == (8, 3) and state.length.shape == (8,)
    assert len(np.unique(state.length)) > 1
    obs, state, reward, terminated, truncated, _ = jax.jit(batched.step)(
        jax.random.key(1), state, zero_action(env, params, (8,)), params
    )
    assert obs.shape == (8, 3) and reward.shape == terminated.shape == truncated.shape == (8,)


def test_autoreset_resets_exactly_at_horizon(ring):
    env, params = ring
    inner = Vmap(env, NUM_ENVS)
    wrapped = AutoReset(inner)
    step, inner_step = jax.jit(wrapped.step), jax.jit(inner.step)
    inner_reset = jax.jit(inner.reset)  # AutoReset.reset is the inner reset
    _, state = inner_reset(jax.random.key(0), params)
    action = zero_action(env, params, (NUM_ENVS,))
    for t in range(1, HORIZON + 1):
        key = jax.random.key(t)
        obs, new_state, _, _, truncated, info = step(key, state, action, params)
        if t < HORIZON:
            assert not truncated.any()
            np.testing.assert_array_equal(new_state.t, t)
            np.testing.assert_array_equal(info["final_obs"], obs)
        state_before, state = state, new_state
    assert truncated.all()
    np.testing.assert_array_equal(state.t, 0)
    key_step, key_reset = jax.random.split(key)
    # separately compiled, so equal up to float rounding
    final_obs = inner_step(key_step, state_before, action, params)[0]
    np.testing.assert_allclose(info["final_obs"], final_obs, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(obs, inner_reset(key_reset, params)[0], rtol=1e-6, atol=1e-7)


def test_episode_stats_match_summed_rewards(ring):
    env, params = ring
    wrapped = EpisodeStats(AutoReset(Vmap(env, NUM_ENVS)))
    step = jax.jit(wrapped.step)
    _, state = jax.jit(wrapped.reset)(jax.random.key(0), params)
    action = zero_action(env, params, (NUM_ENVS,))
    total = np.zeros(NUM_ENVS, np.float32)
    for t in range(1, HORIZON + 1):
        _, state, reward, _, _, info = step(jax.random.key(t), state, action, params)
        total += np.asarray(reward)
        assert info["returned_episode"].all() == (t == HORIZON)
    np.testing.assert_allclose(info["returned_episode_return"], total, rtol=1e-5)
    np.testing.assert_array_equal(info["returned_episode_length"], HORIZON)
    np.testing.assert_array_equal(state.episode_length, 0)


def test_frame_stack_shifts_frames(ring):
    env, params = ring
    wrapped = FrameStack(env, 5)
    assert wrapped.observation_space(params).shape == (15,)
    obs, state = jax.jit(wrapped.reset)(jax.random.key(0), params)
    frames = np.asarray(obs).reshape(5, 3)
    assert obs.shape == (15,) and (frames == frames[0]).all()
    step, inner_step = jax.jit(wrapped.step), jax.jit(env.step)
    action = zero_action(env, params)
    for t in range(1, 4):
        key = jax.random.key(t)
        newest = inner_step(key, state.env_state, action, params)[0]
        new_obs, state, *_ = step(key, state, action, params)
        np.testing.assert_allclose(new_obs[-3:], newest, rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(new_obs[:-3], obs[3:])
        obs = new_obs


def test_new_params_values_compile_once(ring):
    env, params = ring
    action, traces = zero_action(env, params), 0

    def step(key, state, params):
        nonlocal traces
        traces += 1
        return env.step(key, state, action, params)

    jitted = jax.jit(step)
    _, state = jax.jit(env.reset)(jax.random.key(0), params)
    reward = jitted(jax.random.key(1), state, params)[2]
    reward_new = jitted(jax.random.key(1), state, params.replace(reward_speed=0.3))[2]
    assert traces == 1 and jitted._cache_size() == 1
    assert reward_new != reward
