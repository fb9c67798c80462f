"""platoon-imitation-v0 and bottleneck-imitation-v0: the API conventions (shapes, masks, the
ExpertEnv labels), the temporal observation against the recorded frames, invariants under jit,
and ``python -m trafjax.evaluate --scenario platoon`` (JSON and the bad-drive exit 2)."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trafjax import data, evaluate
from trafjax.envs import make
from trafjax.envs.expert import ExpertEnv
from trafjax.envs.imitation import local_frame
from trafjax.validation import ValidationError

SHORT_S = 60.0  # s of the drive kept for the tests
BOTTLENECK = {"length": 3000.0, "start": 2000.0, "num_slots": 300, "max_av": 8,
              "warmup_steps": 1500, "horizon": 200, "count_at": (500.0, 1500.0)}


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """The first minute of a shipped drive, as a drive folder of its own."""
    src = data.i24_drive(data.i24_drives()[4])
    folder = tmp_path_factory.mktemp("drive") / "short"
    folder.mkdir()
    for name in ("speed.csv", "segments.json"):
        shutil.copy(src / name, folder / name)
    lines = (src / "trajectory.csv").read_text().splitlines()
    (folder / "trajectory.csv").write_text("\n".join(lines[: int(SHORT_S / 0.1) + 1]) + "\n")
    return folder


def zero_actions(env, params):
    return jnp.zeros(env.action_space(params).shape)


def scan_env(env, params, steps, key, policy=None):
    """(obs before each step, traffic frames after, infos, final state) of ``steps`` steps."""
    obs, state = env.reset(key, params)

    def body(carry, k):
        obs, state = carry
        action = zero_actions(env, params) if policy is None else policy(state)
        nobs, state, reward, term, trunc, info = env.step(k, state, action, params)
        return (nobs, state), (obs, local_frame(state.traffic), state.traffic.position, reward,
                               info)

    (_, final), out = jax.lax.scan(body, (obs, state), jax.random.split(key, steps))
    return out, final


def test_spaces_and_expert_interface(drive):
    env, params = make("platoon-imitation-v0", drive=str(drive))
    assert isinstance(env, ExpertEnv) and env.horizon == int(SHORT_S / 0.1) - 1
    assert env.observation_space(params).shape == (10, 15)
    assert env.action_space(params).shape == (10, 1)
    assert np.array_equal(env.av_slots, 249 - 25 * np.arange(10))
    obs, state = jax.jit(env.reset)(jax.random.PRNGKey(0), params)  # compiled: op by op
    assert obs.shape == (10, 15) and bool(jnp.all(env.agent_mask(state, params)))
    label = env.expert_action(state, params)
    assert label.shape == (10, 1) and bool(jnp.all(jnp.abs(label) <= 5.0))
    flat, _ = make("platoon-imitation-v0", drive=str(drive), temporal=False)
    assert jax.jit(flat.reset)(jax.random.PRNGKey(0), params)[0].shape == (10, 3)
    with pytest.raises(ValidationError, match="controller"):
        make("platoon-imitation-v0", drive=str(drive), controller="nope")


def test_temporal_observation_is_the_recorded_frames(drive):
    env, params = make("platoon-imitation-v0", drive=str(drive), controller="expert")
    (obs, frames, _, _, _), _ = jax.jit(lambda k: scan_env(env, params, 100, k))(
        jax.random.PRNGKey(0))
    obs, frames = np.asarray(obs), np.asarray(frames)[:, env.av_slots]  # (T, 10, 3)
    first = np.asarray(local_frame(env.reset(jax.random.PRNGKey(0), params)[1].traffic))[
        env.av_slots]
    scale = np.array([10.0, 10.0, 100.0])
    t = 90  # obs[t] is seen after t steps: frames of t, t-20, ..., t-80 steps (index t-1 ...)
    for k in range(5):
        lag = t - 20 * k
        expected = frames[lag - 1] if lag >= 1 else first
        assert np.allclose(obs[t][:, 3 * k: 3 * k + 3], expected / scale, atol=1e-5)
    assert np.allclose(obs[10][:, 6:9], first / scale, atol=1e-5)  # before the history exists


def test_expert_labels_drive_like_the_expert_controller(drive):
    key = jax.random.PRNGKey(3)
    policy_env, params = make("platoon-imitation-v0", drive=str(drive))
    expert_env, _ = make("platoon-imitation-v0", drive=str(drive), controller="expert")
    labelled, _ = jax.jit(lambda k: scan_env(policy_env, params, 300, k,
                                             lambda s: policy_env.expert_action(s, params)))(key)
    expert, _ = jax.jit(lambda k: scan_env(expert_env, params, 300, k))(key)
    assert np.allclose(labelled[2], expert[2])
    human_env, _ = make("platoon-imitation-v0", drive=str(drive), controller="human")
    human, _ = jax.jit(lambda k: scan_env(human_env, params, 300, k))(key)
    assert not np.allclose(human[2][:, policy_env.av_slots], expert[2][:, policy_env.av_slots])


def test_platoon_invariants_under_jit(drive):
    env, params = make("platoon-imitation-v0", drive=str(drive), controller="expert")
    run = jax.jit(lambda k: scan_env(env, params, env.horizon, k))
    (obs, _, positions, reward, info), final = run(jax.random.PRNGKey(0))
    run(jax.random.PRNGKey(1))
    assert run._cache_size() == 1  # a new key does not recompile
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(reward))
    assert int(final.traffic.num_collisions) == 0 and float(jnp.min(final.traffic.gap)) > 0
    assert np.all(np.diff(np.asarray(positions), axis=1) > 0)  # road order kept: no overtaking
    gallons = np.asarray(info["gallons"])  # 0 in a step where every AV cuts fuel braking
    assert np.all(np.asarray(info["miles"]) > 0) and np.all(gallons >= 0) and gallons[:, 1].all()


def test_bad_actions_are_read_at_the_boundary(drive):
    env, params = make("platoon-imitation-v0", drive=str(drive))
    _, state = jax.jit(env.reset)(jax.random.PRNGKey(0), params)  # compiled: op by op
    action = jnp.full((10, 1), jnp.nan).at[0, 0].set(jnp.inf)  # costs several times the CPU
    obs, state, reward, *_, info = jax.jit(env.step)(jax.random.PRNGKey(1), state, action,
                                                     params)
    assert int(info["invalid_actions"]) == 10 and bool(jnp.all(jnp.isfinite(obs)))


def test_small_bottleneck_env():
    with pytest.raises(ValidationError, match="count_at"):
        make("bottleneck-imitation-v0", **{**BOTTLENECK, "count_at": [500.0, 9000.0]})
    env, params = make("bottleneck-imitation-v0", **BOTTLENECK)
    assert env.count_at == (500.0, 1500.0)
    params = params.replace(T_min=1.6, T_max=1.6)
    assert env.observation_space(params).shape == (8, 15)
    out, final = jax.jit(lambda k: scan_env(env, params, env.horizon, k,
                                            lambda s: env.expert_action(s, params)))(
        jax.random.PRNGKey(0))
    obs, _, _, reward, info = out
    mask = np.asarray(info["av_mask"])
    assert mask.any() and np.all(np.isfinite(obs)) and np.all(np.isfinite(reward))
    assert np.all(np.asarray(obs)[~mask] == 0.0)  # absent rows are zero
    assert int(final.traffic.num_collisions) == 0 and float(final.drawn) == pytest.approx(1.6)
    slots, valid = env.rows(final, params)
    x = np.asarray(final.traffic.position)[np.asarray(slots)][np.asarray(valid)]
    assert np.all((x >= 0) & (x < 2000.0)) and np.all(np.diff(x) < 0)  # in the zone, front first
    crossings = np.asarray(info["crossings"]).sum(0)
    assert crossings.shape == (2,) and np.all(crossings > 0)


def test_evaluate_platoon_json(drive, capsys):
    rows = {}
    for controller in ("human", "expert"):
        rc = evaluate.main(["--scenario", "platoon", "--trajectory", str(drive),
                            "--controller", controller, "--json"])
        assert rc == 0
        rows[controller] = json.loads(capsys.readouterr().out)
    for row in rows.values():
        assert {"distance_km", "mpg_av", "mpg_all"} <= set(row) and row["collisions"] == 0
        assert 1.0 < row["distance_km"] < 2.5 and 10.0 < row["mpg_all"] < 100.0
    assert rows["human"]["mpg_av"] != rows["expert"]["mpg_av"]


@pytest.mark.parametrize("problem", ["missing", "no_column", "no_speeds", "bad_controller"])
def test_evaluate_platoon_bad_drive_exits_2(problem, drive, tmp_path, capsys):
    folder, controller = tmp_path / "drive", "expert"
    if problem != "missing":
        shutil.copytree(drive, folder)
    if problem == "no_column":
        text = (folder / "trajectory.csv").read_text().replace("speed_mps", "v")
        (folder / "trajectory.csv").write_text(text)
    if problem == "no_speeds":
        (folder / "speed.csv").unlink()
    if problem == "bad_controller":
        controller = str(tmp_path / "no_such_run")
    rc = evaluate.main(["--scenario", "platoon", "--trajectory", str(folder),
                        "--controller", controller, "--json"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err


TINY_DAGGER = """
algorithm = "imitation"
env = "platoon-imitation-v0"
seeds = 2
[env_options]
drive = "{drive}"
num_vehicles = 50
num_av = 2
[config]
variant = "dagger"
num_iterations = 2
expert_rollouts = 1
updates_per_iter = 20
batch_size = 16
sample_every = 10
buffer_size = 1000
hidden = [8]
"""
"""DAgger on a 50-vehicle platoon behind the test's one-minute drive, 2 seeds, 2 iterations."""


def test_evaluate_platoon_run_folder(drive, tmp_path, capsys):
    from trafjax import train

    exp = tmp_path / "tiny_dagger.toml"
    exp.write_text(TINY_DAGGER.format(drive=drive))
    run_dir = tmp_path / "run"
    assert train.main(["--exp", str(exp), "--out", str(run_dir)]) == 0
    capsys.readouterr()
    rc = evaluate.main(["--scenario", "platoon", "--trajectory", str(drive),
                        "--controller", str(run_dir), "--json"])
    assert rc == 0
    row = json.loads(capsys.readouterr().out)
    assert len(row["per_seed"]) == 2 and row["collisions"] == 0
    assert row["mpg_av"] == pytest.approx(np.mean([r["mpg_av"] for r in row["per_seed"]]))
    assert 0.0 < row["distance_km"] < 2.5  # a 2-iteration policy: it may lag the leader
