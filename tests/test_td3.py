"""The replay buffer and TD3: buffer semantics, TD-target formulas, learning PointMass, vmap over
seeds with one compilation, and a donated jitted iteration."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tasks import PointMass, linear_policy_return, policy_return

from trafjax.rl import replay, td3


def items(start, n):
    """``n`` items numbered ``start, start + 1, ...``: x (n, 2) = [i, -i], y (n,) = i."""
    i = jnp.arange(start, start + n, dtype=jnp.float32)
    return {"x": jnp.stack([i, -i], -1), "y": i}


def test_replay_round_trip_and_wrap_around():
    buf = replay.init({"x": jnp.zeros(2), "y": jnp.zeros(())}, capacity=5)
    assert buf.capacity == 5 and buf.data["x"].shape == (5, 2) and int(buf.size) == 0

    add = jax.jit(replay.add_batch)
    buf = add(buf, items(0, 3))
    assert (int(buf.position), int(buf.size)) == (3, 3)
    np.testing.assert_array_equal(buf.data["y"][:3], [0, 1, 2])
    np.testing.assert_array_equal(buf.data["x"][:3], items(0, 3)["x"])

    buf = add(buf, items(3, 4))  # items 3..6: 3, 4 fill the end, 5, 6 overwrite slots 0, 1
    assert (int(buf.position), int(buf.size)) == (2, 5)
    np.testing.assert_array_equal(buf.data["y"], [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(buf.data["x"][:, 1], -buf.data["y"])

    with pytest.raises(ValueError):
        replay.add_batch(buf, items(0, 6))


def test_replay_samples_uniformly_from_filled_part_only():
    buf = replay.add_batch(replay.init({"x": jnp.zeros(2), "y": jnp.zeros(())}, 100), items(7, 3))
    batch = jax.jit(replay.sample, static_argnums=2)(buf, jax.random.key(0), 3000)
    assert batch["x"].shape == (3000, 2) and batch["y"].shape == (3000,)
    values, counts = np.unique(np.asarray(batch["y"]), return_counts=True)
    np.testing.assert_array_equal(values, [7, 8, 9])
    assert counts.min() > 850  # ~1000 each
    np.testing.assert_array_equal(batch["x"][:, 0], batch["y"])  # leaves stay paired


def test_td3_targets_clip_noise_and_bootstrap_through_truncation():
    n = 1000
    next_obs = jnp.zeros((n, 2))
    reward = jnp.full((n,), 0.5)
    terminated = (jnp.arange(n) % 2).astype(jnp.float32)  # truncation is just terminated = 0

    def actor(o):
        return jnp.full((o.shape[0], 1), 0.9)

    def critic(o, a):  # Q1 < Q2: the target takes Q1
        return jnp.stack([a[:, 0] + 1.0, a[:, 0] + 2.0])

    y = td3.td3_targets(jax.random.key(0), actor, critic, next_obs, reward, terminated, 0.9,
                        noise=0.0, noise_clip=0.5)
    np.testing.assert_allclose(y, np.where(terminated, 0.5, 0.5 + 0.9 * 1.9), rtol=1e-6)

    y = td3.td3_targets(jax.random.key(0), actor, critic, next_obs, reward, jnp.zeros(n), 1.0,
                        noise=10.0, noise_clip=0.5)
    smoothed = np.asarray(y) - 0.5 - 1.0  # the smoothed target action: 0.9 + clip(eps), <= 1
    assert smoothed.min() >= 0.4 - 1e-6 and smoothed.max() <= 1.0 + 1e-6
    assert np.mean(smoothed == 1.0) > 0.4  # the action bound clips about half of them


def test_critic_loss_huber_and_squared():
    def q_fn(p, o, a):  # both critics predict p for a batch of 2
        return jnp.full((2, 2), p)

    target = jnp.array([0.0, 2.5])
    huber, q = td3.critic_loss(3.0, q_fn, None, None, target, huber=True)
    assert q.shape == (2, 2)
    # errors 3 and 0.5 per critic: Huber 2.5 and 0.125, squared 4.5 and 0.125; sum of 2 critics
    np.testing.assert_allclose(huber, 2 * (2.5 + 0.125) / 2)
    squared, _ = td3.critic_loss(3.0, q_fn, None, None, target, huber=False)
    np.testing.assert_allclose(squared, 2 * (4.5 + 0.125) / 2)


@pytest.mark.parametrize("matmul", ["float32", "bfloat16"])
def test_td3_learns_point_mass(matmul):
    """TD3 learns the point mass, with float32 matmuls and with bfloat16 matmul inputs
    (float32 accumulation, weights and optimiser states): the precision option must not
    change what is learned."""
    env = PointMass()
    params = env.default_params()
    # Two gradient steps per env step: one per step learns too, but less reliably over seeds
    # in this budget (an early runaway of the unbounded point mass can stall it). At learning
    # rates of 1e-3 one seed in four (key 0 among them, at the suite's -O0) peaked by 8k steps
    # and fell back to about -15; at 5e-4 seeds 0-3 end at -3 to -6.6 in both precisions, at
    # -O0 and at the default optimisation level.
    config = td3.TD3Config(total_steps=20_000, steps_per_iter=2_000, random_steps=2_000,
                           gradient_steps=2, buffer_size=20_000, gamma=0.95, actor_lr=5e-4,
                           critic_lr=5e-4, actor_hidden=(64, 64), critic_hidden=(64, 64),
                           matmul=matmul)
    trainer = td3.make_train(config, env, params)

    @jax.jit
    def train(key):
        state, metrics = trainer(key)
        return metrics, policy_return(env, params, trainer.policy(state), jax.random.key(123))

    metrics, score = train(jax.random.key(0))
    assert set(metrics) >= {"env_steps", "mean_return", "critic_loss", "actor_loss", "q_mean"}
    assert metrics["env_steps"][-1] == 20_000
    assert np.all(np.isfinite(metrics["critic_loss"]))  # updates start in iteration 0's last unit
    zero_action = linear_policy_return(env, params, 0.0, 0.0)  # about -26
    assert zero_action < -20
    assert float(score) > -8.0, (float(score), metrics["mean_return"])


@pytest.fixture(scope="module")
def tiny():
    """A tiny TD3 on PointMass (horizon 5): 16 env steps per iteration, updates from step 32."""
    env = PointMass(horizon=5)
    params = env.default_params()
    config = td3.TD3Config(total_steps=48, steps_per_iter=16, random_steps=32, batch_size=8,
                           buffer_size=64, actor_hidden=(8,), critic_hidden=(8,))
    return env, params, config, td3.make_train(config, env, params)


def test_vmap_over_seeds_and_hparams_compiles_once(tiny):
    _, _, config, trainer = tiny
    traces = []

    def train(keys, hparams):
        traces.append(1)
        return trainer.vmap_seeds(keys, hparams)

    run = jax.jit(train)
    hparams = {k: jnp.stack([v, v]) for k, v in trainer.default_hparams.items()}
    hparams["critic_lr"] = jnp.array([3e-4, 1e-3])
    state, metrics = run(jax.random.split(jax.random.key(0), 2), hparams)
    kernel = state.actor["params"]["MLP_0"]["Dense_0"]["kernel"]
    assert kernel.shape[0] == 2 and not np.allclose(kernel[0], kernel[1])
    assert metrics["env_steps"].shape == (2, config.num_iterations)
    assert np.all(np.isnan(metrics["critic_loss"][:, 0]))
    assert np.all(np.isfinite(metrics["critic_loss"][:, 1:]))
    run(jax.random.split(jax.random.key(1), 2), hparams)
    assert len(traces) == 1


def test_donated_iteration_updates_buffer_in_place(tiny):
    env, params, config, trainer = tiny
    state = jax.jit(trainer.init)(jax.random.key(0), trainer.default_hparams)
    old_leaves = jax.tree.leaves(state)
    step = jax.jit(trainer.iteration, donate_argnums=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "Some donated buffers were not usable"
        state, metrics = step(state)
    assert all(x.is_deleted() for x in old_leaves)
    assert int(state.buffer.size) == 16 and int(metrics["env_steps"]) == 16
    assert np.isnan(metrics["critic_loss"])  # random steps only

    # Stored in order; an episode's last next_obs is its final obs (pre-reset), and it is
    # still bootstrapped: PointMass episodes only truncate.
    data = jax.tree.map(np.asarray, state.buffer.data)
    assert not data["terminated"].any()
    ends = np.arange(15) % env.horizon == env.horizon - 1
    np.testing.assert_array_equal(data["next_obs"][:15][~ends], data["obs"][1:16][~ends])
    x, v = data["obs"][:, 0], data["obs"][:, 1]
    v_next = v + np.clip(data["action"][:, 0], -1, 1) * params.dt
    np.testing.assert_allclose(data["next_obs"], np.stack([x + v_next * params.dt, v_next], -1),
                               rtol=1e-5, atol=1e-6)
    assert np.all(np.abs(data["action"]) <= 1.0)

    state, metrics = step(state)
    assert int(state.buffer.size) == 32 and np.isfinite(metrics["critic_loss"])
