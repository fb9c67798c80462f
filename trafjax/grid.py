"""A hyperparameter grid over any experiment: ``python -m trafjax.grid``.

    python -m trafjax.grid --exp NAME --grid KEY=V1,V2,... [--grid ...] [--seeds N] [--seed S]
                           [--set key=value ...] [--out DIR] [--overwrite] [--block-size K]
                           [--backend local|ray] [--address HOST:PORT] [--task-cpus C]
                           [--devices D]
    python -m trafjax.grid --resume DIR [--backend ...] [--devices D]

Every cell (one value of each ``--grid`` key) is one run folder, ``DIR/KEY=VALUE,...``, the run
``python -m trafjax.train --exp NAME --seeds N --seed S --set ... --set KEY=VALUE ...`` would
make (same config, same seeds), so ``python -m trafjax.evaluate --run DIR/CELL`` works on each.
Cells that differ only in traced hyperparameters (the config's float fields: ``lr``, ``gamma``,
...) train as one compiled program, vmapped over cells x seeds; cells that change a shape or a
constant of the program (network sizes, ``num_envs``, ``env_options.*``, ``env_params.*``) get one
program each, run in turn (``--backend local``) or as parallel Ray tasks (``--backend ray``:
``--address`` joins a cluster, otherwise a local Ray instance starts). ``--block-size K`` puts at
most K cells in one program (blocks are the same on both backends, so are the numbers).
``--devices D`` (local backend) splits each program's cells x seeds over D XLA host devices, as
``train --devices`` does (the numbers then differ from one device's in the last float32 bits).

The grid folder also holds ``grid.json`` (the grid, for ``--resume``), ``grid.csv`` and
``grid.md`` (final return per cell, mean and spread over seeds, wall time) and ``grid.png`` (a
heat map for a 2-D grid, learning curves per cell otherwise). ``--resume DIR`` finishes an
interrupted grid: finished cells are skipped, interrupted ones continue from their checkpoints.

Exit status 2: a user error (one line, nothing written); 1: an I/O error; 130 / 143: stopped by
SIGINT / SIGTERM (at a chunk boundary, with checkpoints). A cell that diverges is recorded as
such (grid.csv ``status``) and the others go on.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import time
from pathlib import Path

from tqdm import tqdm

from trafjax import compile_cache, experiments, grid_ray, replicas, runner
from trafjax.checkpoint import CheckpointError
from trafjax.fileio import write_text_atomic
from trafjax.grid_plan import (
    GridError,
    Spec,
    blocks,
    cells_of,
    parse_axes,
    points,
    programs,
    read_spec,
)
from trafjax.grid_ray import run_ray
from trafjax.grid_report import GRID_FILES, write_report
from trafjax.grid_run import block_steps, pending, run_local
from trafjax.guards import stop_requests
from trafjax.runfolder import RunFolderError, clear_run_files
from trafjax.train import error, quiet_libraries

SPEC_FLAGS = ("--exp", "--grid", "--set", "--seeds", "--seed", "--out", "--overwrite",
              "--block-size")


class OneLineParser(argparse.ArgumentParser):
    """argparse's own errors (a missing value, a bad number) as one ``error:`` line, exit 2."""

    def error(self, message):
        print(f"error: {message}", file=sys.stderr)
        sys.exit(2)


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="python -m trafjax.grid", description=__doc__,
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--exp", help="experiment name (see python -m trafjax.train --list) or a "
                                 ".toml path")
    p.add_argument("--grid", dest="axes", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="a grid axis: a config field, env_options.* or env_params.*, and its "
                        "values (TOML; lists in brackets: policy_hidden=[8],[16,16])")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a field for every cell (as in train)")
    p.add_argument("--seeds", type=int, default=None, help="seeds per cell (vmapped)")
    p.add_argument("--seed", type=int, default=None, help="base random seed (default 0)")
    p.add_argument("--out", type=Path, default=None,
                   help="grid folder (default runs/NAME-grid-TIME)")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh in a non-empty --out: removes the grid's files and its "
                        "cells' run files there")
    p.add_argument("--resume", type=Path, default=None, help="finish the grid in this folder")
    p.add_argument("--block-size", type=int, default=None, metavar="K",
                   help="at most K cells per compiled program (default: all that can share one)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: programs in turn in this process; ray: one Ray task per program")
    p.add_argument("--address", default=None,
                   help="with --backend ray: the cluster to join (default: start a local one)")
    p.add_argument("--task-cpus", type=float, default=None, metavar="C",
                   help="with --backend ray: CPUs Ray reserves per task (default 1)")
    p.add_argument("--devices", type=int, default=None, metavar="D",
                   help="with --backend local: split each program's cells x seeds over D XLA "
                        "host devices (as train --devices; default 1)")
    p.add_argument("--compile-cache", default=None, metavar="DIR|off",
                   help="persistent compilation cache folder, or off (default: "
                        f"${compile_cache.ENV_VAR}, else ~/.cache/trafjax/jax); Ray tasks use "
                        "the same choice on their machines")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print grid.csv's rows as JSON")
    return p


def misuse(args) -> str | None:
    """What is wrong with a combination of flags, as one line, or None."""
    if args.resume is not None:
        given = [flag for flag, value in zip(SPEC_FLAGS, (
            args.exp, args.axes, args.overrides, args.seeds is not None, args.seed is not None,
            args.out, args.overwrite, args.block_size is not None), strict=True) if value]
        if given:
            return (f"--resume finishes the grid as it was defined and takes no "
                    f"{', '.join(given)}; start a new grid (--exp ... --out NEW_DIR) to change it")
    elif not args.exp:
        return "give --exp NAME and one or more --grid KEY=V1,V2,... (or --resume DIR)"
    elif not args.axes:
        return "give one or more --grid KEY=V1,V2,... (e.g. --grid lr=1e-4,3e-4)"
    if args.backend != "ray" and (args.address or args.task_cpus is not None):
        return "--address and --task-cpus go with --backend ray"
    if args.backend == "ray" and args.devices is not None:
        return "--devices goes with --backend local"
    for flag, value in (("--seeds", args.seeds), ("--block-size", args.block_size),
                        ("--task-cpus", args.task_cpus), ("--devices", args.devices)):
        if value is not None and not value > 0:
            return f"{flag} {value}: must be > 0"
    if args.seed is not None and not 0 <= args.seed < runner.SEED_LIMIT:
        return f"--seed {args.seed}: must be an integer in [0, {runner.SEED_LIMIT - 1}]"
    if args.backend == "ray" and not grid_ray.available():
        return grid_ray.MISSING
    return None


def plan(args) -> tuple[Spec, list, Path]:
    """(the grid's spec, its cells, built, and its folder); every check, nothing written."""
    if args.resume is not None:
        spec = read_spec(args.resume)
        return spec, cells_of(spec), args.resume
    overrides = list(args.overrides)
    if args.seeds is not None:
        overrides.append(f"seeds={args.seeds}")
    base = experiments.load(args.exp, overrides)
    parsed = parse_axes(args.axes, args.overrides, base.algorithm)
    spec = Spec(base.to_json(), tuple(axis for axis, _ in parsed), args.seed or 0,
                args.block_size)
    out = args.out or Path("runs") / f"{base.name}-grid-{time.strftime('%Y%m%d-%H%M%S')}"
    cells = cells_of(spec, [values for _, values in parsed])
    check_grid_folder(out, base.name, args.overwrite)
    return spec, cells, out


def check_grid_folder(out: Path, name: str, overwrite: bool) -> None:
    """Refuse (``GridError``) a new grid where it would mix with or destroy what is there: a
    file in the way, or a non-empty folder unless ``overwrite``."""
    existing = next((p for p in (out, *out.parents) if p.exists()), None)
    if existing is not None and not existing.is_dir():
        raise GridError(f"{existing} is a file, not a folder; choose another --out")
    if overwrite or not out.is_dir() or not any(out.iterdir()):
        return
    try:
        held = read_spec(out).experiment.get("name")
    except GridError:
        held = None
    if held == name:
        raise GridError(f"{out} already holds a grid of {name}; finish it with --resume {out}, "
                        "or start it afresh with --overwrite")
    raise GridError(f"{out} is not empty; choose another --out, or give --overwrite to remove "
                    "a grid's own files there and start afresh")


def start_grid(out: Path, spec: Spec, cells: list, overwrite: bool) -> None:
    """With ``overwrite``, remove the grid files and the run files of this grid's cells and of
    the grid that was there; then write grid.json."""
    if overwrite and out.is_dir():
        names = {c.name for c in cells}
        with contextlib.suppress(GridError):  # a damaged grid.json: this grid's cells only
            names |= {name for name, _, _ in points(read_spec(out))}
        for name in GRID_FILES:
            (out / name).unlink(missing_ok=True)
        for name in (n for n in names if (out / n).is_dir()):
            clear_run_files(out / name)
            if not any((out / name).iterdir()):
                (out / name).rmdir()
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "grid.json", json.dumps(spec.to_json(), indent=2))


def announce(spec: Spec, cells: list, all_blocks: list, todo: list) -> None:
    sizes = ", ".join(str(len(b)) for b in all_blocks)
    left = sum(map(len, todo))
    print(f"grid {spec.experiment['name']}: {len(cells)} cells x {spec.experiment['seeds']} "
          f"seeds in {len(all_blocks)} compiled program(s) (cells per program: {sizes}); "
          f"{len(cells) - left} cells done, {left} to train", file=sys.stderr)


def grid_bar(cells: list, todo: list, out: Path, name: str, progress: bool):
    """One progress bar over the whole grid, in env steps per seed summed over cells."""
    total = block_steps(cells)[0]
    left = sum(t - d for t, d in (block_steps(b, out) for b in todo))
    return tqdm(total=total, initial=total - left, unit="step", unit_scale=True,
                disable=not progress, desc=f"grid {name}")


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as stop:  # --help (0), or OneLineParser.error's line (2)
        return int(stop.code or 0)
    problem = misuse(args)
    if problem is not None:
        return error(problem, 2)
    replicas.set_host_devices(args.devices or 1)  # before the first JAX operation
    quiet_libraries()
    compile_cache.enable(args.compile_cache)
    try:
        spec, cells, out = plan(args)
        all_blocks = blocks(programs(cells), spec.block_size)
    except (ValueError, TypeError) as err:  # GridError, ExperimentError, ValidationError
        return error(err, 2)
    if args.resume is None:
        start_grid(out, spec, cells, args.overwrite)
    todo = pending(all_blocks, out)
    announce(spec, cells, all_blocks, todo)
    t0 = time.perf_counter()
    try:
        run_backend(args, spec, cells, todo, out)
    except KeyboardInterrupt as err:  # guards.Interrupted, or Ctrl-C elsewhere
        reason = str(err).split(";")[0] or "interrupted"  # "interrupted at iteration 5"
        print(f"{reason}; finish the grid with: python -m trafjax.grid --resume {out}",
              file=sys.stderr)
        return 128 + getattr(err, "signum", signal.SIGINT)
    except (RunFolderError, CheckpointError, GridError) as err:
        return error(err, 2)
    except OSError as err:
        return error(err, 1)
    text, table = write_report(out, spec, cells, all_blocks, time.perf_counter() - t0)
    print(json.dumps(table) if args.json else text)
    return 0


def run_backend(args, spec: Spec, cells: list, todo: list, out: Path) -> None:
    """Train the unfinished blocks ``todo`` on the chosen backend, under one progress bar."""
    with grid_bar(cells, todo, out, spec.experiment["name"], not args.no_progress) as bar:
        if args.backend == "ray":
            run_ray(todo, out, spec, bar, address=args.address, task_cpus=args.task_cpus or 1.0,
                    cache=args.compile_cache)
        else:
            with stop_requests(out) as request:
                run_local(todo, out, request, bar)


if __name__ == "__main__":
    sys.exit(main())
