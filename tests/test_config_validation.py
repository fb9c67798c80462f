"""Algorithm configs declare each field's valid range and are checked once, on construction: the
defaults and every shipped experiment validate; a bad value, through the Python API or an
experiment override, is one ``ValidationError`` line naming the field and the value."""

from __future__ import annotations

import dataclasses
import typing

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from trafjax import experiments, train
from trafjax.rl import networks
from trafjax.validation import ValidationError, format_value, validate

ALGORITHMS = sorted(experiments.ALGORITHMS)
EXPERIMENT = {"ppo": "ppo_ring", "trpo": "trpo_ring", "td3": "td3_ring", "es": "es_ring",
              "ars": "ars_ring", "hierarchy": "cher_ring", "imitation": "dagger_i24"}
"""One shipped experiment per algorithm, for the override tests."""

NAN, INF = float("nan"), float("inf")
COMMON = [("lr", NAN), ("lr", INF), ("lr", -1.0), ("lr", 0.0), ("gamma", NAN), ("gamma", 1.5),
          ("gamma", -0.1), ("num_envs", 0), ("total_steps", 0), ("total_steps", 100),
          ("activation", "sigmoid")]
"""(field, bad value) for every algorithm that has the field."""

OWN = {
    "ppo": [("num_minibatches", 0), ("num_minibatches", 7), ("num_epochs", 0), ("num_steps", 0),
            ("gae_lambda", 1.01), ("clip_eps", 0.0), ("max_grad_norm", NAN),
            ("ent_coef", -0.01), ("init_log_std", INF), ("policy_hidden", (0,)),
            ("value_hidden", (64, -1))],
    "trpo": [("max_kl", 0.0), ("cg_iters", 0), ("cg_damping", -0.1), ("fisher_subsample", 0),
             ("backtrack_coeff", 1.0), ("backtrack_iters", 0), ("baseline", "mlp"),
             ("value_lr", NAN), ("value_epochs", 0), ("value_minibatches", 0),
             ("policy_hidden", (0,))],
    "td3": [("steps_per_iter", 0), ("train_freq", 0), ("gradient_steps", 0),
            ("random_steps", -1), ("buffer_size", 0), ("batch_size", 0), ("policy_delay", 0),
            ("tau", 0.0), ("tau", 1.5), ("actor_lr", NAN), ("critic_lr", -1.0),
            ("exploration_noise", -0.1), ("target_noise", NAN), ("reward_scale", 0.0),
            ("actor_hidden", (0,)), ("steps_per_iter", 999), ("buffer_size", 1)],
    "es": [("num_iterations", 0), ("num_directions", 0), ("episodes_per_member", 0),
           ("episode_length", 0), ("sigma", 0.0), ("l2_coef", -1.0), ("hidden", (0,)),
           ("decay", 0.0), ("decay", 1.5), ("eval_members", 0)],
    "ars": [("num_iterations", 0), ("num_directions", 0), ("top_b", 0), ("top_b", 26),
            ("episode_length", 0), ("nu", INF), ("nu", 0.0), ("decay", NAN),
            ("eval_members", 0)],
    "hierarchy": [("variant", "feudal"), ("meta_period", 0), ("steps_per_iter", 30),
                  ("manager_actor_period", 15), ("manager_critic_period", 0),
                  ("hiro_candidates", 1), ("subgoal_testing_rate", 1.5),
                  ("cooperative_gain", -0.01), ("delta", NAN), ("lambda_lr", 0.0),
                  ("worker_obs_size", -1), ("frozen_worker_seed", -1), ("buffer_size", 10),
                  ("critic_hidden", (0,)), ("tau", 0.0)],
    "imitation": [("variant", "gail"), ("num_iterations", 0), ("expert_rollouts", -1),
                  ("rollouts_per_iter", 0), ("updates_per_iter", 0), ("batch_size", 0),
                  ("buffer_size", 0), ("sample_every", 0), ("beta", 1.5), ("dropout", 1.0),
                  ("dropout", -0.1), ("hidden", (0,))],
}
"""(field, bad value) of each algorithm's own fields, including its cross-field rules."""


def config_class(algorithm: str):
    return experiments.config_class(algorithm)


def field_names(algorithm: str) -> set[str]:
    return {f.name for f in dataclasses.fields(config_class(algorithm))}


BAD = [(algo, name, value) for algo in ALGORITHMS
       for name, value in COMMON + OWN[algo] if name in field_names(algo)]


def toml_text(value) -> str:
    """``value`` as ``--set`` text (TOML: nan, inf, [0], a bare word)."""
    if isinstance(value, tuple):
        return "[" + ", ".join(map(str, value)) + "]"
    return str(value)


def test_activation_names_are_one_definition():
    assert set(typing.get_args(networks.Activation)) == set(networks.ACTIVATIONS)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_default_config_validates(algorithm):
    config = config_class(algorithm)()
    validate(config)
    declared = [f for f in dataclasses.fields(config) if "check" in f.metadata]
    numeric = [f for f in dataclasses.fields(config)
               if isinstance(getattr(config, f.name), int | float | tuple)
               and not isinstance(getattr(config, f.name), bool)]
    assert {f.name for f in numeric} == {f.name for f in declared}  # every number has a range


@pytest.mark.parametrize("name", experiments.available())
def test_shipped_experiment_config_validates(name):
    validate(experiments.load(name).config)


@pytest.mark.parametrize("algorithm, field, value", BAD)
def test_bad_value_is_refused_through_the_python_api(algorithm, field, value):
    with pytest.raises(ValidationError) as err:
        config_class(algorithm)(**{field: value})
    message = str(err.value)
    assert message.startswith(f"{field} = {format_value(value)}: must be ")
    assert "\n" not in message


@pytest.mark.parametrize("algorithm, field, value", BAD)
def test_bad_value_is_refused_through_an_override(algorithm, field, value):
    name = EXPERIMENT[algorithm]
    with pytest.raises(experiments.ExperimentError) as err:
        experiments.load(name, [f"{field}={toml_text(value)}"])
    message = str(err.value)
    assert "\n" not in message and field in message
    assert format_value(value) in message


def test_dynamic_lambda_needs_cher():
    with pytest.raises(ValidationError, match="dynamic_lambda needs variant = 'cher'"):
        config_class("hierarchy")(variant="hrl", dynamic_lambda=True)


def test_cli_reports_a_bad_config_in_one_line(capsys):
    assert train.main(["--exp", "ppo_ring", "--set", "num_envs=0"]) == 2
    assert capsys.readouterr().err.strip() == (
        "error: ppo_ring: bad config: num_envs = 0: must be an integer >= 1")


# --- property: a config constructs (and then satisfies every declared range) or is refused ----

FLOATS = st.one_of(st.floats(0.0, 1.0), st.floats(allow_nan=True, allow_infinity=True),
                   st.sampled_from([0.0, 1.0, -1.0, NAN, INF, -INF]))


def value_strategy(hint, default):
    """Values of a field's declared type, valid or not: counts around zero and around the
    default, floats including nan / inf, layer sizes, Literal names and unknown names."""
    if typing.get_origin(hint) is typing.Literal:
        return st.sampled_from(typing.get_args(hint) + ("sigmoid", ""))
    if hint is bool:
        return st.booleans()
    if hint is int:
        return st.one_of(st.integers(-2, 64), st.integers(-1, 2 * max(default, 1)))
    if hint is float:
        return FLOATS
    if typing.get_origin(hint) is tuple:
        return st.lists(st.integers(-1, 64), max_size=3).map(tuple)
    return st.text(max_size=4)


@st.composite
def overrides(draw, algorithm: str):
    """Keyword arguments setting up to four of the config's fields to random values."""
    cls = config_class(algorithm)
    hints, defaults = typing.get_type_hints(cls), cls()
    names = draw(st.lists(st.sampled_from([f.name for f in dataclasses.fields(cls)]),
                          unique=True, max_size=4))
    return {name: draw(value_strategy(hints[name], getattr(defaults, name))) for name in names}


def assert_constructs_or_refuses(algorithm: str, kwargs: dict):
    cls = config_class(algorithm)
    try:
        config = cls(**kwargs)
    except ValidationError:
        return
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if "check" in f.metadata:
            assert f.metadata["check"].holds(value), (f.name, value)
        if typing.get_origin(hints[f.name]) is typing.Literal:
            assert value in typing.get_args(hints[f.name])
    assert config.num_iterations >= 1


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_random_values_construct_or_raise_validation_error(algorithm):
    @settings(max_examples=150, deadline=None, derandomize=True)
    @given(overrides(algorithm))
    def check(kwargs):
        assert_constructs_or_refuses(algorithm, kwargs)

    check()


# --- the ant tasks' static options and params ----------------------------------------------

ANT_BAD_OPTIONS = [("AntMazeEnv", "cell", 0.0), ("AntFourRoomsEnv", "cell", NAN),
                   ("AntMazeEnv", "horizon", 0), ("AntMazeEnv", "goal_high", -5.0),
                   ("AntMazeEnv", "eval_goals", ()), ("AntMazeEnv", "goal_sampling", "grid"),
                   ("AntGatherEnv", "num_bins", 0), ("AntGatherEnv", "num_apples", -1),
                   ("AntGatherEnv", "num_apples", 100)]
ANT_BAD_PARAMS = [("AntMazeEnv", "goal_index", 3), ("AntMazeEnv", "goal_index", -2),
                  ("AntMazeEnv", "reward_scale", NAN), ("AntMazeEnv", "qpos_noise", -0.1),
                  ("AntGatherEnv", "fall_z_min", 2.0), ("AntGatherEnv", "sensor_span", 7.0),
                  ("AntGatherEnv", "sensor_range", 0.0)]


def ant_env_class(name: str):
    return getattr(pytest.importorskip("trafjax.ant.envs"), name)


@pytest.mark.parametrize("name", ["AntMazeEnv", "AntFourRoomsEnv", "AntGatherEnv"])
def test_ant_defaults_validate(name):
    validate(ant_env_class(name)().default_params())


@pytest.mark.parametrize("name, field, value", ANT_BAD_OPTIONS)
def test_bad_ant_option_is_refused(name, field, value):
    with pytest.raises(ValidationError, match=field):
        ant_env_class(name)(**{field: value})


@pytest.mark.parametrize("name, field, value", ANT_BAD_PARAMS)
def test_bad_ant_param_is_refused(name, field, value):
    params = ant_env_class(name)().default_params()
    with pytest.raises(ValidationError, match=field):
        validate(params.replace(**{field: value}))
