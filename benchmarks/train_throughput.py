"""End-to-end training throughput (simulation + learning) of each flat learner on ring-v0.

    python benchmarks/train_throughput.py [--json] [--algorithms ppo,trpo,td3,es,ars]

For each ``<algo>_ring`` experiment at its shipped config it times compiled chunks of
iterations for 1 and for 4 vmapped seeds (the runner's exact chunk function: vmapped over
``SYNC_AXIS`` with the state donated, on one device), reporting compile time apart. With
``--json`` it prints {"env_steps_per_s": {algo: 1-seed figure}, "rows": [...]}.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax

from trafjax import experiments, runner

ITERATIONS = {"ppo": 4, "trpo": 1, "td3": 2, "es": 1, "ars": 1}  # per timed chunk
OVERRIDES = {"td3": ["random_steps=0"]}  # time TD3's learning phase, not its random warm-up


def time_chunk(run: runner.Run, iterations: int, max_devices: int | None = 1) -> dict:
    """Compile and run the runner's chunk function (``runner.make_chunk``: ``iterations``
    iterations, vmapped over ``SYNC_AXIS``, split over at most ``max_devices`` host devices,
    state donated) twice: -> compile time, run time and env steps of one chunk."""
    trainer = run.trainer
    chunk = runner.make_chunk(trainer, iterations, run.num_seeds, max_devices)
    states = run.init_states()
    t0 = time.perf_counter()
    states, m = chunk(states)
    jax.block_until_ready(m)
    t1 = time.perf_counter()
    states, m = chunk(states)
    jax.block_until_ready(m)
    t2 = time.perf_counter()
    steps = run.num_seeds * iterations * trainer.steps_per_iteration
    return {"env_steps": steps, "compile_s": (t1 - t0) - (t2 - t1), "run_s": t2 - t1,
            "env_steps_per_s": steps / (t2 - t1)}


def measure(algorithm: str, seeds: int) -> dict:
    exp = experiments.load(f"{algorithm}_ring", OVERRIDES.get(algorithm, []))
    run = runner.build(dataclasses.replace(exp, seeds=seeds))
    k = ITERATIONS[algorithm]
    return {"algorithm": algorithm, "seeds": seeds, "iterations": k, **time_chunk(run, k)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algorithms", default="ppo,trpo,td3,es,ars")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    rows = []
    for algo in args.algorithms.split(","):
        one, four = measure(algo, 1), measure(algo, 4)
        four["cost_vs_one_seed"] = four["run_s"] / one["run_s"]
        rows += [one, four]
    result = {"env_steps_per_s": {r["algorithm"]: r["env_steps_per_s"]
                                  for r in rows if r["seeds"] == 1},
              "rows": rows, "device": str(jax.devices()[0])}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"end-to-end training on ring-v0 ({result['device']})")
    print(f"{'algorithm':<10} {'seeds':>5} {'env steps':>10} {'compile s':>10} {'run s':>8} "
          f"{'env steps/s':>12} {'x one seed':>10}")
    for r in rows:
        ratio = f"{r['cost_vs_one_seed']:.2f}" if "cost_vs_one_seed" in r else ""
        print(f"{r['algorithm']:<10} {r['seeds']:>5} {r['env_steps']:>10} {r['compile_s']:>10.1f}"
              f" {r['run_s']:>8.2f} {r['env_steps_per_s']:>12.3e} {ratio:>10}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
