"""PPO: GAE against a Python loop, a short learning test, seeds under vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tasks import PointMass, linear_policy_return, policy_return

from trafjax.rl.ppo import PPOConfig, make_train
from trafjax.rl.rollout import gae


def gae_loop(rewards, values, next_values, terminated, dones, gamma, lam):
    """GAE written as the textbook backward loop, one env at a time."""
    T, B = rewards.shape
    adv = np.zeros((T, B))
    for b in range(B):
        running = 0.0
        for t in reversed(range(T)):
            delta = rewards[t, b] + gamma * (1 - terminated[t, b]) * next_values[t, b] \
                - values[t, b]
            running = delta + gamma * lam * (1 - dones[t, b]) * running
            adv[t, b] = running
    return adv, adv + values


def test_gae_scan_equals_python_loop():
    rng = np.random.default_rng(0)
    T, B = 37, 4
    rewards, values, next_values = (rng.normal(size=(T, B)).astype(np.float32) for _ in range(3))
    terminated = (rng.random((T, B)) < 0.05).astype(np.float32)
    dones = np.maximum(terminated, (rng.random((T, B)) < 0.05)).astype(np.float32)
    adv, targets = gae(jnp.asarray(rewards), jnp.asarray(values), jnp.asarray(next_values),
                       jnp.asarray(terminated), jnp.asarray(dones), 0.99, 0.95)
    adv_ref, targets_ref = gae_loop(rewards, values, next_values, terminated, dones, 0.99, 0.95)
    np.testing.assert_allclose(adv, adv_ref, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(targets, targets_ref, rtol=1e-4, atol=1e-4)


SMALL = PPOConfig(total_steps=16 * 100 * 60, num_envs=16, num_steps=100, num_epochs=4,
                  num_minibatches=4, gamma=0.99, gae_lambda=0.95, lr=3e-3, reward_scale=1.0,
                  init_log_std=-0.5, policy_hidden=(32, 32), value_hidden=(32, 32))


def test_ppo_learns_point_mass():
    env = PointMass()
    params = env.default_params()
    trainer = make_train(SMALL, env, params)
    state, metrics = jax.jit(trainer)(jax.random.PRNGKey(0))
    zero = linear_policy_return(env, params, 0.0, 0.0)
    learned = float(policy_return(env, params, trainer.policy(state), jax.random.PRNGKey(99)))
    assert np.isfinite(np.asarray(metrics["policy_loss"])).all()
    assert learned > -8.0, (learned, zero)  # zero action: about -26; a = -2x - 2v: about -1.9


def test_vmap_over_seeds_and_learning_rates_compiles_once():
    env = PointMass()
    params = env.default_params()
    config = PPOConfig(total_steps=4 * 100 * 2, num_envs=4, num_steps=100, num_epochs=1,
                       num_minibatches=2, policy_hidden=(8,), value_hidden=(8,))
    trainer = make_train(config, env, params)
    traces = []

    def run(keys, lrs):
        traces.append(1)
        hp = {**trainer.default_hparams, "lr": lrs}
        return trainer.vmap_seeds(keys, {k: jnp.broadcast_to(v, (2,)) for k, v in hp.items()})

    run = jax.jit(run)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    state, _ = run(keys, jnp.array([1e-3, 1e-2]))
    state2, _ = run(keys, jnp.array([3e-3, 3e-2]))
    assert len(traces) == 1
    w = jax.tree.leaves(state.policy)[0]
    assert not np.allclose(w[0], w[1])  # different seeds and rates give different policies
    assert not np.allclose(jax.tree.leaves(state2.policy)[0], w)


@pytest.mark.parametrize("bad", [dict(num_envs=3, num_steps=3, num_minibatches=2)])
def test_config_validation(bad):
    with pytest.raises(ValueError):
        PPOConfig(**bad)
