"""What a hyperparameter grid is: its axes (``--grid KEY=V1,V2,...``), its cells (one run each,
the experiment with that cell's overrides), and the compiled programs that train them.

A cell is exactly the run ``python -m trafjax.train --exp X --seeds N --seed S --set k=v ...``
would make with the grid's ``--set`` overrides followed by the cell's: the same experiment, the
same seeds (keys split from S), so a cell's folder is a genuine run folder.

Which cells share a program is decided from the programs themselves: ``program_digest`` traces
a run's vmapped ``init``, ``iteration`` and periodic evaluation to jaxprs and hashes them with
their constants. Cells whose digests agree differ only in traced hyperparameters (the config's
float fields, which every trainer reads from ``hparams``) and train as one vmapped program of
cells x seeds; anything else (network sizes, ``num_envs``, env options, ``env_params.*``, which
the trainers close over, or a float a trainer reads outside ``hparams`` such as PPO's
``init_log_std`` inside ``init``) gives one program per distinct digest.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from trafjax import experiments, runner
from trafjax.envs.base import SYNC_AXIS
from trafjax.runfolder import one_line

ENV_GROUPS = ("env_options.", "env_params.")


class GridError(ValueError):
    """A user error in a grid's flags or folder: printed as one line, exit status 2."""


@dataclasses.dataclass(frozen=True)
class Axis:
    """One ``--grid`` key and its values, as given (TOML text, one per point)."""

    key: str
    texts: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class Spec:
    """Everything that defines a grid, as ``grid.json`` records it: the base experiment
    (``Experiment.to_json`` after ``--set`` and ``--seeds``), the axes, the seed and the most
    cells one program trains (None: all that can share one)."""

    experiment: dict
    axes: tuple[Axis, ...]
    seed: int = 0
    block_size: int | None = None

    def to_json(self) -> dict:
        return {"experiment": self.experiment, "seed": self.seed, "block_size": self.block_size,
                "axes": [{"key": a.key, "values": list(a.texts)} for a in self.axes]}

    @classmethod
    def from_json(cls, raw: dict) -> Spec:
        axes = tuple(Axis(str(a["key"]), tuple(map(str, a["values"]))) for a in raw["axes"])
        block = raw["block_size"]
        return cls(dict(raw["experiment"]), axes, int(raw["seed"]),
                   None if block is None else int(block))


@dataclasses.dataclass
class Cell:
    """One point of the grid: its folder name, its overrides (``key=text``), the parsed values
    and the run they build."""

    name: str
    overrides: tuple[str, ...]
    values: tuple
    run: runner.Run


def split_values(text: str) -> list[str]:
    """'1e-4,3e-4' -> ['1e-4', '3e-4']; commas inside brackets or quotes stay ('[8],[16, 16]'
    -> ['[8]', '[16, 16]'])."""
    items, depth, quote, current = [], 0, None, ""
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append(current.strip())
            current = ""
            continue
        current += ch
    return items + [current.strip()]


def key_type(key: str, algorithm: str):
    """The type a ``--grid`` key's values must have (None: env fields, checked by the env);
    ``GridError`` for a key no run has."""
    if key.startswith(ENV_GROUPS) and key.partition(".")[2]:
        return None
    if key == "seeds":
        raise GridError("--grid seeds: give the number of seeds with --seeds (every cell "
                        "trains the same seeds)")
    cls = experiments.config_class(algorithm)
    names = [f.name for f in dataclasses.fields(cls)]
    if key not in names:
        raise GridError(f"--grid {key}: unknown key; {algorithm} config keys: "
                        f"{', '.join(names)} (or env_options.*, env_params.*)")
    return experiments.field_type(cls, key)


def label(value) -> str:
    """A value as it appears in a cell's folder name: 0.0003, 32-32, tanh, true."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list | tuple):
        return "-".join(map(label, value)) or "empty"
    if isinstance(value, float):
        return repr(value)
    return re.sub(r"[^A-Za-z0-9._+-]", "_", str(value))


def parse_axis(item: str, algorithm: str) -> tuple[Axis, list]:
    """``KEY=V1,V2,...`` -> (the axis, its parsed values); ``GridError`` for a malformed item,
    an unknown key, no values, an empty value, a value of the wrong type or a repeated value."""
    key, sep, text = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise GridError(f"--grid {item!r}: use KEY=V1,V2,... (e.g. lr=1e-4,3e-4)")
    typ = key_type(key, algorithm)
    texts = split_values(text)
    if texts == [""]:
        raise GridError(f"--grid {key}=: no values; give one or more, e.g. {key}=V1,V2")
    if "" in texts:
        raise GridError(f"--grid {key}={text}: an empty value between commas")
    values = []
    for t in texts:
        try:
            values.append(experiments.parse_value(key, t, typ))
        except experiments.ExperimentError as err:
            raise GridError(f"--grid {key}={t}: {str(err).removeprefix(f'--set {key}: ')}") \
                from None
    labels = [label(v) for v in values]
    for i, lab in enumerate(labels):
        if lab in labels[:i]:
            raise GridError(f"--grid {key}={text}: {texts[labels.index(lab)]} and {texts[i]} "
                            "are the same value")
    return Axis(key, tuple(texts)), values


def parse_axes(items: list[str], overrides: list[str], algorithm: str) -> list[tuple]:
    """Every ``--grid`` item parsed -> [(axis, values)]; a key given twice, or also in
    ``--set``, is a ``GridError``."""
    parsed = [parse_axis(item, algorithm) for item in items]
    keys = [axis.key for axis, _ in parsed]
    twice = next((k for k in keys if keys.count(k) > 1), None)
    if twice is not None:
        raise GridError(f"--grid {twice} is given twice; give all its values in one --grid")
    fixed = {o.partition("=")[0].strip() for o in overrides}
    both = next((k for k in keys if k in fixed), None)
    if both is not None:
        raise GridError(f"{both} is given by both --set and --grid; keep one")
    return parsed


def points(spec: Spec, parsed_values: list[list] | None = None) -> list[tuple]:
    """The grid's points in order (the first axis varies slowest): (folder name, overrides as
    ``key=text``, parsed values)."""
    values = parsed_values or [parse_axis(f"{a.key}={','.join(a.texts)}",
                                          spec.experiment["algorithm"])[1] for a in spec.axes]
    out = []
    for point in itertools.product(*[range(len(a.texts)) for a in spec.axes]):
        overrides = tuple(f"{a.key}={a.texts[i]}" for a, i in zip(spec.axes, point, strict=True))
        chosen = tuple(v[i] for v, i in zip(values, point, strict=True))
        name = ",".join(f"{a.key}={label(v)}" for a, v in zip(spec.axes, chosen, strict=True))
        out.append((name, overrides, chosen))
    return out


def cells_of(spec: Spec, parsed_values: list[list] | None = None,
             only: set[str] | None = None) -> list[Cell]:
    """The grid's cells in order, each built (every config and env check; a bad cell is a
    ``GridError`` naming it); ``only``: just the cells so named."""
    cells = []
    for name, overrides, chosen in points(spec, parsed_values):
        if only is not None and name not in only:
            continue
        try:
            exp = experiments.from_dict(spec.experiment["name"], spec.experiment, list(overrides))
            cells.append(Cell(name, overrides, chosen, runner.build(exp, spec.seed)))
        except (ValueError, TypeError) as err:
            raise GridError(f"cell {name}: {one_line(err)}") from None
    return cells


def program_digest(run: runner.Run) -> str:
    """A digest of the programs a run compiles: its vmapped ``init``, ``iteration`` and
    periodic evaluation, traced to jaxprs (about a second each), with their constants. Runs with
    equal digests differ at most in traced hyperparameters."""
    trainer, n = run.trainer, run.num_seeds
    keys = jax.ShapeDtypeStruct((n, 2), jnp.uint32)
    hparams = {k: jax.ShapeDtypeStruct((n,), jnp.float32) for k in trainer.default_hparams}
    init = jax.vmap(trainer.init, axis_name=SYNC_AXIS)
    states = jax.eval_shape(init, keys, hparams)
    traced = [jax.make_jaxpr(init)(keys, hparams),
              jax.make_jaxpr(jax.vmap(trainer.iteration, axis_name=SYNC_AXIS))(states)]
    evaluate = runner.make_evaluator(run)
    if evaluate is not None:
        traced.append(jax.make_jaxpr(evaluate)(states, jax.random.PRNGKey(0)))
    digest = hashlib.sha256()
    for jaxpr in traced:
        digest.update(re.sub(r" at 0x[0-9a-f]+", "", str(jaxpr)).encode())  # object addresses
        for const in map(np.asarray, jaxpr.consts):
            digest.update(f"{const.shape}{const.dtype}".encode() + const.tobytes())
    return digest.hexdigest()


def static_key(run: runner.Run) -> str:
    """The run's experiment with its traced hyperparameters blanked: runs with different keys
    never share a program (no tracing needed to tell)."""
    raw = run.experiment.to_json()
    raw["config"] = {k: v for k, v in raw["config"].items() if k not in run.trainer.default_hparams}
    return json.dumps(raw, sort_keys=True)


def programs(cells: list[Cell]) -> list[list[Cell]]:
    """The cells grouped by compiled program, in grid order of each group's first cell; only
    cells that could share one (equal ``static_key``) are traced."""
    groups: dict[str, list[Cell]] = {}
    for cell in cells:
        groups.setdefault(static_key(cell.run), []).append(cell)
    out: dict[tuple, list[Cell]] = {}
    for key, members in groups.items():
        for cell in members:
            digest = program_digest(cell.run) if len(members) > 1 else ""
            out.setdefault((key, digest), []).append(cell)
    return sorted(out.values(), key=lambda group: cells.index(group[0]))


def blocks(groups: list[list[Cell]], block_size: int | None) -> list[list[Cell]]:
    """Each program's cells in blocks of at most ``block_size`` (None: one block each)."""
    size = block_size or max(map(len, groups), default=1)
    return [group[i:i + size] for group in groups for i in range(0, len(group), size)]


def read_spec(out: Path) -> Spec:
    """The spec in ``out/grid.json``; ``GridError`` if there is none or it is damaged."""
    path = out / "grid.json"
    if not path.is_file():
        raise GridError(f"{out} is not a grid folder (no grid.json)")
    try:
        return Spec.from_json(json.loads(path.read_text()))
    except OSError as err:
        raise GridError(f"{path} cannot be read ({err.strerror})") from None
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        raise GridError(f"{path} is damaged ({one_line(err)})") from None
