"""Goal arithmetic of the hierarchy against hand-computed values."""

import jax
import jax.numpy as jnp
import numpy as np

from trafjax.hrl import goals

IDX = (0, 2)  # goals cover obs entries 0 and 2


def test_relative_goal_transition_and_worker_rewards():
    s = jnp.array([1.0, 9.0, 2.0])
    s_next = jnp.array([1.5, 9.0, 1.0])
    g = jnp.array([2.0, -1.0])
    # h = s_g + g - s'_g = [1 + 2 - 1.5, 2 - 1 - 1] = [1.5, 0]
    np.testing.assert_allclose(goals.relative_goal_transition(s, g, s_next, IDX), [1.5, 0.0])
    assert float(goals.worker_reward_relative(s, g, s_next, IDX)) == -1.5
    # absolute: -||g - s'_g|| = -||[2 - 1.5, -1 - 1]|| = -sqrt(0.25 + 4)
    np.testing.assert_allclose(goals.worker_reward_absolute(g, s_next, IDX), -np.sqrt(4.25),
                               rtol=1e-6)


def test_hindsight_goals_are_the_achieved_relative_goals():
    obs = jnp.array([[0.0, 5.0, 0.0], [1.0, 5.0, 2.0], [3.0, 5.0, 3.0]])  # k = 2
    # g~_t = s_k - s_t on entries (0, 2): [3 - 0, 3 - 0], [3 - 1, 3 - 2]
    np.testing.assert_allclose(goals.hindsight_goals(obs, IDX), [[3.0, 3.0], [2.0, 1.0]])
    # the hindsight goal of step 0, carried along by the goal transition, reaches zero distance
    seq = goals.goal_sequence(obs, goals.hindsight_goals(obs, IDX)[0], IDX)
    np.testing.assert_allclose(seq, [[3.0, 3.0], [2.0, 1.0]])


def test_hiro_candidates_shape_and_clipping():
    obs = jnp.array([[0.0, 0.0, 0.0], [1.0, 0.0, 1.0], [2.0, 0.0, 9.0]])
    cands = goals.hiro_candidates(jax.random.PRNGKey(0), jnp.array([0.5, -0.5]), obs, IDX,
                                  -5.0, 5.0)
    assert cands.shape == (10, 2)
    np.testing.assert_allclose(cands[0], [0.5, -0.5])  # the original goal
    np.testing.assert_allclose(cands[1], [2.0, 5.0])  # s_k - s_0 = [2, 9], clipped to 5
    assert float(jnp.max(jnp.abs(cands))) <= 5.0


def test_hiro_relabel_picks_the_goal_the_worker_followed():
    # a worker whose action is its relative goal: a = g_j (first goal entry)
    def worker(obs, gs):
        return gs[:, :1]

    obs = jnp.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    planted = jnp.array([3.0, 0.0])  # g_j = s_0 + g - s_j = [3, 2, 1] on entry 0
    actions = jnp.array([[3.0], [2.0], [1.0]])
    best = goals.hiro_relabel(jax.random.PRNGKey(1), worker, obs, actions, jnp.array([-4.0, 1.0]),
                              IDX, -5.0, 5.0, action_half=1.0)
    # the achieved-change candidate s_k - s_0 = [3, 0] explains the actions exactly
    np.testing.assert_allclose(best, planted)
    assert float(goals.hiro_log_likelihood(worker, obs, actions, planted, IDX, 1.0)) == 0.0
