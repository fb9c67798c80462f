"""Training throughput of the hierarchy on the traffic tasks, and where its time goes.

    python benchmarks/hrl_throughput.py [--json] [--tasks ring,highway] [--seeds 1,3]
    python benchmarks/hrl_throughput.py --tasks antgather,antmaze,antfourrooms --methods cher
    python benchmarks/hrl_throughput.py --tasks ring --methods cher --matmul float32,bfloat16
    python benchmarks/hrl_throughput.py --tasks ring --methods cher --seeds 1,3 --devices 1,3

A task is the suffix of the shipped experiments ``<variant>_<task>`` (ring, highway, antgather,
antmaze, antfourrooms); the flat baseline is ``td3_<task>_hrl`` or ``td3_<task>``.

Times compiled chunks of the runner's exact chunk function (vmapped over ``SYNC_AXIS``, state
donated) at the thesis's schedule and network sizes ((256, 256) at both levels; worker critic
every step, actor every 2; manager critic every 10, actor every 20), in the learning phase
(``random_steps = 0``), compile time reported apart. Rows, per task:

- ``collect only``: the same loop with learning never starting (``random_steps`` beyond the
  chunk): env steps, both policies' forward passes and the buffer writes;
- ``hrl``, ``cher``, ``hiro``, ``hac``: all updates included; minus ``collect only`` this is
  the cost of the updates, and ``cher`` minus ``hrl`` the cost of CHER's cooperative term;
- ``td3 (flat)``: flat TD3 on the same env, one (256, 256) update per step, for reference.

``--matmul`` times each row with float32 matmuls and / or bfloat16 matmul inputs with float32
accumulation (the config field ``matmul``), side by side in the same run. ``--devices`` times
each row with its seeds vmapped on one XLA host device and / or split over up to that many
(``trafjax.replicas``, ``python -m trafjax.train --devices``); the process gets the largest
count asked for, so the rows run side by side in one process.

Goals on 2 CPU cores: at least 1000 env steps/s for one CHER seed on ring-hrl-v0, and 1.5x one
seed's rate for three vmapped seeds (issue 10; 543 and 642 env steps/s before).
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import jax
from train_throughput import time_chunk

from trafjax import experiments, replicas, runner

ITERATIONS = 2  # of 1000 steps per timed chunk


def measure(task: str, label: str, seeds: int, matmul: str, devices: int) -> dict:
    if label == "td3 (flat)":
        flat = f"td3_{task}_hrl" if f"td3_{task}_hrl" in experiments.available() else f"td3_{task}"
        exp = experiments.load(flat, ["random_steps=0", f"matmul={matmul}"])
    else:
        variant = "hrl" if label == "collect only" else label
        random_steps = 10**9 if label == "collect only" else 0
        exp = experiments.load(f"{variant}_{task}",
                               [f"random_steps={random_steps}", f"matmul={matmul}"])
    run = runner.build(dataclasses.replace(exp, seeds=seeds))
    return {"task": task, "method": label, "seeds": seeds, "matmul": matmul,
            "devices": replicas.devices_for(seeds, devices), **time_chunk(run, ITERATIONS, devices)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="ring,highway")
    p.add_argument("--methods", default="collect only,hrl,cher,hiro,hac,td3 (flat)")
    p.add_argument("--seeds", default="1,3", help="comma-separated numbers of vmapped seeds")
    p.add_argument("--matmul", default="float32,bfloat16",
                   help="comma-separated matmul precisions (the config field matmul)")
    p.add_argument("--devices", default="1",
                   help="comma-separated most host devices the seeds are split over")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    device_counts = [int(d) for d in args.devices.split(",")]
    replicas.set_host_devices(max(device_counts))  # before the first JAX operation
    rows = [measure(task, method, int(seeds), matmul, devices) for task in args.tasks.split(",")
            for seeds in args.seeds.split(",") for method in args.methods.split(",")
            for matmul in args.matmul.split(",") for devices in device_counts
            if devices == 1 or replicas.devices_for(int(seeds), devices) > 1]
    result = {"rows": rows, "device": str(jax.devices()[0])}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"hierarchy training throughput ({result['device']}, {ITERATIONS} x 1000 steps timed)")
    print(f"{'task':<8} {'method':<13} {'matmul':<9} {'seeds':>5} {'devices':>7} {'compile s':>10} "
          f"{'run s':>8} {'env steps/s':>12} {'ms / step':>10}")
    for r in rows:
        print(f"{r['task']:<8} {r['method']:<13} {r['matmul']:<9} {r['seeds']:>5} "
              f"{r['devices']:>7} "
              f"{r['compile_s']:>10.1f} "
              f"{r['run_s']:>8.2f} {r['env_steps_per_s']:>12.1f} "
              f"{1e3 / r['env_steps_per_s']:>10.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
