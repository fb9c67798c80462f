"""Table 3.1's human rows of the merge and bottleneck benchmarks, beside the thesis's.

    python benchmarks/flow_table.py [--envs merge0-v0,bottleneck0-v0,...] [--seeds 4] [--json]

For each env: ``--seeds`` episodes (vmapped, one compiled program) with every AV driving as a
human (``controller="human"``, Flow's baselines have no AVs) and, for comparison, with the AVs
under control holding a zero action. Columns: the env's own return (the training reward summed
over the episode), and the metric Flow's baseline scripts print, which is what Table 3.1's human
column holds: the mean speed of all vehicles over the episode (m/s) for the merge, the outflow
over the last 500 s (veh/h) for the bottleneck. Means and standard deviations over the seeds.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from trafjax.envs import make

THESIS_HUMAN = {"merge0-v0": 7.39, "merge1-v0": 7.39, "merge2-v0": 7.39,
                "bottleneck0-v0": 1023.0, "bottleneck1-v0": 1135.0, "bottleneck2-v0": 1889.0}
"""Table 3.1's human column (merge: mean speed m/s; bottleneck: outflow veh/h)."""
LAST_S = 500.0  # s: Flow's bottleneck baseline reports the outflow over the last 500 s


def episodes(env, params, seeds: int):
    """(returns (seeds,), mean speed (seeds,) m/s, outflow over the last 500 s (seeds,) veh/h)
    of ``seeds`` zero-action episodes."""
    action = jnp.zeros(env.action_space(params).shape)
    window = int(round(LAST_S / (params.sim.dt * env.sub_steps)))

    def one(key):
        k_reset, k_run = jax.random.split(key)
        _, state = env.reset(k_reset, params)

        def body(s, k):
            _, s, r, _, _, info = env.step(k, s, action, params)
            return s, (r, info["mean_speed"], info["exits"])

        _, (r, v, exits) = jax.lax.scan(body, state, jax.random.split(k_run, env.horizon))
        span = min(window, env.horizon) * params.sim.dt * env.sub_steps
        return jnp.sum(r), jnp.mean(v), jnp.sum(exits[-window:]) * 3600.0 / span

    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    return jax.jit(jax.vmap(one))(keys)


def row(name: str, seeds: int, controllers=("human", "policy")) -> dict:
    out = {"env": name, "seeds": seeds, "thesis_human": THESIS_HUMAN.get(name)}
    t0 = time.perf_counter()
    for controller in controllers:
        env, params = make(name, controller=controller)
        ret, speed, outflow = (np.asarray(x) for x in episodes(env, params, seeds))
        metric = speed if name.startswith("merge") else outflow
        out[controller] = {"return": [float(ret.mean()), float(ret.std())],
                           "metric": [float(metric.mean()), float(metric.std())],
                           "mean_speed": float(speed.mean()), "outflow_last_500s":
                           float(outflow.mean())}
    out["wall_s"] = time.perf_counter() - t0
    human = out["human"]["metric"][0]
    if out["thesis_human"]:
        out["human_vs_thesis"] = human / out["thesis_human"] - 1.0
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default="merge0-v0,bottleneck0-v0,bottleneck1-v0,bottleneck2-v0")
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--controllers", default="human,policy",
                   help="human (the baseline) and/or policy (AVs at zero action)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if not args.json:
        print(f"{'env':16} {'human metric':>16} {'thesis':>8} {'diff':>7} {'human return':>16} "
              f"{'zero-action AVs: metric / return':>34}")
    for name in args.envs.split(","):
        r = row(name, args.seeds, tuple(args.controllers.split(",")))
        if args.json:
            print(json.dumps(r), flush=True)
            continue
        h = r["human"]
        z = r.get("policy", {"metric": [float("nan")], "return": [float("nan")]})
        print(f"{name:16} {h['metric'][0]:9.2f} +-{h['metric'][1]:5.2f} "
              f"{r['thesis_human'] or float('nan'):8.2f} {r.get('human_vs_thesis', 0):+7.1%} "
              f"{h['return'][0]:9.1f} +-{h['return'][1]:5.1f} "
              f"{z['metric'][0]:16.2f} / {z['return'][0]:9.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
