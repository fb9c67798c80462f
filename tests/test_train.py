"""Training runs: experiment loading and --set checking, the CLI's errors, checkpoints, resume."""

import contextlib
import io
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from experiment_files import TINY_CHER, TINY_PPO_RING

from trafjax import experiments, runner, train
from trafjax.checkpoint import Checkpointer

TINY = TINY_PPO_RING.format(total_steps=640)


@pytest.fixture
def tiny(tmp_path):
    path = tmp_path / "tiny_ring.toml"
    path.write_text(TINY)
    return path


def test_load_and_override(tiny):
    exp = experiments.load(str(tiny), ["lr=1e-3", "num_envs=4", "seeds=3",
                                       "env_params.reward_accel=2.0", "policy_hidden=[16, 16]"])
    assert exp.config.lr == pytest.approx(1e-3) and exp.config.num_envs == 4
    assert exp.seeds == 3 and exp.env_params == {"reward_accel": 2.0}
    assert exp.config.policy_hidden == (16, 16)


def test_dotted_env_params_reach_nested_structs(tiny):
    """``env_params.sim.noise=0.05`` sets ``params.sim.noise``; an unknown nested field is a
    one-line error naming the struct."""
    run = runner.build(experiments.load(str(tiny), ["env_params.sim.noise=0.05",
                                                    "env_params.reward_accel=2.0"]))
    assert run.env_params.sim.noise == pytest.approx(0.05)
    assert run.env_params.reward_accel == pytest.approx(2.0)
    with pytest.raises(ValueError, match="SimParams has no field 'nope'"):
        runner.build(experiments.load(str(tiny), ["env_params.sim.nope=1"]))


def test_env_override_picks_a_benchmark_variant(capsys):
    """``env=merge1-v0``: one experiment file trains every variant of its benchmark; an unknown
    env is the one-line error of ``trafjax.envs.make``."""
    exp = experiments.load("ppo_merge0", ["env=merge1-v0"])
    assert exp.env == "merge1-v0" and exp.config == experiments.load("ppo_merge0").config
    assert train.main(["--exp", "ppo_merge0", "--set", "env=nope-v0"]) == 2
    err = capsys.readouterr().err
    assert "unknown environment 'nope-v0'" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("override, message", [
    ("learning_rate=1e-3", "unknown key"), ("lr=fast", "expected float"),
    ("num_envs=2.5", "expected int"), ("lr", "key=value"),
])
def test_bad_overrides_are_one_line_errors(tiny, override, message):
    with pytest.raises(experiments.ExperimentError, match=message):
        experiments.load(str(tiny), [override])


def test_every_shipped_experiment_loads():
    names = experiments.available()
    assert {"ppo_ring", "trpo_ring", "td3_ring", "es_ring", "ars_ring"} <= set(names)
    for name in names:
        experiments.load(name)


def test_cli_errors_exit_2_without_traceback(tiny, capsys):
    assert train.main(["--exp", "no_such_experiment"]) == 2
    err = capsys.readouterr().err
    assert "available" in err and "ppo_ring" in err and "Traceback" not in err
    assert train.main(["--exp", str(tiny), "--set", "nope=1"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert train.main(["--exp", str(tiny), "--set", "lr=abc"]) == 2
    assert "expected float" in capsys.readouterr().err


def test_cli_run_folder(tiny, tmp_path, capsys):
    out = tmp_path / "run"
    assert train.main(["--exp", str(tiny), "--out", str(out), "--no-progress", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["env_steps"] == 640
    for name in ("config.json", "metrics.csv", "learning_curve.png", "timespace.png"):
        assert (out / name).is_file(), name
    # a second fresh run into the same folder is refused (it would mix two runs' checkpoints)
    assert train.main(["--exp", str(tiny), "--out", str(out), "--no-progress"]) == 2
    assert "--resume" in capsys.readouterr().err
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 16 * 2  # header + 16 iterations x 2 seeds
    assert "env_steps" in rows[0] and "mean_return" in rows[0] and "wall_s" in rows[0]
    # the periodic evaluation of each seed's deterministic policy, after every chunk
    assert "eval_return" in rows[0]
    assert all(np.isfinite(r) for r in summary["final_eval_return"])


HIERARCHY_HIGHWAY = TINY_CHER.format(env="highway-hrl-v0", seeds=2, env_options="num_slots = 40")


@pytest.fixture(scope="module")
def hierarchy_run(tmp_path_factory):
    """(experiment file, run folder, the ``--json`` summary line) of ``HIERARCHY_HIGHWAY``
    trained once through the CLI: the run-folder test reads it, the worker-transfer test takes
    its workers (read only)."""
    folder = tmp_path_factory.mktemp("hierarchy")
    path = folder / "tiny_highway.toml"
    path.write_text(HIERARCHY_HIGHWAY)
    out, printed = folder / "run", io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert train.main(["--exp", str(path), "--out", str(out), "--no-progress", "--json"]) == 0
    return path, out, json.loads(printed.getvalue().strip().splitlines()[-1])


def test_cli_hierarchy_run_folder_on_an_open_road(hierarchy_run):
    """The hierarchy through the same CLI: its manager/worker metrics, the periodic evaluation of
    the policy with memory, and an open-road time-space diagram."""
    _, out, summary = hierarchy_run
    assert summary["env_steps"] == 240 and np.isfinite(summary["final_eval_return"]).all()
    header = (out / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"goal_error", "worker_value", "lambda", "manager_actor_loss"} <= set(header)
    assert (out / "timespace.png").is_file() and (out / "learning_curve.png").is_file()
    assert experiments.load("cher_ring", ["variant=hiro"]).config.variant == "hiro"
    with pytest.raises(experiments.ExperimentError, match="expected one of"):
        experiments.load("cher_ring", ["variant=feudal"])


def test_run_folder_rebuilds_the_env_as_trained_when_a_default_changes(hierarchy_run, tmp_path):
    """``config.json`` records the env's static options; a default changed since (as
    ring-hrl-v0's warm-up went from 500 to 1500 steps) does not change the rebuilt env."""
    _, out, _ = hierarchy_run
    saved = json.loads((out / "config.json").read_text())
    recorded = saved["env_static_options"]
    assert recorded["num_slots"] == 40 and recorded["horizon"] == 60 and recorded["dt"] == 0.4
    exp, _ = runner.read_config(out)
    given = {"warmup_steps": 20, "horizon": 60, "num_slots": 40}  # the file's env_options
    assert exp.env_options == given  # no default changed since: nothing pinned
    saved["env_static_options"]["num_controlled"] = 3  # as if trained under another default
    (tmp_path / "config.json").write_text(json.dumps(saved))
    exp, _ = runner.read_config(tmp_path)
    assert exp.env_options == {**given, "num_controlled": 3}
    assert runner.build(exp, prepare=False).env.num_controlled == 3


def test_unrecorded_highway_run_folder_is_rebuilt_with_its_old_defaults(hierarchy_run, tmp_path):
    """A highway run folder from before the static options were recorded was trained with a
    500-step warm-up on 200 slots; it is rebuilt so, unless its file set them itself."""
    _, out, _ = hierarchy_run
    saved = json.loads((out / "config.json").read_text())
    del saved["env_static_options"]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    exp, _ = runner.read_config(tmp_path)
    assert exp.env_options == {"warmup_steps": 20, "horizon": 60, "num_slots": 40}
    saved["experiment"]["env_options"] = {}
    (tmp_path / "config.json").write_text(json.dumps(saved))
    env = runner.build(runner.read_config(tmp_path)[0], prepare=False).env
    assert (env.warmup_steps, env.num_slots) == (500, 200)


def test_checkpoint_round_trip(tmp_path):
    tree = {"w": jnp.arange(6.0).reshape(2, 3), "key": jax.random.PRNGKey(3),
            "step": jnp.int32(7), "empty": jnp.zeros((3, 0))}  # MJX states hold (n, 0) arrays
    ckpt = Checkpointer(tmp_path)
    ckpt.save(1, tree)
    ckpt.close()
    restored = Checkpointer(tmp_path).restore(jax.tree.map(jnp.zeros_like, tree))
    for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(restored), strict=True):
        np.testing.assert_array_equal(a, b)
    assert restored["empty"].shape == (3, 0)


def test_resume_ends_where_an_uninterrupted_run_ends(tiny, tmp_path):
    exp = experiments.load(str(tiny))
    _, full = runner.train(exp, tmp_path / "full", progress=False, checkpoint_every=5)
    runner.train(exp, tmp_path / "cut", progress=False, checkpoint_every=5, stop_after_chunks=7)
    run, resumed = runner.train(exp, tmp_path / "cut", progress=False, checkpoint_every=5,
                                resume=True)
    for a, b in zip(jax.tree.leaves(full.policy), jax.tree.leaves(resumed.policy), strict=True):
        np.testing.assert_array_equal(a, b)
    rows = (tmp_path / "cut" / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 16 * 2  # the rows after the checkpoint were rewritten, not doubled
    restored = runner.restore_final_states(run, tmp_path / "cut")
    np.testing.assert_array_equal(jax.tree.leaves(restored.policy)[0],
                                  jax.tree.leaves(full.policy)[0])


def test_frozen_worker_is_loaded_from_a_run_and_never_trained(hierarchy_run, tmp_path, capsys):
    """Worker transfer (thesis Ch. 4.5.5): a new run's worker is one seed's final worker of an
    earlier hierarchy run (2 seeds), unchanged by training, while the new manager learns; a
    worker that sees a different part of the observation is refused."""
    path, source, _ = hierarchy_run
    target = tmp_path / "target"
    assert train.main(["--exp", str(path), "--out", str(target), "--no-progress",
                       "--set", f"frozen_worker={source}", "--set", "frozen_worker_seed=1"]) == 0
    capsys.readouterr()
    src_run, dst_run = runner.load_run(source), runner.load_run(target)
    src = runner.restore_final_states(src_run, source)
    dst = runner.restore_final_states(dst_run, target)
    for seed in range(2):
        for part in ("worker", "worker_stats"):
            jax.tree.map(lambda a, b, s=seed: np.testing.assert_array_equal(a[s], b[1]),
                         getattr(dst, part), getattr(src, part))
    init = dst_run.init_states()
    moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), dst.manager.actor,
                         init.manager.actor)
    assert max(jax.tree.leaves(moved)) > 0.0  # the new manager trained
    header = (target / "metrics.csv").read_text().splitlines()[0].split(",")
    assert "manager_critic_loss" in header and "worker_critic_loss" not in header
    narrow = experiments.load(str(path), [f"frozen_worker={source}", "worker_obs_size=3"])
    with pytest.raises(ValueError, match="does not fit"):
        runner.build(narrow)
    with pytest.raises(ValueError, match="not a seed"):
        runner.build(experiments.load(str(path), [f"frozen_worker={source}",
                                                  "frozen_worker_seed=5"]))
