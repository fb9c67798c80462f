"""The two-level hierarchy: meta-period storage against hand-computed values, absolute-goal
helpers, config checks, every variant under a vmap over seeds, the policy's held goals, and a
short learning test on a goal-reaching point mass."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tasks import GoalPointMass, PointMass, linear_policy_return, policy_return

from trafjax.envs.base import SYNC_AXIS
from trafjax.hrl import goals
from trafjax.hrl.hierarchy import HierarchyConfig, make_train
from trafjax.hrl.periods import period_item, period_observations, sample_steps, take_step
from trafjax.rl.actions import unscale_action as unscale
from trafjax.rl.trainer import with_memory


def test_period_observations_repeat_the_last_valid_observation():
    obs = jnp.arange(4.0)[:, None] * 10  # s_j = 10 j, as seen before each step
    next_obs = obs + 1  # the episode ends after step 1: next_obs[1] = 11 is its final obs
    valid = jnp.array([True, True, False, False])
    seq = period_observations(obs, next_obs, valid)
    np.testing.assert_array_equal(seq[:, 0], [0, 1, 11, 11, 11])


def test_period_item_counts_only_the_valid_prefix():
    rewards = jnp.array([1.0, 2.0, 4.0, 8.0])
    terminated = jnp.array([False, True, False, True])  # step 3 is in the next episode
    valid = jnp.array([True, True, False, False])
    item = period_item(jnp.zeros((5, 2)), jnp.zeros((4, 1)), rewards, terminated, valid,
                       jnp.zeros(1))
    assert float(item["manager_reward"]) == 3.0 and int(item["num_valid"]) == 2
    assert float(item["manager_terminated"]) == 1.0
    np.testing.assert_array_equal(item["terminated"], [0, 1, 0, 0])


def test_sampled_steps_stay_in_the_valid_prefix():
    num_valid = jnp.array([1, 3, 10] * 1000)
    j = sample_steps(jax.random.PRNGKey(0), num_valid)
    assert bool(jnp.all((j >= 0) & (j < num_valid)))
    assert set(np.asarray(j[1::3]).tolist()) == {0, 1, 2}
    x = jnp.arange(12.0).reshape(2, 3, 2)
    np.testing.assert_array_equal(take_step(x, jnp.array([2, 0])), [[4, 5], [6, 7]])


def test_unscale_inverts_the_goal_scaling():
    low, high = jnp.array([0.0]), jnp.array([10.0])
    np.testing.assert_allclose(unscale(jnp.array([0.0, 2.5, 10.0, 12.0]), low, high),
                               [-1.0, -0.5, 1.0, 1.0])


def test_absolute_goal_helpers():
    obs = jnp.array([[1.0, 9.0], [2.0, 9.0], [4.0, 9.0]])  # goal entry 0; k = 2
    idx = (0,)
    np.testing.assert_array_equal(goals.goal_sequence(obs, jnp.array([3.0]), idx, False),
                                  [[3.0], [3.0]])
    np.testing.assert_array_equal(goals.hindsight_goals(obs, idx, False), [[4.0], [4.0]])
    assert float(goals.achieved_goal(obs, idx, False)[0]) == 4.0
    assert float(goals.achieved_goal(obs, idx, True)[0]) == 3.0
    # HIRO's likelihood ignores steps past an episode's end
    worker = lambda o, g: jnp.zeros((o.shape[0], 1))  # noqa: E731
    actions = jnp.array([[0.0], [5.0]])
    full = goals.hiro_log_likelihood(worker, obs, actions, jnp.array([3.0]), idx, 1.0, False)
    masked = goals.hiro_log_likelihood(worker, obs, actions, jnp.array([3.0]), idx, 1.0, False,
                                       jnp.array([True, False]))
    assert (float(full), float(masked)) == (-25.0, 0.0)


def test_worker_reward_gradient_is_finite_at_a_reached_goal():
    grad = jax.grad(lambda g: goals.worker_reward_absolute(g, jnp.array([2.0]), (0,)))(
        jnp.array([2.0]))
    assert float(grad[0]) == 0.0


@pytest.mark.parametrize("kwargs, message", [
    ({"variant": "feudal"}, "variant = 'feudal': must be one of"),
    ({"variant": "hrl", "dynamic_lambda": True}, "dynamic_lambda needs"),
    ({"manager_actor_period": 15}, "multiple of meta_period"),
    ({"steps_per_iter": 30}, "steps_per_iter"),
    ({"hiro_candidates": 1}, "hiro_candidates"),
])
def test_bad_configs_are_rejected(kwargs, message):
    with pytest.raises(ValueError, match=message):
        HierarchyConfig(**kwargs)


def test_env_without_goals_is_rejected():
    env = PointMass()
    with pytest.raises(TypeError, match="goal_indices"):
        make_train(HierarchyConfig(), env, env.default_params())


TINY = dict(total_steps=240, steps_per_iter=40, random_steps=80, batch_size=16,
            buffer_size=400, actor_hidden=(16,), critic_hidden=(16,))


@pytest.mark.parametrize("variant, dynamic", [("hrl", False), ("cher", False), ("cher", True),
                                              ("hiro", False), ("hac", False)])
def test_every_variant_trains_finite_under_vmap(variant, dynamic):
    env = GoalPointMass(horizon=30)  # episodes end mid-period: 30 is not a multiple of 20
    params = env.default_params()
    config = HierarchyConfig(variant=variant, dynamic_lambda=dynamic, delta=100.0, **TINY)
    trainer = make_train(config, env, params)
    states, metrics = jax.jit(lambda k: trainer.vmap_seeds(k))(jax.random.split(
        jax.random.PRNGKey(0), 2))
    np.testing.assert_array_equal(metrics["env_steps"][:, -1], [240, 240])
    # updates start once 16 periods (160 steps) are stored: in iteration 3 (steps 120..160)
    learning = {k: v[:, 3:] for k, v in metrics.items() if k != "mean_return"}
    for name, value in learning.items():
        assert np.isfinite(np.asarray(value)).all(), name
    assert np.isnan(np.asarray(metrics["manager_critic_loss"][:, :3])).all()
    assert int(states.buffer.size[0]) == 240 // 10
    lam = np.asarray(metrics["lambda"][0, 3:])
    if dynamic:  # the worker value is far below delta = 100: lambda grows from e^-4.2
        assert lam[-1] > lam[0] > np.exp(-4.2)
    else:
        np.testing.assert_allclose(lam, 0.01 if variant == "cher" else 0.0, rtol=1e-5)


def test_policy_holds_the_managers_goal_for_a_meta_period():
    env = GoalPointMass(horizon=30)
    params = env.default_params()
    trainer = make_train(HierarchyConfig(**TINY), env, params)

    @jax.jit
    def held_goals(key):  # one compiled program (op-by-op, the 25 steps took most of a minute)
        state = trainer.init(key, trainer.default_hparams)
        policy = with_memory(trainer.policy(state))
        obs, env_state = env.reset(jax.random.PRNGKey(2), params)

        def body(carry, _):
            obs, env_state, memory = carry
            action, memory = policy.step(memory, obs)
            obs, env_state, *_ = env.step(jax.random.PRNGKey(3), env_state, action, params)
            return (obs, env_state, memory), memory[0][0]

        return jax.lax.scan(body, (obs, env_state, policy.init(obs)), None, length=25)[1]

    held = np.asarray(held_goals(jax.random.PRNGKey(1)))
    assert np.all(held[1:10] == held[0]) and np.all(held[11:20] == held[10])
    assert held[10] != held[0] and held[20] != held[10]  # x moved: the manager's goal changed


@pytest.mark.parametrize("matmul", ["float32", "bfloat16"])
def test_hierarchy_learns_goal_point_mass(matmul):
    """CHER (every piece: both levels, the cooperative term, the goal-conditioned worker) drives
    the point mass to the origin: manager and worker learn together from the env reward, with
    float32 matmuls and with bfloat16 matmul inputs (float32 accumulation)."""
    env = GoalPointMass()
    params = env.default_params()
    config = HierarchyConfig(variant="cher", total_steps=20_000, steps_per_iter=2_000,
                             random_steps=2_000, buffer_size=20_000, gamma=0.95, actor_lr=1e-3,
                             critic_lr=1e-3, actor_hidden=(64, 64), critic_hidden=(64, 64),
                             matmul=matmul)
    trainer = make_train(config, env, params)

    @jax.jit
    def train(key):
        state, metrics = jax.vmap(trainer, axis_name=SYNC_AXIS)(key[None])
        state = jax.tree.map(lambda x: x[0], state)
        return metrics, policy_return(env, params, trainer.policy(state), jax.random.key(123))

    metrics, score = train(jax.random.key(0))
    zero_action = linear_policy_return(env, params, 0.0, 0.0)  # about -26
    assert float(score) > -8.0, (float(score), zero_action, metrics["mean_return"])
    errors = np.asarray(metrics["goal_error"][0])
    assert errors[-1] < errors[1], errors  # the worker learns to reach its goals
