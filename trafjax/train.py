"""Train a named experiment: ``python -m trafjax.train --exp ppo_ring``.

    python -m trafjax.train --exp NAME [--seeds N] [--seed S] [--set key=value ...] [--out DIR]
                            [--overwrite] [--devices D]
    python -m trafjax.train --resume DIR [--fallback] [--devices D]

Writes a run folder: ``config.json``, ``metrics.csv`` (one row per iteration and seed),
``checkpoints/`` (orbax, every few chunks and at the end), ``learning_curve.png`` and, for
traffic envs, ``timespace.png`` of the trained policy. ``--resume DIR`` continues an interrupted
run from its last checkpoint, as it was configured, and ends exactly where the uninterrupted run
would; ``--fallback`` resumes from the newest intact checkpoint when the last one is damaged.
``--devices D`` splits the vmapped seeds over D XLA host devices (over the largest divisor of
the seeds that is at most D; e.g. ``--seeds 3 --devices 3`` on 2 cores trains the hierarchy about
1.5x as fast): a run is reproducible for a given D, and a resume is bit-identical with the same D.

A folder that is not empty is never written into unless ``--overwrite`` (which removes only a
run's own files). Ctrl-C or SIGTERM stops at the next chunk boundary with a checkpoint (exit
status 130 / 143). Exit status 2: a user error (one line, nothing written); 1: training diverged
(a non-finite metric or parameter).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import time
from pathlib import Path

from trafjax import compile_cache, experiments, replicas, runfolder, runner
from trafjax.checkpoint import CheckpointError
from trafjax.envs.traffic import HasScenario, fixed_horizon
from trafjax.fileio import atomic_path, write_text_atomic
from trafjax.guards import NonFiniteError
from trafjax.runfolder import LEARNING_CURVE, TIMESPACE, RunFolderError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m trafjax.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--exp", help="experiment name (see --list) or a .toml path")
    p.add_argument("--seeds", type=int, default=None, help="number of seeds (vmapped)")
    p.add_argument("--seed", type=int, default=None,
                   help="base random seed, 0 <= S < 2**31 (default 0)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, seeds, env (another variant of the benchmark), "
                   "env_options.* or env_params.*")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/NAME-TIME)")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh in a non-empty --out: removes the run files there "
                        "(config.json, metrics.csv, summary.json, checkpoints/, figures)")
    p.add_argument("--resume", type=Path, default=None, help="continue the run in this folder")
    p.add_argument("--fallback", action="store_true",
                   help="with --resume: restore the newest intact checkpoint if the last one "
                        "is damaged")
    p.add_argument("--devices", type=int, default=1, metavar="D",
                   help="split the seeds over D XLA host devices (default 1: all vmapped on "
                        "one); over fewer when D does not divide the number of seeds")
    p.add_argument("--compile-cache", default=None, metavar="DIR|off",
                   help="persistent compilation cache folder, or off (default: "
                        f"${compile_cache.ENV_VAR}, else ~/.cache/trafjax/jax)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the final summary as JSON")
    p.add_argument("--list", action="store_true", help="list the experiments and exit")
    return p


def quiet_libraries() -> None:
    """Keep absl's and orbax's log lines off the terminal: their errors reach the user as the
    one-line messages of the exceptions the runner raises."""
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.FATAL)
    for name in ("absl", "orbax", "orbax.checkpoint"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


def misuse(args) -> str | None:
    """What is wrong with a combination of flags, as one line, or None."""
    if args.resume is not None:
        given = [flag for flag, value in (
            ("--exp", args.exp), ("--set", args.overrides), ("--seeds", args.seeds is not None),
            ("--seed", args.seed is not None), ("--out", args.out),
            ("--overwrite", args.overwrite)) if value]
        if given:
            return (f"--resume continues the run as it was configured and takes no "
                    f"{', '.join(given)}; start a new run (--exp ... --out NEW_DIR) to change it")
    elif args.fallback:
        return "--fallback goes with --resume DIR"
    if args.seed is not None and not 0 <= args.seed < runner.SEED_LIMIT:
        return f"--seed {args.seed}: must be an integer in [0, {runner.SEED_LIMIT - 1}]"
    if not args.devices > 0:
        return f"--devices {args.devices}: must be > 0"
    return None


def prepare(args) -> tuple[runner.Run, Path]:
    """The built run (every config and env check) and its folder; nothing is written."""
    if args.resume is not None:
        return runner.load_run(args.resume), args.resume
    overrides = list(args.overrides)
    if args.seeds is not None:
        overrides.append(f"seeds={args.seeds}")
    exp = experiments.load(args.exp, overrides)
    out = args.out or Path("runs") / f"{exp.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    return runner.build(exp, 0 if args.seed is None else args.seed), out


def plot_results(run, states, out: Path) -> None:
    """Learning curve, and a time-space diagram of seed 0's policy on traffic envs (each
    written atomically)."""
    runfolder.learning_curve(out, out / LEARNING_CURVE)
    if isinstance(run.env, HasScenario) and fixed_horizon(run.env) is not None:
        from trafjax.evaluate import policy_timespace

        with atomic_path(out / TIMESPACE) as tmp:
            policy_timespace(run.env, run.env_params, runner.final_policy(run, states), tmp,
                             title=f"{run.experiment.name}, seed 0")


def error(message, status: int) -> int:
    print(f"error: {message}", file=sys.stderr)
    return status


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list:
        print("\n".join(experiments.available()))
        return 0
    if args.resume is None and not args.exp:
        parser.error("give --exp NAME (see --list) or --resume DIR")
    problem = misuse(args)
    if problem is not None:
        return error(problem, 2)
    replicas.set_host_devices(args.devices)  # before the first JAX operation
    quiet_libraries()
    compile_cache.enable(args.compile_cache)
    try:
        return train_cli(args)
    except KeyboardInterrupt as err:  # guards.Interrupted, or a Ctrl-C outside training
        print(str(err) or "interrupted", file=sys.stderr)
        return 128 + getattr(err, "signum", signal.SIGINT)


def train_cli(args) -> int:
    """Build, train, plot, summarise (the flags are checked); -> the exit status."""
    try:
        run, out = prepare(args)
    except (ValueError, TypeError) as err:  # ValidationError, ExperimentError, RunFolderError
        return error(err, 2)
    try:
        run, states = runner.train(run, out, resume=args.resume is not None,
                                   overwrite=args.overwrite, fallback=args.fallback,
                                   progress=not args.no_progress)
    except (RunFolderError, CheckpointError) as err:
        return error(err, 2)
    except (NonFiniteError, OSError) as err:
        return error(err, 1)
    plot_results(run, states, out)
    result = {"run_dir": str(out), **runfolder.summary(out)}
    write_text_atomic(out / "summary.json", json.dumps(result, indent=2))
    print(json.dumps(result) if args.json else
          f"done: {result['env_steps']:.3g} env steps in {result['wall_s']:.0f} s; final mean "
          f"return per seed {[round(r, 1) for r in result['final_mean_return']]}; run folder {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
