"""Throughput of a DAgger iteration (learner rollout + expert labels + aggregation + updates).

    python benchmarks/imitation_throughput.py [--json] [--experiments dagger_i24,dagger_bottleneck]
        [--seeds 1,3] [--set key=value ...]

For each experiment (at its shipped config, with ``--set`` overrides) and each number of vmapped
seeds it times the runner's exact chunk function (one iteration, vmapped over ``SYNC_AXIS``, the
state donated) twice, reporting compile time apart, and the same with ``updates_per_iter=1``
(rollout and labels alone), so the updates' share is their difference. Env steps are the
iteration's learner steps (the bottleneck's warm-up of each episode runs too but is not
counted). With ``--json`` it prints one JSON object per row.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax

from trafjax import experiments, runner


def time_iteration(run: runner.Run) -> dict:
    """Compile and run one iteration of every seed twice: -> compile time, run time, env
    steps/s of the second call."""
    trainer = run.trainer
    chunk = runner.make_chunk(trainer, 1, run.num_seeds, max_devices=1)
    states = run.init_states()
    jax.block_until_ready(states)
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        states, metrics = chunk(states)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t0)
    steps = run.num_seeds * trainer.steps_per_iteration
    return {"env_steps": steps, "compile_s": times[0] - times[1], "iteration_s": times[1],
            "env_steps_per_s": steps / times[1]}


def measure(name: str, seeds: int, overrides: list[str]) -> list[dict]:
    rows = []
    for part, extra in (("iteration", []), ("rollout+labels", ["updates_per_iter=1"])):
        exp = experiments.load(name, overrides + extra)
        run = runner.build(dataclasses.replace(exp, seeds=seeds))
        rows.append({"experiment": name, "env": exp.env, "seeds": seeds, "part": part,
                     "updates_per_iter": exp.config.updates_per_iter, **time_iteration(run)})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--experiments", default="dagger_i24,dagger_bottleneck")
    p.add_argument("--seeds", default="1,3")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    print(f"{'experiment':18} {'seeds':>5} {'part':15} {'compile s':>9} {'iter s':>8} "
          f"{'env steps/s':>12}")
    for name in args.experiments.split(","):
        for seeds in map(int, args.seeds.split(",")):
            for row in measure(name, seeds, args.overrides):
                if args.json:
                    print(json.dumps(row))
                else:
                    print(f"{row['experiment']:18} {seeds:5d} {row['part']:15} "
                          f"{row['compile_s']:9.1f} {row['iteration_s']:8.2f} "
                          f"{row['env_steps_per_s']:12.4g}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
