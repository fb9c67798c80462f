"""Env steps/s of the Flow benchmark envs (issue 15's speed table), batch 1 and 64.

    python benchmarks/flow_env_throughput.py [--envs figureeight0-v0,...] [--batches 1,64]
        [--steps 1500] [--repeats 3] [--devices 1] [--option KEY=VALUE ...]
        [--sumo [--sumo-episodes 1]] [--json]

For each registered env name and batch size it compiles one ``lax.scan`` of ``--steps`` steps of
``AutoReset(Vmap(env, batch))`` with uniformly random actions (what a learner's rollout runs:
env step, action sampling, resets at the horizon), runs it once to compile, then ``--repeats``
times, and reports the best run: env steps/s (batch x steps / s) and vehicle steps/s (times the
env's vehicle slots, occupied or not). Add envs with ``--envs``; rows are printed as a table
or, with ``--json``, one JSON object per row.

``--devices D`` splits each batch into D equal blocks, one per XLA host device (one CPU thread
each; ``trafjax.replicas``), each block an ``AutoReset(Vmap(env, batch / D))`` of its own; a
batch that D does not divide runs on the largest divisor. ``--option KEY=VALUE`` sets a static
option of every env (``make(name, KEY=VALUE)``; e.g. ``noise_generator=box_muller`` on the
figure eights), and the rows record the options.

With ``--sumo`` the same run first times the SUMO networks of the requested envs
(``benchmarks/sumo_flow_nets.py``: the merge and the figure eight in SUMO's own IDM and the Flow
way, the grids with SUMO's Krauss and actuated lights, the bottlenecks in SUMO's IDM + LC2013;
one simulation in one process, vehicle steps there count the vehicles present) and adds to each
of our rows its env steps/s over SUMO's (``x_sumo``) and over the Flow way's (``x_flow-way``) on
the same network. The persistent compilation cache is on (``trafjax.compile_cache``), so a
second run with the same ``--steps`` and batches loads the programs (its ``compile s`` is then
the load time).
"""

from __future__ import annotations

import argparse
import json
import time

import jax

from trafjax import compile_cache, replicas
from trafjax.envs import make
from trafjax.envs.base import AutoReset, Vmap
from trafjax.envs.traffic import HasScenario
from trafjax.experiments import parse_value

DEFAULT_ENVS = ("figureeight0-v0,figureeight1-v0,figureeight2-v0,merge0-v0,merge1-v0,merge2-v0,"
                "grid0-v0,grid1-v0,bottleneck0-v0,bottleneck1-v0,bottleneck2-v0")
SUMO_NETWORK = {"figureeight": "figure_eight", "merge": "merge", "grid0": "grid0", "grid1": "grid1",
                "bottleneck0": "bottleneck0", "bottleneck1": "bottleneck0",
                "bottleneck2": "bottleneck2"}
"""Env name prefix -> its network in ``benchmarks/sumo_flow_nets.py``."""


def sumo_network(name: str) -> str | None:
    """The ``sumo_flow_nets`` network of env ``name`` (e.g. ``merge1-v0`` -> ``merge``)."""
    return next((net for prefix, net in SUMO_NETWORK.items() if name.startswith(prefix)), None)


def sumo_rows(names, episodes: int) -> dict[tuple[str, str], dict]:
    """(network, way) -> the SUMO / Flow-way row of every network that ``names`` run on."""
    import sumo_flow_nets as nets  # the sibling script (benchmarks/ is on the path); libsumo
    networks = dict.fromkeys(n for n in map(sumo_network, names) if n is not None)
    return {(r["network"], r["way"]): r for r in nets.rows(networks, episodes)}


def rollout_fn(env, params, batch: int, steps: int, devices: int = 1):
    """Compiled (key) -> summed reward of ``steps`` random-action steps of ``batch`` envs, split
    into ``replicas.devices_for(batch, devices)`` blocks run side by side on host devices."""
    blocks = replicas.devices_for(batch, devices)
    batched = AutoReset(Vmap(env, batch // blocks))
    space = env.action_space(params)

    def run_block(key):
        k_reset, k_run = jax.random.split(key)
        _, state = batched.reset(k_reset, params)

        def body(carry, k):
            s, total = carry
            k_act, k_step = jax.random.split(k)
            action = jax.vmap(space.sample)(jax.random.split(k_act, batched.num_envs))
            _, s, reward, *_ = batched.step(k_step, s, action, params)
            return (s, total + reward.sum()), None

        (_, total), _ = jax.lax.scan(body, (state, 0.0), jax.random.split(k_run, steps))
        return total

    run = replicas.over_replicas(run_block, blocks, max_devices=blocks)
    return lambda key: run(jax.random.split(key, blocks)).sum()


def measure(name: str, batch: int, steps: int, repeats: int, devices: int = 1,
            options: dict | None = None) -> dict:
    env, params = make(name, **(options or {}))
    run = rollout_fn(env, params, batch, steps, devices)
    t0 = time.perf_counter()
    jax.block_until_ready(run(jax.random.PRNGKey(0)))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(jax.random.PRNGKey(i + 1)))
        best = min(best, time.perf_counter() - t0)
    env_steps = batch * steps
    unwrapped = env.unwrapped  # the grid has no single scenario: its lines x slots
    slots = (unwrapped.scenario.num_slots if isinstance(unwrapped, HasScenario)
             else unwrapped.num_slots)
    return {"env": name, "batch": batch, "steps": steps,
            "devices": replicas.devices_for(batch, devices), "options": options or {},
            "compile_s": compile_s - best, "run_s": best, "env_steps_per_s": env_steps / best,
            "vehicle_steps_per_s": env_steps * slots / best, "device": jax.devices()[0].platform}


def _with_ratios(row: dict, sumo: dict) -> dict:
    """``row`` with ``x_<way>``: its env steps/s over each SUMO way's on the same network."""
    net = sumo_network(row["env"])
    return {**row, **{f"x_{way}": row["env_steps_per_s"] / r["env_steps_per_s"]
                      for (n, way), r in sumo.items() if n == net}}


def _print(row: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(row), flush=True)
        return
    name = row.get("env") or f"{row['network']} ({row['way']})"
    batch = row.get("batch", 1)
    ratios = " ".join(f"{row[k]:8.1f}x" if k in row else " " * 9
                      for k in ("x_sumo", "x_flow-way"))
    print(f"{name:26} {batch:5d} {row.get('devices', 1):7d} {row.get('compile_s', 0.0):9.1f} "
          f"{row['run_s']:7.3f} "
          f"{row['env_steps_per_s']:12.4g} {row['vehicle_steps_per_s']:12.4g} {ratios}",
          flush=True)


def _option(text: str) -> tuple[str, object]:
    """``"KEY=VALUE"`` -> (KEY, VALUE parsed as TOML, a bare word as a string)."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise SystemExit(f"--option {text!r}: use KEY=VALUE")
    return key, parse_value(key, value, None)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default=DEFAULT_ENVS, help="comma-separated registered env names")
    p.add_argument("--batches", default="1,64")
    p.add_argument("--steps", type=int, default=1500, help="steps per env per timed run")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--sumo", action="store_true",
                   help="time the same networks in SUMO first and print the ratios")
    p.add_argument("--sumo-episodes", type=int, default=1)
    p.add_argument("--devices", type=int, default=1,
                   help="XLA host devices to split each batch over (one CPU thread each)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a static option of every env (repeatable), e.g. "
                        "noise_generator=box_muller")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    options = dict(_option(text) for text in args.option)
    replicas.set_host_devices(args.devices)
    compile_cache.enable()
    names = args.envs.split(",")
    sumo = sumo_rows(names, args.sumo_episodes) if args.sumo else {}
    if not args.json:
        print(f"{'env':26} {'batch':>5} {'devices':>7} {'compile s':>9} {'run s':>7} "
              f"{'env steps/s':>12} {'veh steps/s':>12} {'x sumo':>9} {'x flow':>9}")
    for row in sumo.values():
        _print(row, args.json)
    for name in names:
        for batch in map(int, args.batches.split(",")):
            row = measure(name, batch, args.steps, args.repeats, args.devices, options)
            _print(_with_ratios(row, sumo), args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
