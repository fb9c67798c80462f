"""CHER's cooperative gradient: autodiff against finite differences; lambda = 0 is HRL."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trafjax.hrl import cher

IDX = (0, 1)


def manager_policy(params, obs):
    return jnp.tanh(obs @ params["w"] + params["b"])


def manager_q(obs, goal):
    return -jnp.sum((goal - 0.3 * obs[:, :2]) ** 2, axis=-1)


def worker_q(obs, goal, action):
    return -jnp.sum((action - 0.5 * goal) ** 2, axis=-1) + 0.1 * jnp.sum(obs * obs, axis=-1)


def example():
    k = jax.random.split(jax.random.PRNGKey(0), 6)
    params = {"w": jax.random.normal(k[0], (3, 2)) * 0.5, "b": jax.random.normal(k[1], (2,))}
    batch = {"meta_obs": jax.random.normal(k[2], (4, 3)), "obs": jax.random.normal(k[3], (4, 3)),
             "next_obs": jax.random.normal(k[4], (4, 3)),
             "action": jax.random.normal(k[5], (4, 2))}
    return params, batch


@pytest.mark.parametrize("relative", [True, False])
def test_cooperative_gradient_matches_finite_differences(relative):
    params, batch = example()
    lam = 0.7

    def coop(p):  # lambda [r_w + Q_w] as a function of the manager's parameters
        goal = manager_policy(p, batch["meta_obs"])
        return lam * jnp.mean(cher.cooperative_term(goal, batch, worker_q, IDX, relative))

    with jax.enable_x64(True):
        p64 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), params)
        b64 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), batch)
        batch.update(b64)
        grad = jax.grad(coop)(p64)
        eps = 1e-6
        for name in ("w", "b"):
            flat = np.asarray(p64[name]).ravel()
            fd = np.zeros_like(flat)
            for i in range(flat.size):
                up, down = flat.copy(), flat.copy()
                up[i] += eps
                down[i] -= eps
                f_up = coop({**p64, name: jnp.asarray(up.reshape(p64[name].shape))})
                f_down = coop({**p64, name: jnp.asarray(down.reshape(p64[name].shape))})
                fd[i] = (float(f_up) - float(f_down)) / (2 * eps)
            np.testing.assert_allclose(np.asarray(grad[name]).ravel(), fd, rtol=1e-6, atol=1e-9)
            assert np.abs(fd).max() > 1e-3  # the cooperative term does move the manager


def test_lambda_zero_is_the_hrl_manager_update():
    params, batch = example()

    def hrl(p):
        return -jnp.mean(manager_q(batch["meta_obs"], manager_policy(p, batch["meta_obs"])))

    g_cher = jax.grad(cher.manager_actor_loss)(params, manager_policy, manager_q, worker_q, batch,
                                               0.0, IDX, True)
    g_hrl = jax.grad(hrl)(params)
    for a, b in zip(jax.tree.leaves(g_cher), jax.tree.leaves(g_hrl), strict=True):
        np.testing.assert_array_equal(a, b)
    g_coop = jax.grad(cher.manager_actor_loss)(params, manager_policy, manager_q, worker_q,
                                               batch, 0.5, IDX, True)
    assert not np.allclose(g_coop["w"], g_hrl["w"])


def test_relative_worker_goal_adds_the_state_once():
    meta = jnp.array([[1.0, 2.0, 9.0]])
    obs = jnp.array([[1.5, 1.0, 9.0]])
    g = jnp.array([[0.5, 0.5]])
    # g_t = s_0 + g - s_t = [1 + 0.5 - 1.5, 2 + 0.5 - 1] = [0, 1.5]
    np.testing.assert_allclose(cher.worker_goal(meta, g, obs, IDX, True), [[0.0, 1.5]])
    np.testing.assert_allclose(cher.worker_goal(meta, g, obs, IDX, False), g)


@pytest.mark.parametrize("value, grows", [(-10.0, True), (5.0, False)])
def test_dynamic_lambda_moves_towards_delta(value, grows):
    import optax

    tx = optax.adam(3e-4)
    log_lambda = jnp.float32(cher.INITIAL_LOG_LAMBDA)
    state = tx.init(log_lambda)
    worker_value = jnp.full(8, value)
    for _ in range(5):
        log_lambda, state = cher.update_log_lambda(log_lambda, state, worker_value, -2.0, tx)
    # below delta = -2 the worker needs more help: lambda grows; above it, lambda shrinks
    assert (float(log_lambda) > cher.INITIAL_LOG_LAMBDA) == grows
    assert float(log_lambda) != cher.INITIAL_LOG_LAMBDA
