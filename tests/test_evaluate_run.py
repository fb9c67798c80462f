"""``python -m trafjax.evaluate --run DIR``: every traffic run folder, flat or hierarchical, one
JSON object per training seed against the same episodes with the AVs driving as humans."""

import dataclasses
import functools
import json

import jax
import numpy as np
import pytest
from experiment_files import TINY_CHER, TINY_PPO_RING

from trafjax import evaluate, train
from trafjax.envs import make, registered
from trafjax.envs.traffic import HasHumanBaseline
from trafjax.validation import ValidationError

RUNS = {"ppo_ring": TINY_PPO_RING.format(total_steps=640),
        "cher_ring": TINY_CHER.format(env="ring-hrl-v0", seeds=2, env_options="")}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """name -> the run folder of ``RUNS[name]``, trained once for the module (``evaluate --run``
    only reads a run folder)."""
    folder = tmp_path_factory.mktemp("runs")

    @functools.cache
    def run_folder(name: str):
        path = folder / f"{name}.toml"
        path.write_text(RUNS[name])
        out = folder / name
        assert train.main(["--exp", str(path), "--out", str(out), "--no-progress",
                           "--compile-cache", "off"]) == 0
        return out

    return run_folder


def per_seed(capsys, argv):
    capsys.readouterr()
    assert evaluate.main(argv) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("name", RUNS)
def test_one_object_per_seed_against_the_same_human_episodes(trained, capsys, name):
    run = trained(name)
    rows = per_seed(capsys, ["--run", str(run), "--json", "--seeds", "2"])
    assert [r["seed"] for r in rows] == [0, 1]
    for r in rows:
        assert {"seed", "mean_speed", "human_mean_speed", "speed_gain"} <= set(r)
        assert np.isfinite(r["mean_speed"]) and r["human_mean_speed"] > 0.0
        assert r["speed_gain"] == pytest.approx(r["mean_speed"] / r["human_mean_speed"] - 1.0)
    # the baseline does not depend on the policy: the same episodes for every training seed
    assert rows[0]["human_mean_speed"] == rows[1]["human_mean_speed"]
    by_length = per_seed(capsys, ["--run", str(run), "--json", "--seeds", "2",
                                  "--lengths", "230,260"])
    for r in by_length:
        assert [part["length"] for part in r["lengths"]] == [230, 260]
        assert r["mean_speed"] == pytest.approx(np.mean([p["mean_speed"] for p in r["lengths"]]))
        # a longer ring is less dense: the humans drive faster on it
        assert r["lengths"][1]["human_mean_speed"] > r["lengths"][0]["human_mean_speed"]


def test_lengths_are_refused_off_the_ring_and_bad_runs_are_one_line(trained, tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        evaluate.main(["--run", str(tmp_path / "nothing"), "--json"])
    assert err.value.code == 2 and "not a run folder" in capsys.readouterr().err
    run = trained("ppo_ring")
    with pytest.raises(SystemExit):
        evaluate.main(["--run", str(run), "--lengths", "50"])
    assert "22 vehicles" in capsys.readouterr().err


def test_every_av_traffic_env_declares_its_human_baseline():
    """``evaluate --run`` finds the baseline through the declared ``HasHumanBaseline``, on the
    envs that switch their AVs by ``controller`` (TrafficEnv, imitation) as on those that do by
    ``av_controller`` (the rings, the figure eight); the grids' agent is the lights (no AVs)."""
    for name in registered():
        if name.startswith(("ant-", "grid")):
            continue
        env, _ = make(name)
        assert isinstance(env, HasHumanBaseline), name
        field = env.human_field
        twin = evaluate.human_twin(env)
        assert getattr(twin, field) == "human" and getattr(env, field) != "human"
        assert dataclasses.replace(twin, **{field: getattr(env, field)}) == env
    for name in ("merge0-v0", "figureeight0-v0"):  # the twin's network is built outside jit
        env, params = make(name)
        jax.eval_shape(evaluate.human_twin(env).reset, jax.random.PRNGKey(0), params)
    grid, _ = make("grid0-v0")
    with pytest.raises(ValidationError, match="grid0-v0 has no human baseline"):
        evaluate.human_twin(grid)
