"""The optimal-control bound on the I-24 platoons, beside the human baseline and the expert.

    python benchmarks/optimal_bound.py [--drive NAME ...] [--iterations N] [--max-lag M] [--json]

For each shipped drive (or the ``--drive`` ones): the platoon of ``platoon-imitation-v0`` (250
vehicles, Table 6.1 IDM humans, AVs in the env's 10 slots with the expert's bounds -3 / +1.5
m/s^2) without noise, so that every rollout is deterministic; then three rows with Table 6.4's
columns (distance travelled by the AV slots, MPG of the AVs, MPG of all):

- ``human``: every vehicle an IDM human (``trafjax.control.optimal``'s baseline rollout);
- ``expert``: the global-sensing expert (``trafjax.evaluate_ch6``) on the same noiseless drive;
- ``bound``: the AVs' fuel-optimal speed plans (``trafjax.control.optimal.optimise``), with the
  safety headway and the ``--max-lag`` distance constraint, started from the best of the
  smoothed human speeds and the expert's own speeds, and the optimisation's wall time.

Markdown on stdout (``--json``: one JSON object per row instead).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp

from trafjax import compile_cache, data
from trafjax.control import optimal
from trafjax.envs.platoon import PlatoonImitationEnv
from trafjax.evaluate_ch6 import episode_columns, zero_policy
from trafjax.rl.trainer import policy_episode
from trafjax.validation import ValidationError, validate


def problem_of(drive: str) -> optimal.Platoon:
    env = PlatoonImitationEnv(drive=drive, controller="human")
    sim = env.default_params().sim.replace(noise=0.0)
    return optimal.platoon_problem(env.scenario, sim, env.horizon, env.av_slots)


def expert_run(drive: str, problem: optimal.Platoon, config: optimal.BoundConfig):
    """The global-sensing expert on the noiseless drive: Table 6.4's columns, and its AVs'
    speeds at the knot times as a (K + 1, A) plan (the last value held over the padded
    knots)."""
    env = PlatoonImitationEnv(drive=drive, controller="expert")
    params = env.default_params()
    params = params.replace(sim=params.sim.replace(noise=0.0))
    slots = jnp.asarray(env.av_slots)
    policy = zero_policy(env, params)

    def run(key):
        speeds, _ = policy_episode(env, params, policy, key,
                                   lambda s: s.state.traffic.speed[slots])
        return episode_columns(env, params, policy, key), speeds

    cols, speeds = jax.jit(run)(jax.random.PRNGKey(0))
    at_knots = speeds[config.knot_steps - 1::config.knot_steps]
    k = optimal.num_knots(problem, config)
    at_knots = jnp.concatenate([at_knots, jnp.repeat(at_knots[-1:], k, axis=0)])[:k]
    row = {"distance_km": float(cols["av_distance"]) / 1000.0, "mpg_av": float(cols["mpg"][0]),
           "mpg_all": float(cols["mpg"][1]), "collisions": int(cols["collisions"])}
    return row, optimal.initial_plan(problem, at_knots)


def drive_rows(drive: str, config: optimal.BoundConfig, bound: optimal.BoundParams) -> list:
    problem = problem_of(drive)
    expert, expert_plan = expert_run(drive, problem, config)
    start = time.perf_counter()
    result = optimal.optimise(problem, config, bound, starts=(expert_plan,))
    jax.block_until_ready(result.plan)
    wall = time.perf_counter() - start

    def columns(totals):
        return optimal.summary(totals, problem, config, result.baseline)

    human = {"drive": drive, "controller": "human", **columns(result.baseline)}
    best = {"drive": drive, "controller": "bound", **columns(result.optimal),
            "start": result.start.replace("given 0", "expert"),
            "start_mpg_all": columns(result.initial)["mpg_all"],
            "objective_first": float(result.history[0]),
            "objective_last": float(result.history[-1]),
            "iterations": config.iterations, "wall_s": wall}
    return [human, {"drive": drive, "controller": "expert", **expert}, best]


def markdown(rows: list) -> str:
    lines = ["| drive | controller | distance (km) | MPG AVs | MPG all | notes |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        human = next(h for h in rows if h["drive"] == r["drive"] and h["controller"] == "human")
        gain = "" if r is human else f" ({r['mpg_all'] / human['mpg_all'] - 1:+.1%})"
        notes = f"collisions {r['collisions']}"
        if r["controller"] == "bound":
            notes += (f", distance deficit {r['distance_deficit_m']:.0f} m, max lag "
                      f"{r['max_lag_m']:.0f} m, min AV headway {r['min_av_headway_s']:.2f} s, "
                      f"start: {r['start']} ({r['start_mpg_all']:.2f} mpg), "
                      f"{r['iterations']} steps in {r['wall_s']:.0f} s")
        lines.append(f"| {r['drive']} | {r['controller']} | {r['distance_km']:.2f} | "
                     f"{r['mpg_av']:.2f} | {r['mpg_all']:.2f}{gain} | {notes} |")
    drives = sorted({r["drive"] for r in rows})
    for controller in ("human", "expert", "bound"):
        mine = [r for r in rows if r["controller"] == controller]
        mean = {k: sum(r[k] for r in mine) / len(mine)
                for k in ("distance_km", "mpg_av", "mpg_all")}
        lines.append(f"| **average ({len(drives)} drives)** | {controller} | "
                     f"{mean['distance_km']:.2f} | {mean['mpg_av']:.2f} | {mean['mpg_all']:.2f} "
                     "| |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--drive", nargs="*", default=None, help="shipped drive names (default: all)")
    p.add_argument("--iterations", type=int, default=optimal.BoundConfig.iterations)
    p.add_argument("--max-lag", type=float, default=optimal.BoundParams.max_lag, help="m")
    p.add_argument("--json", action="store_true", help="one JSON object per row")
    args = p.parse_args()
    try:
        config = optimal.BoundConfig(iterations=args.iterations)
        bound = optimal.BoundParams(max_lag=args.max_lag)
        validate(config)
        validate(bound)
        drives = args.drive or data.i24_drives()
        for drive in drives:
            data.i24_drive(drive)
    except (FileNotFoundError, ValidationError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    compile_cache.enable()
    rows = []
    for drive in drives:
        new = drive_rows(drive, config, bound)
        rows.extend(new)
        if args.json:
            for r in new:
                print(json.dumps(r), flush=True)
    if not args.json:
        print(markdown(rows))


if __name__ == "__main__":
    main()
