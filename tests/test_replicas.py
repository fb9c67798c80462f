"""Replicas split over XLA host devices (``trafjax.replicas``, ``train --devices``): the same
per-replica results as one vmapped device, and the CLI's checks."""

import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from experiment_files import TINY_PPO_RING

from trafjax import experiments, grid, replicas, runner

SPLIT_CHECKS = r"""
import jax
from trafjax import replicas
replicas.set_host_devices(4)
import jax.numpy as jnp
from trafjax.envs.base import any_across_replicas

assert jax.device_count() == 4
# the largest divisor of the replicas that fits the devices (and the limit)
assert [replicas.devices_for(n) for n in (1, 2, 3, 4, 6, 8)] == [1, 2, 3, 4, 3, 4]
assert replicas.devices_for(8, 2) == 2 and replicas.devices_for(3, 2) == 1

def step(state, scale):
    # as AutoReset: a cond on a predicate OR-ed over the replicas (one block per device when
    # split), whose branch selects per replica, so each replica's result is its own either way
    grow = state["x"][0] > 2.0
    x = jax.lax.cond(any_across_replicas(grow),
                     lambda x: jnp.where(grow, x * scale + 1.0, x), lambda x: x, state["x"])
    return {"x": x, "n": state["n"] + 1}, jnp.sum(x)

states = {"x": jnp.arange(8 * 3, dtype=jnp.float32).reshape(8, 3) / 4.0,
          "n": jnp.zeros(8, jnp.int32)}
one = replicas.over_replicas(step, 8, max_devices=1)
split = replicas.over_replicas(step, 8, donate=True)
expect_states, expect_sums = one(states, 1.5)
got_states, got_sums = split(dict(states), 1.5)
assert len(got_sums.sharding.device_set) == 4, got_sums.sharding
for a, b in [(expect_sums, got_sums), (expect_states["x"], got_states["x"]),
             (expect_states["n"], got_states["n"])]:
    assert a.shape == b.shape and (jax.device_get(a) == jax.device_get(b)).all()
# a second call takes the split states it returned (already on the devices)
again, _ = split(got_states, 1.5)
assert again["n"].tolist() == [2] * 8
print("ok")
"""


def test_split_replicas_equal_one_device():
    out = subprocess.run([sys.executable, "-c", SPLIT_CHECKS], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("ok")


def test_host_devices_after_jax_started_is_one_clear_error():
    np.asarray(jnp.zeros(1))  # JAX has started in this process
    replicas.set_host_devices(1)  # one device is what it has: nothing to change
    with pytest.raises(RuntimeError, match="already started"):
        replicas.set_host_devices(2)
    with pytest.raises(ValueError, match="at least 1"):
        replicas.set_host_devices(0)


def test_train_devices_flag_trains_as_one_device_does(tmp_path):
    exp_file = tmp_path / "tiny_ppo.toml"
    # test_train's and test_evaluate_run's tiny run: its one-device programs are often cached
    exp_file.write_text(TINY_PPO_RING.format(total_steps=640))
    split_dir, one_dir = tmp_path / "split", tmp_path / "one"
    cli = [sys.executable, "-m", "trafjax.train", "--exp", str(exp_file), "--no-progress"]
    out = subprocess.run(cli + ["--devices", "2", "--out", str(split_dir)], capture_output=True,
                         text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    runner.train(experiments.load(str(exp_file)), one_dir, progress=False)
    split = pd.read_csv(split_dir / "metrics.csv").drop(columns="wall_s")
    one = pd.read_csv(one_dir / "metrics.csv").drop(columns="wall_s")
    assert list(split.columns) == list(one.columns) and len(split) == len(one) == 16 * 2
    # the same training up to float32 rounding (each device's matmuls see another batch)
    np.testing.assert_allclose(split.to_numpy(float), one.to_numpy(float), rtol=1e-4, atol=1e-4)

    bad = subprocess.run(cli + ["--devices", "0", "--out", str(tmp_path / "bad")],
                         capture_output=True, text=True)
    assert bad.returncode == 2
    assert bad.stderr.strip() == "error: --devices 0: must be > 0"
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("argv, line", [
    (["--devices", "0"], "error: --devices 0: must be > 0"),
    (["--devices", "2", "--backend", "ray"], "error: --devices goes with --backend local"),
])
def test_grid_devices_flag_misuse_is_one_line(tmp_path, capsys, argv, line):
    out = tmp_path / "grid"
    status = grid.main(["--exp", "ppo_ring", "--grid", "lr=1e-3,3e-4", *argv, "--out", str(out)])
    assert status == 2
    assert capsys.readouterr().err.strip() == line
    assert not out.exists()
