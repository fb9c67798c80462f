"""Gradient-free learners (trafjax.rl.es, trafjax.rl.ars): estimator formulas with hand values,
the fixed-length masked episode, observation statistics, short learning runs on PointMass, and one
compilation for a vmap over seeds and hyperparameters."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trafjax.rl import ars, es, population
from trafjax.rl.normalize import RunningStats
from trafjax.validation import ValidationError

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tasks import PointMass  # noqa: E402

ENV = PointMass()
ENV_PARAMS = ENV.default_params()


def mean_return(act, episodes=64, seed=123):
    """Mean return of ``act(obs) -> action`` on PointMass over fixed episode keys."""
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)

    def episode(key):
        return population.run_episode(ENV, ENV_PARAMS, act, key, ENV.horizon, jnp.zeros(2))[0]

    return float(jnp.mean(jax.jit(jax.vmap(episode))(keys)))


def cosine(a, b):
    return float(jnp.dot(a, b) / (jnp.linalg.norm(a) * jnp.linalg.norm(b)))


def test_centered_ranks_hand_values():
    ranks = es.centered_ranks(jnp.array([3.0, -1.0, 10.0, 0.5]))
    np.testing.assert_allclose(ranks, [1 / 6, -0.5, 0.5, -1 / 6], atol=1e-6)


@pytest.mark.parametrize("rank", [False, True])
def test_antithetic_gradient_points_to_optimum(rank):
    """f(theta) = -||theta - t||^2 at theta = 0: the estimate aligns with grad f = 2 t."""
    k_t, k_eps = jax.random.split(jax.random.PRNGKey(0))
    target, theta, sigma, n = jax.random.normal(k_t, (10,)), jnp.zeros(10), 0.1, 400
    noise = jax.random.normal(k_eps, (n, 10))
    f = jax.vmap(lambda x: -jnp.sum((x - target) ** 2))
    members = population.antithetic_members(theta, noise, sigma)
    values = f(members[:-1])
    if rank:
        values = es.centered_ranks(values)
    grad = es.antithetic_gradient(values[:n], values[n:], noise, sigma)
    assert cosine(grad, target - theta) > 0.9
    if not rank:  # the raw estimate is unbiased: grad f(0) = 2 t
        np.testing.assert_allclose(jnp.linalg.norm(grad), 2 * jnp.linalg.norm(target), rtol=0.2)


def test_ars_step_hand_values():
    r_plus, r_minus = jnp.array([1.0, 5.0, 0.0]), jnp.array([0.0, 1.0, 4.0])
    step = ars.ars_step(r_plus, r_minus, jnp.eye(3), b=2)  # top 2 by max: directions 1 and 2
    sigma_r = np.std([5.0, 0.0, 1.0, 4.0])
    np.testing.assert_allclose(step, [0.0, 4.0 / (2 * sigma_r), -4.0 / (2 * sigma_r)], rtol=1e-5)


def test_pair_centred_removes_the_pair_baseline():
    """A per-pair offset (the ring length each pair drew) changes neither the centred returns nor
    the ARS step on them; top b then keeps the largest |r+ - r-|, not the largest offset."""
    r_plus, r_minus = jnp.array([1.0, 5.0, 0.0]), jnp.array([0.0, 1.0, 4.0])
    half_plus, half_minus = population.pair_centred(r_plus, r_minus)
    np.testing.assert_allclose(half_plus, [0.5, 2.0, -2.0])
    np.testing.assert_allclose(half_minus, [-0.5, -2.0, 2.0])
    offset = jnp.array([100.0, 0.0, -50.0])
    shifted = population.pair_centred(r_plus + offset, r_minus + offset)
    np.testing.assert_allclose(shifted[0], half_plus, atol=1e-5)
    step = ars.ars_step(*shifted, jnp.eye(3), b=2)  # |d| = 1, 4, 4: directions 1 and 2
    np.testing.assert_allclose(step, [0.0, 4.0 / (2 * 2.0), -4.0 / (2 * 2.0)], rtol=1e-5)


def test_episode_masks_steps_after_the_end():
    """Past PointMass's truncation at 100 steps nothing more is counted."""
    act = lambda obs: -obs[:1]  # noqa: E731
    key, shift = jax.random.PRNGKey(3), jnp.zeros(2)
    ret_100, m_100 = population.run_episode(ENV, ENV_PARAMS, act, key, 100, shift)
    ret_150, m_150 = population.run_episode(ENV, ENV_PARAMS, act, key, 150, shift)
    assert float(m_100.count) == float(m_150.count) == 100.0
    np.testing.assert_allclose(ret_150, ret_100, rtol=1e-6)
    np.testing.assert_allclose(m_150.sum_sq, m_100.sum_sq, rtol=1e-6)


def test_obs_stats_from_moments_match_batch_update():
    """Merging masked, shifted moments equals ``RunningStats.update`` on the kept rows."""
    x = jax.random.normal(jax.random.PRNGKey(4), (50, 3)) * 2.0 + 5.0
    keep = jnp.arange(50) % 3 != 0
    stats = RunningStats.create(3).update(x[:7] + 1.0)
    add = lambda row, w: population.Moments.zeros(3).add(row, stats.mean, w)  # noqa: E731
    moments = jax.vmap(add)(x, keep.astype(jnp.float32)).total()
    merged = population.update_obs_stats(stats, moments)
    expected = stats.update(x[np.asarray(keep)])
    for got, want in zip(jax.tree.leaves(merged), jax.tree.leaves(expected), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-4)


def train(module, config, seed=0):
    trainer = module.make_train(config, ENV, ENV_PARAMS)
    key = jax.random.PRNGKey(seed)
    start = trainer.init(key, trainer.default_hparams)
    state, metrics = jax.jit(lambda k: trainer(k))(key)
    return trainer, start, state, metrics


def test_ars_learns_point_mass():
    config = ars.ARSConfig(num_iterations=60, num_directions=16, top_b=8, episode_length=100,
                           nu=0.03, lr=0.05)
    trainer, start, state, metrics = train(ars, config)
    before, after = mean_return(trainer.policy(start)), mean_return(trainer.policy(state))
    assert before < -20.0  # M = 0: the zero action, about -26
    assert after > -8.0, (before, after)
    assert int(metrics["env_steps"][-1]) == 60 * 2 * 16 * 100
    assert bool(jnp.all(jnp.isfinite(metrics["grad_norm"])))


def test_es_learns_point_mass():
    config = es.ESConfig(num_iterations=30, num_directions=16, episode_length=100, sigma=0.05,
                         lr=0.02)
    trainer, start, state, metrics = train(es, config)
    before, after = mean_return(trainer.policy(start)), mean_return(trainer.policy(state))
    assert after > -8.0 and after > before + 15.0, (before, after)
    assert float(jnp.mean(metrics["mean_return"][-5:])) > float(metrics["mean_return"][0])


@pytest.mark.parametrize("module, config", [
    (ars, ars.ARSConfig(num_iterations=3, num_directions=4, top_b=2, episode_length=50)),
    (es, es.ESConfig(num_iterations=3, num_directions=4, episode_length=50, hidden=(16,))),
])
def test_vmap_over_seeds_and_lr_compiles_once(module, config):
    """Seeds and a traced hyperparameter (lr) under one vmap: one compilation, distinct runs."""
    trainer = module.make_train(config, ENV, ENV_PARAMS)
    traces = []

    def train_batch(keys, hparams):
        traces.append(1)  # runs once per trace, i.e. per compilation
        return jax.vmap(trainer)(keys, hparams)

    run = jax.jit(train_batch)
    hparams = jax.tree.map(lambda x: jnp.stack([x, x]), trainer.default_hparams)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    state, metrics = run(keys, hparams)
    assert metrics["policy_return"].shape == (2, config.num_iterations)
    assert not np.allclose(state.params[0], state.params[1])
    swept = {**hparams, "lr": jnp.array([0.01, 0.05])}
    state_2, _ = run(jax.random.split(jax.random.PRNGKey(1), 2), swept)
    assert len(traces) == 1
    assert bool(jnp.all(jnp.isfinite(state_2.params)))


def test_decay_schedule_hand_values():
    """0.02 falling linearly to 0.1 x 0.02 over 11 iterations (0 .. 10), then held."""
    schedule = population.decay_schedule(0.02, 0.1, 11)
    got = [float(schedule(i)) for i in (0, 5, 10, 20)]
    np.testing.assert_allclose(got, [0.02, 0.011, 0.002, 0.002], rtol=1e-5)
    flat = population.decay_schedule(0.5, 1.0, 30)
    assert float(flat(0)) == float(flat(29)) == 0.5


def test_ars_step_size_follows_the_decay():
    """At the last iteration ARS moves M (from zero) by decay x lr times its step: ||M|| after
    the update is 0.02 x the step norm reported in the metrics."""
    config = ars.ARSConfig(num_iterations=5, num_directions=4, top_b=4, episode_length=50,
                           lr=0.1, decay=0.2)
    trainer = ars.make_train(config, ENV, ENV_PARAMS)
    state = trainer.init(jax.random.PRNGKey(0), trainer.default_hparams)
    state = state.replace(iteration=jnp.asarray(4, jnp.int32))  # the last: lr 0.1 x 0.2
    new, metrics = jax.jit(trainer.iteration)(state)
    np.testing.assert_allclose(jnp.linalg.norm(new.params), 0.02 * metrics["grad_norm"],
                               rtol=1e-5)


def test_es_zero_init_output_is_the_zero_action():
    config = es.ESConfig(num_iterations=2, num_directions=4, episode_length=50, hidden=(16, 8),
                         zero_init_output=True)
    trainer = es.make_train(config, ENV, ENV_PARAMS)
    state = trainer.init(jax.random.PRNGKey(0), trainer.default_hparams)
    obs = jax.random.normal(jax.random.PRNGKey(1), (32, 2)) * 3.0
    assert np.all(np.asarray(jax.vmap(trainer.policy(state))(obs)) == 0.0)
    state, _ = jax.jit(trainer.iteration)(state)  # the perturbations leave zero at once
    assert np.any(np.asarray(jax.vmap(trainer.policy(state))(obs)) != 0.0)


def test_best_keeps_the_highest_value():
    stats = RunningStats.create(2)
    best = population.Best.create(jnp.zeros(3), stats)
    seen = lambda x: stats.update(jnp.full((1, 2), x))  # noqa: E731  the stats it acted with
    for value, params in [(1.0, 1.0), (3.0, 3.0), (2.0, 2.0), (-jnp.inf, 9.0)]:
        best = best.update(jnp.float32(value), jnp.full(3, params), seen(params))
    assert float(best.value) == 3.0
    np.testing.assert_array_equal(best.params, jnp.full(3, 3.0))
    np.testing.assert_array_equal(best.obs_stats.mean, seen(3.0).mean)


def test_hparam_schedule_decays_the_named_hyperparameter():
    hparams = {"lr": jnp.float32(0.02), "nu": jnp.float32(0.5), "decay": jnp.float32(0.1)}
    lr, nu = (population.hparam_schedule(hparams, name, 11) for name in ("lr", "nu"))
    np.testing.assert_allclose([float(lr(i)) for i in (0, 5, 10)], [0.02, 0.011, 0.002],
                               rtol=1e-5)
    np.testing.assert_allclose([float(nu(i)) for i in (0, 10, 20)], [0.5, 0.05, 0.05], rtol=1e-5)


def test_keep_best_wiring_on_and_off():
    """On: the run's fixed evaluation keys, then the better of two evaluated candidates is the
    chosen policy. Off: no keys, no best, and the chosen policy is the state itself."""
    stats, key = RunningStats.create(2), jax.random.PRNGKey(5)
    on = population.KeepBest(True, eval_members=3, episodes_per_member=2)
    fixed, best = on.create(key, jnp.zeros(3), stats)
    np.testing.assert_array_equal(fixed, population.eval_keys(key, 3, 2))
    assert fixed.shape[:2] == (3, 2) and float(best.value) == -np.inf
    best = on.update(best, jnp.float32(2.0), jnp.full(3, 2.0), stats)
    best = on.update(best, jnp.float32(1.0), jnp.full(3, 1.0), stats)
    state = es.ESState(jnp.full(3, 7.0), None, stats, key, jnp.zeros((), jnp.int32), {}, fixed,
                       best)
    np.testing.assert_array_equal(on.chosen(state).params, jnp.full(3, 2.0))
    off = population.KeepBest(False, eval_members=3, episodes_per_member=2)
    assert off.create(key, jnp.zeros(3), stats) == (None, None)
    assert off.update(None, jnp.float32(2.0), jnp.full(3, 2.0), stats) is None
    assert off.chosen(state) is state
    config = ars.ARSConfig(num_iterations=2, num_directions=2, top_b=2, episode_length=10)
    trainer = ars.make_train(config, ENV, ENV_PARAMS)
    start = trainer.init(key, trainer.default_hparams)
    assert start.eval_keys is None and start.best is None


@pytest.mark.parametrize("module, config", [
    (ars, ars.ARSConfig(num_iterations=8, num_directions=8, top_b=4, episode_length=100, nu=0.03,
                        lr=0.05, keep_best=True, eval_members=4)),
    (es, es.ESConfig(num_iterations=8, num_directions=4, episode_length=100, hidden=(8,),
                     sigma=0.1, lr=0.03, keep_best=True, eval_members=4)),
])
def test_keep_best_ships_the_best_evaluated_policy(module, config):
    """With keep_best the trained policy is the unperturbed policy of the iteration with the
    highest evaluation return, and that return is reproduced on the fixed evaluation keys."""
    trainer, _, state, metrics = train(module, config)
    returns = np.asarray(metrics["policy_return"])
    assert float(state.best.value) == returns.max()
    assert returns.max() > returns[0]  # a toy that learns: the best is not the start
    policy = trainer.policy(state)
    keys = state.eval_keys.reshape(-1, 2)

    def episode(key):
        return population.run_episode(ENV, ENV_PARAMS, policy, key, 100, jnp.zeros(2))[0]

    np.testing.assert_allclose(jnp.mean(jax.jit(jax.vmap(episode))(keys)), returns.max(),
                               rtol=1e-4)


@pytest.mark.parametrize("cls", [ars.ARSConfig, es.ESConfig])
def test_keep_best_needs_several_evaluation_episodes(cls):
    with pytest.raises(ValidationError, match=r"^eval_members = 1: must be >= 2 with keep_best"):
        cls(keep_best=True)
    assert cls(keep_best=True, eval_members=2).eval_members == 2
