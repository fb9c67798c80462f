"""Named experiments: small TOML files shipped in this package (``trafjax/experiments/*.toml``,
found with ``importlib.resources``, so a wheel install works from any directory) and the
algorithms they name.

An experiment file holds the algorithm, the env (with static ``env_options`` and traced
``env_params`` overrides), the number of seeds and the algorithm's config::

    algorithm = "ppo"
    env = "ring-v0"
    seeds = 3
    [config]
    total_steps = 20_000_000

``--set key=value`` overrides a config field (``lr=1e-3``), ``seeds``, the env (``env=merge1-v0``:
one experiment file serves the variants of a benchmark) or an env field
(``env_options.horizon=1000``, ``env_params.reward_accel=2.0``), with type checking.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.resources
import tomllib
import typing
from pathlib import Path
from typing import Any

EXPERIMENTS = importlib.resources.files(__name__)
"""The shipped experiment files (a ``Traversable``: a folder, or a folder inside a zip)."""

ALGORITHMS = {
    "ppo": ("trafjax.rl.ppo", "PPOConfig"),
    "trpo": ("trafjax.rl.trpo", "TRPOConfig"),
    "td3": ("trafjax.rl.td3", "TD3Config"),
    "es": ("trafjax.rl.es", "ESConfig"),
    "ars": ("trafjax.rl.ars", "ARSConfig"),
    "hierarchy": ("trafjax.hrl.hierarchy", "HierarchyConfig"),
    "imitation": ("trafjax.imitation.dagger", "ImitationConfig"),
}
"""Algorithm name -> (module with ``make_train``, its config dataclass)."""


class ExperimentError(ValueError):
    """A user error in an experiment name or override: printed as one line, exit status 2."""


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    algorithm: str
    env: str
    config: Any  # the algorithm's config dataclass
    env_options: dict
    env_params: dict
    seeds: int = 1
    description: str = ""

    def to_json(self) -> dict:
        return {"name": self.name, "algorithm": self.algorithm, "env": self.env,
                "config": dataclasses.asdict(self.config), "env_options": self.env_options,
                "env_params": self.env_params, "seeds": self.seeds,
                "description": self.description}


def algorithm_module(name: str):
    if name not in ALGORITHMS:
        raise ExperimentError(f"unknown algorithm {name!r}; available: {', '.join(ALGORITHMS)}")
    return importlib.import_module(ALGORITHMS[name][0])


def config_class(name: str):
    return getattr(algorithm_module(name), ALGORITHMS[name][1])


def available() -> list[str]:
    return sorted(p.name.removesuffix(".toml") for p in EXPERIMENTS.iterdir()
                  if p.name.endswith(".toml"))


def load(name: str, overrides: list[str] | None = None) -> Experiment:
    """Load the shipped experiment ``name`` (or a path to a .toml file) and apply
    ``overrides``."""
    path = Path(name)
    if path.suffix == ".toml":
        if not path.is_file():
            raise ExperimentError(f"no experiment file {name}")
        text, stem = path.read_text(), path.stem
    else:
        resource = EXPERIMENTS / f"{name}.toml"
        if not resource.is_file():
            raise ExperimentError(f"unknown experiment {name!r}; available: "
                                  f"{', '.join(available())}")
        text, stem = resource.read_text(), name
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ExperimentError(f"{name}: not a valid TOML file ({err})") from None
    return from_dict(stem, raw, overrides or [])


def from_dict(name: str, raw: dict, overrides: list[str]) -> Experiment:
    cls = config_class(raw["algorithm"])
    config_fields = {f.name: f for f in dataclasses.fields(cls)}
    config = dict(raw.get("config", {}))
    unknown = set(config) - set(config_fields)
    if unknown:
        raise ExperimentError(f"{name}: unknown {raw['algorithm']} config keys {sorted(unknown)}")
    config = {k: coerce(k, v, field_type(cls, k)) for k, v in config.items()}
    env_options, env_params = dict(raw.get("env_options", {})), dict(raw.get("env_params", {}))
    seeds, env = int(raw.get("seeds", 1)), raw["env"]
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep:
            raise ExperimentError(f"--set {item!r}: use key=value")
        key = key.strip()
        if key == "seeds":
            seeds = parse_value(key, text, int)
        elif key == "env":
            env = parse_value(key, text, str)
        elif key.startswith(("env_options.", "env_params.")):
            group, _, field = key.partition(".")
            target = env_options if group == "env_options" else env_params
            target[field] = parse_value(key, text, None)
        elif key in config_fields:
            config[key] = parse_value(key, text, field_type(cls, key))
        else:
            raise ExperimentError(
                f"--set {key}: unknown key; {raw['algorithm']} config keys: "
                f"{', '.join(config_fields)} (or seeds, env, env_options.*, env_params.*)")
    if seeds < 1:
        raise ExperimentError(f"seeds must be >= 1, got {seeds}")
    try:
        cfg = cls(**config)
    except (TypeError, ValueError) as err:
        raise ExperimentError(f"{name}: bad config: {err}") from None
    return Experiment(name, raw["algorithm"], env, cfg, env_options, env_params, seeds,
                      raw.get("description", ""))


def field_type(cls, name: str):
    return typing.get_type_hints(cls)[name]


def parse_value(key: str, text: str, typ):
    """Parse ``text`` as TOML (so 3e-4, true, "x", [64, 64] work) and check it against ``typ``."""
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        value = text  # a bare word: a string
    return value if typ is None else coerce(key, value, typ)


def coerce(key: str, value, typ):
    """``value`` as ``typ`` (int, float, bool, str, tuple[int, ...], a Literal of strings) or an
    ExperimentError."""
    origin = typing.get_origin(typ)
    if origin is typing.Literal:
        if value in typing.get_args(typ):
            return value
        raise ExperimentError(f"--set {key}: expected one of {typing.get_args(typ)}, "
                              f"got {value!r}")
    ok = {
        bool: isinstance(value, bool),
        int: isinstance(value, int) and not isinstance(value, bool),
        float: isinstance(value, int | float) and not isinstance(value, bool),
        str: isinstance(value, str),
    }
    if origin is tuple:
        if isinstance(value, list | tuple) and all(isinstance(v, int) for v in value):
            return tuple(value)
    elif typ in ok and ok[typ]:
        return typ(value)
    name = getattr(typ, "__name__", str(typ))
    raise ExperimentError(f"--set {key}: expected {name}, got {value!r}")
