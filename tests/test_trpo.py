"""TRPO: conjugate gradient, the trust-region step, the linear feature baseline, and a short
learning test on the point-mass task."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

from tasks import PointMass  # noqa: E402

from trafjax.rl import baseline  # noqa: E402
from trafjax.rl import networks as nets  # noqa: E402
from trafjax.rl.trpo import (  # noqa: E402
    TRPOConfig,
    conjugate_gradient,
    episode_steps,
    make_train,
    natural_gradient_step,
)

MAX_KL = 0.01


def test_conjugate_gradient_solves_spd_system():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(10, 10))
    a = m @ m.T + np.eye(10)
    b = rng.normal(size=10)
    x = jax.jit(lambda b: conjugate_gradient(lambda v: jnp.asarray(a, jnp.float32) @ v, b, 30))(
        jnp.asarray(b, jnp.float32))
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(a, b), atol=1e-4)


NET = nets.GaussianPolicy((32, 32), 1)


@jax.jit
def _policy_batch(key):
    """Policy params, a batch of obs (512, 2) and actions sampled from ``NET``."""
    k_init, k_obs, k_act = jax.random.split(key, 3)
    params = NET.init(k_init, jnp.zeros(2))
    obs = jax.random.normal(k_obs, (512, 2))
    mean, log_std = NET.apply(params, obs)
    return params, obs, nets.sample_gaussian(k_act, mean, log_std)


@jax.jit
def _trust_region_step(params, obs, raw, adv):
    return natural_gradient_step(NET.apply, params, obs, raw, adv, MAX_KL, 0.1, 10, 0.8, 10)


def test_trust_region_step_respects_kl_or_keeps_params():
    params, obs, raw = _policy_batch(jax.random.PRNGKey(1))
    adv = -((raw[:, 0] + obs[:, 0]) ** 2)  # prefers a = -x
    adv = (adv - adv.mean()) / adv.std()
    new_params, info = _trust_region_step(params, obs, raw, adv)
    kl = jnp.mean(nets.gaussian_kl(*NET.apply(params, obs), *NET.apply(new_params, obs)))
    assert float(info["line_search_accepted"]) == 1.0
    assert float(info["surrogate_improvement"]) > 0.0
    assert 0.0 < float(kl) <= MAX_KL * 1.001
    np.testing.assert_allclose(float(info["kl"]), float(kl), rtol=1e-3)

    same_params, info = _trust_region_step(params, obs, raw, jnp.zeros_like(adv))
    assert float(info["line_search_accepted"]) == 0.0
    assert float(info["kl"]) == 0.0
    for old, new in zip(jax.tree.leaves(params), jax.tree.leaves(same_params), strict=True):
        np.testing.assert_array_equal(np.asarray(old), np.asarray(new))


def test_episode_steps_from_done_flags():
    dones = jnp.array([[False, False], [True, False], [False, False], [False, True]])
    t, end = episode_steps(jnp.array([5, 0]), dones)
    np.testing.assert_array_equal(np.asarray(t), [[5, 0], [6, 1], [0, 2], [1, 3]])
    np.testing.assert_array_equal(np.asarray(end), [2, 0])


def test_linear_baseline_recovers_linear_target():
    rng = np.random.default_rng(2)
    obs = jnp.asarray(rng.uniform(-2.0, 2.0, size=(4000, 3)), jnp.float32)
    t = jnp.asarray(rng.integers(0, 3000, size=4000))
    feats = baseline.features(obs, t)
    assert feats.shape == (4000, baseline.num_features(3))
    w_true = jnp.asarray(rng.normal(size=baseline.num_features(3)), jnp.float32)
    target = baseline.predict(w_true, feats)
    w = jax.jit(baseline.fit)(feats, target)
    assert _rms(baseline.predict(w, feats) - target) < 1e-4 * float(jnp.std(target))
    # float32 normal equations with the cubic time features: the weights to about 0.1
    np.testing.assert_allclose(np.asarray(w), np.asarray(w_true), atol=0.15)

    feats = baseline.features(jnp.full_like(obs, 0.5), t)  # collinear columns: X^T X singular
    target = baseline.predict(w_true, feats)
    w = baseline.fit(feats, target)
    assert bool(jnp.all(jnp.isfinite(w)))
    assert _rms(baseline.predict(w, feats) - target) < 1e-4 * float(jnp.std(target))


def _rms(x):
    return float(jnp.sqrt(jnp.mean(x**2)))


def _train(config):
    env = PointMass()
    trainer = make_train(config, env, env.default_params())
    _, metrics = jax.jit(lambda k: trainer(k))(jax.random.PRNGKey(0))
    return jax.tree.map(np.asarray, metrics)


def test_trpo_learns_point_mass():
    metrics = _train(TRPOConfig(total_steps=15 * 16 * 200, num_envs=16, num_steps=200,
                                gamma=0.99, max_kl=MAX_KL))
    returns = metrics["mean_return"]
    # the initial policy (std 1) scores about -400, the zero action -26, a = -2x - 2v about -1.9
    assert returns[-3:].mean() > -10.0
    assert returns[-3:].mean() > returns[0] + 100.0
    assert np.all(metrics["kl"] <= MAX_KL * 1.001)
    assert metrics["line_search_accepted"].mean() > 0.5
    assert np.all(np.isfinite(metrics["baseline_loss"]))


def test_trpo_value_baseline_vmaps_over_seeds_and_max_kl():
    env = PointMass()
    config = TRPOConfig(total_steps=2 * 4 * 100, num_envs=4, num_steps=100, gamma=0.99,
                        gae_lambda=0.97, baseline="value", value_hidden=(16,))
    trainer = make_train(config, env, env.default_params())
    max_kl = jnp.array([0.002, 0.02])
    hparams = {k: jnp.full(2, v) for k, v in trainer.default_hparams.items()} | {"max_kl": max_kl}
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    _, metrics = jax.jit(jax.vmap(lambda k, hp: trainer(k, hp)))(keys, hparams)
    metrics = jax.tree.map(np.asarray, metrics)
    assert all(np.all(np.isfinite(v)) for k, v in metrics.items() if k != "mean_return")
    assert np.all(metrics["kl"] <= np.asarray(max_kl)[:, None] * 1.001)
