"""Compile time of the training programs with a cold and a warm persistent compilation cache.

    python benchmarks/compile_cache.py [--exps ppo_ring,cher_ring] [--json]

For each experiment, two fresh processes share one empty cache folder (``TRAFJAX_COMPILE_CACHE``):
the first compiles (cold), the second finds the programs on disk (warm). Each process times what
``python -m trafjax.train`` compiles before its first chunk runs: the seeds' initial states, one
chunk of iterations (the runner's program) and the periodic evaluation, each with
``jit(...).lower(...).compile()``. One seed, the experiment's own config.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

PROBE = r"""
import json, sys, time
t0 = time.perf_counter()
import jax
from trafjax import compile_cache, experiments, runner
from trafjax.envs.base import SYNC_AXIS
compile_cache.enable()
run = runner.build(experiments.load(sys.argv[1], ["seeds=1"]))
trainer = run.trainer
keys = jax.random.split(jax.random.PRNGKey(0), 1)
t1 = time.perf_counter()
init = jax.jit(jax.vmap(trainer.init, in_axes=(0, None)))
states = init(keys, trainer.default_hparams)
t2 = time.perf_counter()
length = runner.chunk_length(trainer.num_iterations)
chunk = jax.jit(jax.vmap(lambda s: trainer.run(s, length), axis_name=SYNC_AXIS))
chunk.lower(states).compile()
t3 = time.perf_counter()
evaluate = runner.make_evaluator(run)
if evaluate is not None:
    evaluate.lower(states, jax.random.PRNGKey(1)).compile()
t4 = time.perf_counter()
print(json.dumps({"import_build_s": t1 - t0, "init_s": t2 - t1, "chunk_s": t3 - t2,
                  "evaluate_s": t4 - t3, "total_compile_s": t4 - t1}))
"""


def probe(exp: str, cache: str) -> dict:
    env = {**os.environ, "TRAFJAX_COMPILE_CACHE": cache}
    out = subprocess.run([sys.executable, "-c", PROBE, exp], env=env, capture_output=True,
                         text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--exps", default="ppo_ring,cher_ring")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    rows = []
    for exp in args.exps.split(","):
        with tempfile.TemporaryDirectory() as cache:
            for phase in ("cold", "warm"):
                rows.append({"experiment": exp, "cache": phase, **probe(exp, cache)})
    if args.json:
        print(json.dumps({"rows": rows}))
        return
    print("| experiment | cache | init (s) | chunk (s) | evaluation (s) | total compile (s) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['experiment']} | {r['cache']} | {r['init_s']:.2f} | {r['chunk_s']:.2f} | "
              f"{r['evaluate_s']:.2f} | {r['total_compile_s']:.2f} |")


if __name__ == "__main__":
    main()
