"""Imitation learning: the labelled samples, DAgger's aggregation of the learner's own states,
behaviour cloning's compounding error against DAgger's recovery, and a runner round trip."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from lane_keeping import LaneKeeping

from trafjax import experiments, runfolder, runner
from trafjax.imitation import dataset
from trafjax.imitation.dagger import ImitationConfig, make_train
from trafjax.rl.normalize import RunningStats
from trafjax.rl.trainer import policy_episode
from trafjax.validation import ValidationError

ENV = LaneKeeping()
PARAMS = ENV.default_params()
SMALL = dict(expert_rollouts=4, updates_per_iter=100, buffer_size=8_000, normalize_obs=False,
             dropout=0.0)


def expert_label(obs, p=PARAMS):
    """The lane-keeping expert from its observation [sin p, cos p, y / y_scale], in m/s."""
    a = p.curve * obs[..., 0] - (p.lam + p.gain) * ENV.y_scale * obs[..., 2]
    return np.clip(a, -ENV.a_max, ENV.a_max)


def test_samples_flatten_agents_and_keep_the_weights():
    h, n = 3, 2  # recorded steps, agents
    obs = jnp.arange(1 * h * n * 3, dtype=jnp.float32).reshape(1, h, n, 3)
    label = jnp.full((1, h, n, 1), 5.0).at[0, 1, 1, 0].set(-10.0)
    weight = jnp.ones((1, h, n)).at[0, 2:].set(0.0).at[0, 1, 1].set(0.0)  # ended; an absent AV
    s = dataset.to_samples(dataset.Rollouts(obs, label, weight, jnp.zeros(1)),
                           np.full((n, 1), -10.0), np.full((n, 1), 10.0))
    np.testing.assert_array_equal(s["obs"], obs.reshape(-1, 3))  # steps, then agents in order
    np.testing.assert_allclose(s["label"][:, 0], [0.5, 0.5, 0.5, -1, 0.5, 0.5])  # half-ranges
    np.testing.assert_array_equal(s["weight"], [1, 1, 1, 0, 0, 0])
    assert dataset.agents((10, 15), (10, 1)) == 10 and dataset.agents((4,), (1,)) == 1
    with pytest.raises(ValueError, match="leading"):
        dataset.agents((10, 15), (9, 1))


def test_weighted_observation_statistics_leave_out_the_zero_rows():
    x = np.random.default_rng(0).normal(1.0, 3.0, (50, 3)).astype(np.float32)
    w = (np.arange(50) % 2).astype(np.float32)
    kept = RunningStats.create(3).update(jnp.asarray(x[w > 0]))
    weighted = RunningStats.create(3).update(jnp.asarray(x), jnp.asarray(w))
    np.testing.assert_allclose(weighted.mean, kept.mean, rtol=1e-5)
    np.testing.assert_allclose(weighted.var, kept.var, rtol=1e-5)
    none = RunningStats.create(3).update(jnp.asarray(x), jnp.zeros(50))
    np.testing.assert_array_equal(none.mean, 0.0)
    np.testing.assert_array_equal(none.var, 1.0)


def test_a_rollout_records_one_step_in_k_of_the_same_episode():
    env = LaneKeeping(horizon=23)
    key = jax.random.PRNGKey(0)
    every = dataset.labelled_rollout(env, PARAMS, None, key, 1.0, 1, False)
    sparse = dataset.labelled_rollout(env, PARAMS, None, key, 1.0, 5, False)
    assert sparse.obs.shape == (5, 2, 3) == (dataset.samples_per_rollout(23, 1, 5), 2, 3)
    for a, b in zip(every[:3], sparse[:3], strict=True):
        np.testing.assert_allclose(a[::5], b, atol=1e-6)
    np.testing.assert_allclose(every.returns, sparse.returns, rtol=1e-5)
    # a learner rollout labels only what it records, and the labels are the expert's there
    act = lambda obs: jnp.full((2, 1), 0.3)  # noqa: E731
    learner = dataset.labelled_rollout(env, PARAMS, act, key, 0.0, 5, False)
    np.testing.assert_allclose(learner.label[..., 0], expert_label(learner.obs), atol=1e-5)
    assert np.abs(learner.obs[..., 2]).max() > 0.01  # the constant action drifts off the lane


@functools.cache
def training(variant, seeds=3, iterations=8):
    """``iterations`` iterations of ``seeds`` vmapped seeds, iteration by iteration: -> (trainer,
    the states after the first iteration, the final states, metrics (seeds, iterations))."""
    trainer = make_train(ImitationConfig(variant=variant, num_iterations=iterations, **SMALL),
                         ENV, PARAMS)
    hparams = {k: jnp.full(seeds, v) for k, v in trainer.default_hparams.items()}
    state = jax.jit(jax.vmap(trainer.init))(jax.random.split(jax.random.PRNGKey(7), seeds),
                                            hparams)
    iteration = jax.jit(jax.vmap(trainer.iteration))
    history = []
    for i in range(iterations):
        state, metrics = iteration(state)
        history.append(jax.device_get(metrics))
        if i == 0:
            first = jax.device_get(state)
    metrics = {k: np.stack([m[k] for m in history], axis=1) for k in history[0]}
    return trainer, first, state, metrics


def first_new_samples(variant):
    """Seed 0's trainer, state after the first iteration, and the samples it aggregated."""
    trainer, first, _, metrics = training(variant)
    state = jax.tree.map(lambda x: x[0], first)
    n0 = SMALL["expert_rollouts"] * ENV.horizon * ENV.num_lanes
    new = jax.tree.map(lambda x: np.asarray(x[n0:int(state.buffer.size)]), state.buffer.data)
    return trainer, state, {k: v[0, 0] for k, v in metrics.items()}, new


def test_dagger_aggregates_expert_labels_on_the_learners_own_states():
    trainer, state, metrics, new = first_new_samples("dagger")
    assert int(state.buffer.size) == (SMALL["expert_rollouts"] + 1) * ENV.horizon * ENV.num_lanes
    obs, label = new["obs"], new["label"][:, 0] * ENV.a_max  # back to m/s
    # the labels are the expert's actions on the stored states
    np.testing.assert_allclose(label, expert_label(obs), rtol=1e-5, atol=1e-5)
    # the stored states are the learner's trajectory: replay its actions through the dynamics
    traj = obs.reshape(-1, ENV.num_lanes, 3)  # (horizon, lanes, 3)
    act = np.asarray(jax.vmap(trainer.policy(state))(traj))
    y, sin_p = traj[:, :, 2] * ENV.y_scale, traj[:, :, 0]
    drift = PARAMS.lam * y + act[..., 0] - PARAMS.curve * sin_p
    y_next = np.clip(y + PARAMS.dt * drift, -PARAMS.y_max, PARAMS.y_max)
    np.testing.assert_allclose(y_next[:-1], y[1:], atol=1e-4)
    # states the expert never visits (it keeps y = 0): the learner drifted off the lane
    assert np.max(np.abs(y)) > 0.1
    assert float(metrics["mean_return"]) < -1.0 and float(metrics["action_rmse"]) > 0.1


def test_bc_aggregates_only_the_experts_states():
    _, _, metrics, new = first_new_samples("bc")
    np.testing.assert_array_equal(new["obs"][:, 2], 0.0)  # the expert keeps y = 0 exactly
    np.testing.assert_allclose(new["label"][:, 0] * ENV.a_max, expert_label(new["obs"]),
                               rtol=1e-5, atol=1e-5)
    assert float(metrics["mean_return"]) == 0.0


def learner_returns(variant):
    """(seeds, 4) returns of the final policies, and the training metrics."""
    trainer, _, states, metrics = training(variant)

    def episode(state, key):
        rewards, _ = policy_episode(ENV, PARAMS, trainer.policy(state), key,
                                    lambda step: step.reward)
        return jnp.sum(rewards)

    keys = jax.random.split(jax.random.PRNGKey(11), 4)
    returns = jax.jit(jax.vmap(lambda s: jax.vmap(lambda k: episode(s, k))(keys)))(states)
    return np.asarray(returns), metrics


def test_bc_fails_and_dagger_recovers():
    """Compounding error: BC fits the expert on the expert's states (tiny error there) but,
    never shown an offset, drifts off the lane (return near -y_max^2 per step); DAgger, labelled
    on its own drifting states, learns the correction and keeps the lane, on every seed."""
    bc, bc_metrics = learner_returns("bc")
    dagger, dagger_metrics = learner_returns("dagger")
    assert np.all(bc_metrics["action_rmse"][:, -1] < 0.1)  # on the expert's states
    assert np.all(bc < -50.0), bc  # the worst possible is -4 per step, -400
    assert np.all(dagger > -1.0), dagger
    assert np.all(dagger_metrics["action_rmse"][:, -1] < 0.1)  # on its own states
    assert np.all(np.diff(dagger_metrics["dataset_size"], axis=1) == 200)


def test_bad_configs_are_one_line_errors():
    with pytest.raises(ValidationError, match="buffer_size"):
        make_train(ImitationConfig(buffer_size=100, expert_rollouts=1), ENV, PARAMS)
    with pytest.raises(ValidationError, match="ExpertEnv"):
        from tasks import PointMass
        make_train(ImitationConfig(), PointMass(), PointMass().default_params())
    with pytest.raises(ValidationError, match="dropout"):
        ImitationConfig(dropout=1.0)
    with pytest.raises(ValidationError, match="variant"):
        ImitationConfig(variant="gail")


def test_runner_round_trip_and_resume(tmp_path):
    """Through the shared runner: metrics.csv with the imitation metrics and the periodic
    evaluation, checkpoints, and a resume that restores the dataset and goes on aggregating."""
    config = ImitationConfig(num_iterations=4, **SMALL)
    exp = experiments.Experiment("lane_dagger", "imitation", "lane-keeping", config, {}, {},
                                 seeds=2)
    run = runner.Run(exp, ENV, PARAMS, make_train(config, ENV, PARAMS), 0)
    runner.train(run, tmp_path, progress=False, checkpoint_every=1, stop_after_chunks=2)
    assert len(runfolder.read_rows(tmp_path / "metrics.csv")) == 2 * 2
    _, final = runner.train(run, tmp_path, progress=False, checkpoint_every=1, resume=True)
    rows = runfolder.read_rows(tmp_path / "metrics.csv")
    assert len(rows) == 4 * 2
    for name in ("env_steps", "mean_return", "loss", "action_rmse", "dataset_size",
                 "eval_return"):
        assert name in rows[0], name
    per_rollout = ENV.horizon * ENV.num_lanes
    sizes = sorted(int(float(r["dataset_size"])) for r in rows if int(r["seed"]) == 0)
    assert sizes == [(SMALL["expert_rollouts"] + i) * per_rollout for i in range(1, 5)]
    np.testing.assert_array_equal(final.env_steps, [(4 + 4) * ENV.horizon] * 2)
    assert all(np.isfinite(float(r["eval_return"])) for r in rows)
