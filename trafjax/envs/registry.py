"""``make(name, **options) -> (env, params)``, the list of registered environments, the static
options a run folder records (``static_options``, ``pinned_options``) and params overrides."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from trafjax.envs.base import Env
from trafjax.envs.bottleneck import BottleneckImitationEnv
from trafjax.envs.figure_eight import FigureEight1Env, FigureEight2Env, FigureEightEnv
from trafjax.envs.flow_bottleneck import (
    FlowBottleneck1Env,
    FlowBottleneck2Env,
    FlowBottleneckEnv,
)
from trafjax.envs.grid import Grid1Env, GridEnv
from trafjax.envs.hrl_traffic import HighwayHRLEnv, RingHRLEnv
from trafjax.envs.i210 import I210ImitationEnv
from trafjax.envs.merge import Merge1Env, Merge2Env, MergeEnv, OpenMergeEnv
from trafjax.envs.perturbed_ring import PerturbedRingEnv
from trafjax.envs.platoon import PlatoonImitationEnv
from trafjax.envs.ring import RingEnv
from trafjax.validation import ValidationError


def _ant(class_name: str) -> Callable[..., Env]:
    """Constructor of the ant env ``trafjax.ant.<class_name>``, imported on first use so that
    trafjax imports without MuJoCo."""

    def build(**options) -> Env:
        try:
            import trafjax.ant as ant
        except ImportError as e:
            raise ImportError(f"the ant tasks need MuJoCo and MJX ({e}); install them with "
                              'pip install -e ".[ant]"') from e
        return getattr(ant, class_name)(**options)

    build.__name__ = build.__qualname__ = class_name
    return build


REGISTRY: dict[str, Callable[..., Env]] = {
    "ring-v0": RingEnv,
    "ring-hrl-v0": RingHRLEnv,
    "highway-hrl-v0": HighwayHRLEnv,
    "platoon-imitation-v0": PlatoonImitationEnv,
    "bottleneck-imitation-v0": BottleneckImitationEnv,
    "i210-imitation-v0": I210ImitationEnv,
    "merge0-v0": MergeEnv,
    "merge1-v0": Merge1Env,
    "merge2-v0": Merge2Env,
    "open-merge-v0": OpenMergeEnv,
    "perturbed-ring-v0": PerturbedRingEnv,
    "bottleneck0-v0": FlowBottleneckEnv,
    "bottleneck1-v0": FlowBottleneck1Env,
    "bottleneck2-v0": FlowBottleneck2Env,
    "grid0-v0": GridEnv,
    "grid1-v0": Grid1Env,
    "figureeight0-v0": FigureEightEnv,
    "figureeight1-v0": FigureEight1Env,
    "figureeight2-v0": FigureEight2Env,
    "ant-maze-v0": _ant("AntMazeEnv"),
    "ant-four-rooms-v0": _ant("AntFourRoomsEnv"),
    "ant-gather-v0": _ant("AntGatherEnv"),
}
"""Environment name -> constructor taking the env's static options as keywords."""


def make(name: str, **options):
    """Build a registered environment; ``options`` set its static fields (e.g.
    ``make("ring-v0", av_controller="follower_stopper")``). Returns ``(env, default params)``.

    An unknown name or option, or an option outside its range (including options whose default
    params cannot run, e.g. more vehicles than fit on the ring), is a one-line
    ``ValidationError``."""
    if name not in REGISTRY:
        raise ValidationError(f"unknown environment {name!r}; available: "
                              f"{', '.join(sorted(REGISTRY))}")
    constructor = REGISTRY[name]
    if dataclasses.is_dataclass(constructor):
        known = {f.name for f in dataclasses.fields(constructor) if f.init and f.name != "name"}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValidationError(f"{name}: unknown option(s) {unknown}; options: "
                                  f"{', '.join(sorted(known))}")
    env = constructor(**options)
    params = env.default_params()
    env.check_params(params)
    return env, params


JSON_SCALARS = (bool, int, float, str)


def static_options(env: Env) -> dict:
    """The static options of ``env`` (``make``'s keywords, ``name`` aside) whose values are JSON
    scalars: what a run folder records, so that a default changed later does not change how an
    old run is rebuilt."""
    if not dataclasses.is_dataclass(env):
        return {}
    return {f.name: getattr(env, f.name) for f in dataclasses.fields(env)
            if f.init and f.name != "name" and isinstance(getattr(env, f.name), JSON_SCALARS)}


UNRECORDED_STATIC_OPTIONS = {"highway-hrl-v0": {"warmup_steps": 500, "num_slots": 200}}
"""Static options of the run folders written before run folders recorded them (Dec 25,
2026), for the envs whose defaults have changed since and were the same for every such run:
``highway-hrl-v0`` warmed up 500 steps on 200 slots until it took Ch. 4's 1500-step warm-up
and its jam capacity of 400 slots. (ring-hrl-v0's warm-up changed before the recording began,
so its unrecorded runs hold either value and are rebuilt with today's.)"""


def pinned_options(name: str, options: dict, recorded: dict) -> dict:
    """``options`` plus each ``recorded`` static option (``static_options`` of the env a run was
    trained on) whose value ``make(name, **options)`` no longer has by default: the options that
    rebuild the env as it was. Options the env no longer has are left out, and an env not in
    the registry (one a caller built itself) keeps ``options``."""
    if name not in REGISTRY:
        return options
    today = static_options(REGISTRY[name](**options))
    changed = {k: v for k, v in recorded.items()
               if k in today and k not in options and today[k] != v}
    return {**options, **changed}


def with_overrides(params, overrides: dict):
    """``params`` with every ``{"field": value}`` of ``overrides`` set; a dotted key
    (``"obs.follower_stopper.c"``) reaches a field of a nested params struct."""
    for key, value in overrides.items():
        params = replace_path(params, key.split("."), value)
    return params


def replace_path(struct_value, path: list[str], value):
    """``struct_value`` with the field at ``path`` (names of nested dataclass fields) set."""
    head, rest = path[0], path[1:]
    names = ({f.name for f in dataclasses.fields(struct_value)}
             if dataclasses.is_dataclass(struct_value) else set())
    if head not in names:
        raise ValueError(f"{type(struct_value).__name__} has no field {head!r}")
    inner = replace_path(getattr(struct_value, head), rest, value) if rest else value
    return struct_value.replace(**{head: inner})


def registered() -> list[str]:
    return sorted(REGISTRY)
