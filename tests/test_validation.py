"""Validation at the boundary of the simulator, the envs and the CLIs; NaN never passes as a
result: ranges, feasibility, non-finite actions and states, malformed drives, earlier outputs."""

import json

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import trafjax  # noqa: F401  (registers the gymnasium envs)
from trafjax import evaluate, simulate
from trafjax.envs import make
from trafjax.sim import models, scenarios
from trafjax.sim.step import rollout
from trafjax.validation import FRACTION, POSITIVE_INT, Range, ValidationError

SHORT = {"warmup_steps": 10, "horizon": 20}


# ------------------------------------------------------------------------ the Range formula


def test_range_describes_and_holds():
    assert Range(0.0, low_open=True).describe() == "a finite number > 0"
    assert FRACTION.describe() == "a finite number in [0, 1]"
    assert POSITIVE_INT.describe() == "an integer >= 1"
    assert FRACTION.holds(0.0) and FRACTION.holds(1.0) and not FRACTION.holds(1.5)
    assert not Range().holds(float("nan")) and not Range().holds(float("inf"))
    assert not POSITIVE_INT.holds(2.5) and POSITIVE_INT.holds(3)
    assert not Range().holds("abc") and not Range().holds(True)
    assert Range(0.0).holds(np.array([0.0, 3.0])) and not Range(0.0).holds(np.array([1.0, -1.0]))


# ------------------------------------------------------------------ the Python API of the sim


@pytest.mark.parametrize("kwargs, message", [
    ({"length": float("nan")}, "road.length = nan: must be a finite number in (0, 50000]"),
    ({"length": -260.0}, "road.length = -260"),
    ({"num_vehicles": 100, "length": 260.0}, "100 vehicles x 5 m = 500 m"),
    ({"num_vehicles": 0}, "num_slots = 0"),
    ({"dt": 0.0}, "dt = 0: must be a finite number in (0, 2]"),
    ({"noise": float("nan")}, "noise = nan"),
    ({"human": {"a": 0.0}}, "human.a = 0: must be a finite number >= 0.01"),
    ({"num_av": 30}, "num_av = 30"),
])
def test_ring_builder_refuses_bad_values_in_one_line(kwargs, message):
    with pytest.raises(ValidationError) as err:
        scenarios.ring(**kwargs)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_open_road_refuses_negative_inflow_and_fraction_above_one():
    with pytest.raises(ValidationError, match="inflow_rate = -5"):
        scenarios.open_road(inflow_rate=-5.0)
    with pytest.raises(ValidationError, match="inflow_av_fraction = 1.5"):
        scenarios.open_road(av_fraction=1.5)


def test_controller_params_refuse_inconsistent_thresholds():
    sc, params = scenarios.ring(av_controller="follower_stopper", num_av=1)
    bad = params.replace(follower_stopper=models.FollowerStopperParams(dx20=4.0))
    with pytest.raises(ValidationError, match="increasing"):
        sc.check_params(bad)
    with pytest.raises(ValidationError, match="needs IDMParams"):
        sc.check_params(params.replace(human=models.OVMParams()))


def test_scenario_init_checks_params_the_user_changed():
    sc, params = scenarios.ring()
    with pytest.raises(ValidationError, match="road.length = 50"):
        sc.init(params.replace(road=params.road.replace(length=50.0)))


def test_a_nan_sim_state_is_flagged_not_counted_as_no_collision():
    """External NaN accelerations through the raw simulator (no env boundary) make the state
    non-finite: ``invalid`` says so, where the collision count alone would read 0."""
    sc, params = scenarios.ring(num_av=1)
    av = jnp.full((50, sc.num_slots), jnp.nan)
    final, frames = jax.jit(lambda p, k: rollout(sc.sim, p, sc.init(p), k, 50, av))(
        params, jax.random.PRNGKey(0))
    assert bool(final.invalid) and bool(frames.invalid[-1])
    ok, _ = jax.jit(lambda p, k: rollout(sc.sim, p, sc.init(p), k, 50, jnp.zeros_like(av)))(
        params, jax.random.PRNGKey(0))
    assert not bool(ok.invalid)


# ----------------------------------------------------------------------------- envs and make


@pytest.mark.parametrize("options, message", [
    ({"num_vehicles": 100}, "100 vehicles"), ({"horizon": -5}, "horizon = -5"),
    ({"bogus": 1}, "unknown option(s) ['bogus']"), ({"av_controller": "x"}, "av_controller"),
    ({"horizon": "abc"}, "horizon = 'abc'"),
])
def test_make_refuses_bad_options(options, message):
    with pytest.raises(ValidationError) as err:
        make("ring-v0", **options)
    assert message in str(err.value)


def test_ring_params_must_fit_the_vehicles():
    env, params = make("ring-v0")
    with pytest.raises(ValidationError, match="length_min = 100: must be > 22 vehicles"):
        env.check_params(params.replace(length_min=100))
    with pytest.raises(ValidationError, match="length_max = 200: must be >= length_min"):
        env.check_params(params.replace(length_max=200))


@pytest.mark.parametrize("name, options", [
    ("ring-v0", SHORT), ("ring-hrl-v0", SHORT), ("highway-hrl-v0", {"warmup_steps": 10}),
])
def test_a_nan_action_is_read_as_zero_and_counted(name, options):
    env, params = make(name, **options)
    obs, state = jax.jit(env.reset)(jax.random.PRNGKey(0), params)  # op by op costs more CPU
    step = jax.jit(env.step)
    shape = env.action_space(params).shape
    nan = jnp.full(shape, jnp.nan)
    o_nan, s_nan, r_nan, term, _, info = step(jax.random.PRNGKey(1), state, nan, params)
    o_zero, s_zero, r_zero, *_ = step(jax.random.PRNGKey(1), state, jnp.zeros(shape), params)
    assert int(info["invalid_actions"]) == int(np.prod(shape))
    assert not bool(info["numerically_invalid"]) and not bool(term)
    np.testing.assert_array_equal(o_nan, o_zero)
    np.testing.assert_array_equal(s_nan.traffic.position, s_zero.traffic.position)
    assert float(r_nan) == float(r_zero)
    inf = jnp.full(shape, jnp.inf)
    o_inf, *_ = step(jax.random.PRNGKey(1), state, inf, params)
    assert np.all(np.isfinite(o_inf))


@pytest.mark.parametrize("name", ["ring-v0", "ring-hrl-v0"])
def test_a_non_finite_traffic_state_terminates_with_zero_obs_and_reward(name):
    env, params = make(name, **SHORT)
    _, state = jax.jit(env.reset)(jax.random.PRNGKey(0), params)
    poisoned = state.replace(traffic=state.traffic.replace(
        speed=state.traffic.speed.at[3].set(jnp.nan)))
    shape = env.action_space(params).shape
    obs, after, reward, terminated, truncated, info = jax.jit(env.step)(
        jax.random.PRNGKey(1), poisoned, jnp.zeros(shape), params)
    assert bool(terminated) and not bool(truncated) and bool(info["numerically_invalid"])
    assert float(reward) == 0.0 and np.all(np.asarray(obs) == 0.0)


def test_gymnasium_adapter_rejects_non_finite_actions_and_bad_params():
    env = gymnasium.make("trafjax/ring-v0", **SHORT)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.array([np.nan], np.float32))
    obs, *_ = env.step(np.array([0.5], np.float32))  # the env still works after the refusal
    assert np.all(np.isfinite(obs))
    vec = gymnasium.make_vec("trafjax/ring-v0", num_envs=2, **SHORT)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="non-finite"):
        vec.step(np.array([[0.0], [np.inf]], np.float32))
    from trafjax.envs.gym import GymnasiumEnv

    raw, params = make("ring-v0", **SHORT)
    with pytest.raises(ValidationError, match="length_min"):
        GymnasiumEnv(raw, params.replace(length_min=-1))
    with pytest.raises(ValidationError, match="unknown option"):
        gymnasium.make("trafjax/ring-v0", bogus=3)


# ------------------------------------------------------------------------------------ CLIs


@pytest.mark.parametrize("args, message", [
    (["--length", "nan"], "road.length = nan"), (["--dt", "0"], "dt = 0"),
    (["--noise", "nan"], "noise = nan"), (["--vehicles", "100", "--length", "260"], "500 m"),
    (["--length", "-260"], "road.length = -260"), (["--vehicles", "0"], "num_slots = 0"),
    (["--length", "0"], "road.length = 0"), (["--seed", str(2**40)], "--seed"),
    (["--scenario", "open_road", "--inflow", "-5"], "inflow_rate = -5"),
    (["--scenario", "open_road", "--av-fraction", "1.5"], "inflow_av_fraction = 1.5"),
    (["--steps", "0"], "--steps 0"),
])
def test_simulate_refuses_bad_arguments_before_running(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as err:
        simulate.main([*args, "--steps", "20", "--out", str(out)] if "--steps" not in args
                      else [*args, "--out", str(out)])
    assert err.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_simulate_never_overwrites_earlier_outputs(tmp_path, capsys):
    out = tmp_path / "ring"
    assert simulate.main(["--steps", "20", "--out", str(out), "--json"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(SystemExit) as err:
        simulate.main(["--steps", "30", "--out", str(out)])
    assert err.value.code == 2 and "--overwrite" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert simulate.main(["--steps", "30", "--out", str(out), "--overwrite", "--json"]) == 0
    assert json.loads((out / "metrics.json").read_text())["steps"] == 30
    assert sorted(p.name for p in out.iterdir()) == sorted(before)  # no temporary files left


def test_simulate_refuses_out_at_a_file(tmp_path, capsys):
    target = tmp_path / "a_file"
    target.write_text("keep me")
    with pytest.raises(SystemExit):
        simulate.main(["--steps", "20", "--out", str(target)])
    assert "is a file" in capsys.readouterr().err and target.read_text() == "keep me"


@pytest.mark.parametrize("content, message", [
    ("", "missing columns"), ("time_s,position_m,speed_mps,accel_mps2\n", "0 data rows"),
    ("garbage\n\x00\x01,,\n", "missing columns"),
    ("time_s,position_m,speed_mps,accel_mps2\n0,0,1,0\n0.1,x,1,0\n", "not a number"),
    ("time_s,position_m,speed_mps,accel_mps2\n0,0,1,0\n0,1,1,0\n", "time_s must increase"),
    ("time_s,position_m,speed_mps,accel_mps2\n0,0,1,0\n0.1,nan,1,0\n", "non-finite"),
])
def test_malformed_drives_are_one_line_errors(tmp_path, capsys, content, message):
    drive = tmp_path / "drive"
    drive.mkdir()
    (drive / "trajectory.csv").write_text(content)
    with pytest.raises(ValidationError, match=message):
        scenarios.load_i24_trajectory(drive)
    with pytest.raises(SystemExit) as err:
        simulate.main(["--scenario", "platoon", "--trajectory", str(drive), "--steps", "10",
                       "--out", str(tmp_path / "out")])
    assert err.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.parametrize("args, message", [
    (["--lengths=-260"], "length_min = -260"), (["--lengths", "50"], "22 vehicles"),
    (["--seed", "-1"], "--seed -1"), (["--calibration-length", "nan"], "calibration-length"),
])
def test_evaluate_refuses_bad_arguments(capsys, args, message):
    with pytest.raises(SystemExit) as err:
        evaluate.main([*args, "--seeds", "1"])
    assert err.value.code == 2 and message in capsys.readouterr().err


# ------------------------------------------------------------------ the property-based check


IDM_FIELDS = {"v0": (0.5, 60.0), "T": (0.0, 3.0), "a": (0.05, 5.0), "b": (0.05, 5.0),
              "delta": (0.5, 8.0), "s0": (0.0, 5.0)}
RUNS = {}
ANY_FLOAT = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-10.0, 0.0))


def mostly(low: float, high: float):
    """Floats in [low, high] nine times in ten, otherwise anything (NaN, inf, negatives, huge):
    most examples are accepted, and the refusals are exercised too."""
    return st.integers(0, 9).flatmap(lambda i: ANY_FLOAT if i == 0 else st.floats(low, high))


def ring_rollout(num_vehicles: int):
    """One compiled 1000-step rollout per vehicle count (params are traced: no recompiling)."""
    if num_vehicles not in RUNS:
        sc, _ = scenarios.ring(num_vehicles, 0, 10_000.0, av_controller="human")
        RUNS[num_vehicles] = jax.jit(lambda p, k: rollout(sc.sim, p, sc.init(p), k, 1000)[0])
    return RUNS[num_vehicles]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(num_vehicles=st.sampled_from([2, 5, 22]), length=mostly(0.0, 3000.0),
       dt=mostly(0.01, 2.0), noise=mostly(0.0, 3.0),
       human=st.fixed_dictionaries({k: mostly(lo, hi) for k, (lo, hi) in IDM_FIELDS.items()}),
       seed=st.integers(0, 2**31 - 1))
def test_any_accepted_ring_simulates_finite_and_overlap_free(num_vehicles, length, dt, noise,
                                                             human, seed):
    """A scenario the builder accepts runs 1000 steps finite, with speeds >= 0 and no overlap;
    one it refuses is refused with a ValidationError (nothing else)."""
    try:
        sc, params = scenarios.ring(num_vehicles, 0, length, dt=dt, noise=noise, human=human,
                                    av_controller="human")
    except ValidationError:
        event("refused")
        return
    event("accepted")
    final = ring_rollout(num_vehicles)(params, jax.random.PRNGKey(seed))
    assert not bool(final.invalid)
    assert np.all(np.isfinite(final.position)) and np.all(np.asarray(final.speed) >= 0.0)
    assert int(final.num_collisions) == 0 and np.all(np.asarray(final.gap) >= 0.0)


def test_every_shipped_i24_drive_loads():
    from trafjax import data

    drives = data.i24_drives()
    assert len(drives) == 8
    for name in drives:
        trajectory = scenarios.load_i24_trajectory(data.i24_drive(name))
        assert trajectory["time"].shape[0] > 1000 and trajectory["position"][-1] > 10_000.0
    with pytest.raises(FileNotFoundError, match="drives: 2021"):
        data.i24_drive("no-such-drive")
