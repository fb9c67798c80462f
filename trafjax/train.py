"""Train a named experiment: ``python -m trafjax.train --exp ppo_ring``.

    python -m trafjax.train --exp NAME [--seeds N] [--set key=value ...] [--out DIR]
    python -m trafjax.train --resume DIR

Writes a run folder: ``config.json``, ``metrics.csv`` (one row per iteration and seed),
``checkpoints/`` (orbax, every few chunks and at the end), ``learning_curve.png`` and, for
traffic envs, ``timespace.png`` of the trained policy. ``--resume DIR`` continues an interrupted
run from its last checkpoint and ends exactly where the uninterrupted run would.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from trafjax import experiments, runner


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m trafjax.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--exp", help="experiment name (experiments/NAME.toml) or a .toml path")
    p.add_argument("--seeds", type=int, default=None, help="number of seeds (vmapped)")
    p.add_argument("--seed", type=int, default=0, help="base random seed")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, seeds, env_options.* or env_params.*")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/NAME-TIME)")
    p.add_argument("--resume", type=Path, default=None, help="continue the run in this folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the final summary as JSON")
    p.add_argument("--list", action="store_true", help="list the experiments and exit")
    return p


def plot_results(run, states, out: Path) -> None:
    """Learning curve, and a time-space diagram of seed 0's policy on traffic envs."""
    runner.learning_curve(out, out / "learning_curve.png")
    if hasattr(run.env, "scenario") and hasattr(run.env, "horizon"):
        from trafjax.evaluate import policy_timespace

        policy_timespace(run.env, run.env_params, runner.final_policy(run, states),
                         out / "timespace.png", title=f"{run.experiment.name}, seed 0")


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list:
        print("\n".join(experiments.available()))
        return 0
    try:
        if args.resume is not None:
            run = runner.load_run(args.resume)
            exp, out, seed = run.experiment, args.resume, run.seed
        elif args.exp:
            overrides = list(args.overrides)
            if args.seeds is not None:
                overrides.append(f"seeds={args.seeds}")
            exp = experiments.load(args.exp, overrides)
            out = args.out or Path("runs") / f"{exp.name}-{time.strftime('%Y%m%d-%H%M%S')}"
            seed = args.seed
        else:
            parser.error("give --exp NAME (see --list) or --resume DIR")
    except (experiments.ExperimentError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        run, states = runner.train(exp, out, seed, resume=args.resume is not None,
                                   progress=not args.no_progress)
    except FileExistsError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    plot_results(run, states, out)
    result = {"run_dir": str(out), **runner.summary(out)}
    (out / "summary.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result) if args.json else
          f"done: {result['env_steps']:.3g} env steps in {result['wall_s']:.0f} s; final mean "
          f"return per seed {[round(r, 1) for r in result['final_mean_return']]}; run folder {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
