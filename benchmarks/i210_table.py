"""Thesis Ch. 5 (Fig. 5.4-5.5) on i210-imitation-v0: human baseline, expert and imitated policies.

    python benchmarks/i210_table.py [--run runs/dagger_i210 ...] [--pairs 2100:5,2300:7]
                                    [--seeds 1] [--penetration 0.05] [--small] [--json FILE]
                                    [--figures DIR] [--human-a A] [--lc-threshold X]

For each controller (``human``: every AV drives as a human; ``expert``: FollowerStopper with gap
recovery and the downstream U; each ``--run`` folder: every training seed's policy) and each
boundary-condition pair (inflow veh/h/lane : downstream speed m/s), ``--seeds`` episodes of the
env (warm-up with every AV a human, then the control horizon): MPG of all vehicles (RAV4 v2),
mean |acceleration| of all vehicles (m/s^2) and the throughput at ``count_at`` (veh/h/lane), with
the thesis's Fig. 5.4 averages beside (29.6 / 34.5 / 34.4 mpg; 0.604 / 0.242 / 0.240 m/s^2;
throughput about -2%). The env is a run's own (its road and options) or, without ``--run``, the
default one (``--small``: a 2-lane 600 m road, for trying the script). ``--penetration`` sets the
AV share of the inflow (Fig. 5.5) without recompiling. ``--figures DIR``: per-lane time-space
diagrams (Fig. 5.1 / 5.3) of one episode of each controller at the first pair, the AVs in black.
``--human-a`` (the humans' IDM maximum acceleration, m/s^2) and ``--lc-threshold`` (MOBIL's
acceleration threshold, m/s^2: lower means more frequent lane changes) vary the human drivers
for the lower half of Fig. 5.5.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from trafjax import compile_cache
from trafjax.envs.i210 import I210ImitationEnv
from trafjax.rl.trainer import policy_episode
from trafjax.sim import plot
from trafjax.sim.state import AV
from trafjax.sim.step import Frame

THESIS = {"human": (29.6, 0.604), "expert": (34.5, 0.242), "imitated": (34.4, 0.240)}
SMALL = {"num_lanes": 2, "length": 600.0, "slow_length": 100.0, "num_slots": 120, "max_av": 8,
         "av_fraction": 0.1, "warmup_steps": 750, "horizon": 750, "count_at": 400.0}


def record(step):
    """Per step: miles and gallons of all vehicles, crossings, sum |accel| and vehicle count."""
    i = step.info
    return i["miles"][1], i["gallons"][1], i["crossings"][0], i["abs_accel"], i["vehicles"]


def episode(env, params, policy, key) -> dict:
    (miles, gallons, crossed, abs_accel, vehicles), final = policy_episode(
        env, params, policy, key, record)
    return {"mpg": jnp.sum(miles) / jnp.maximum(jnp.sum(gallons), 1e-12),
            "crossings": jnp.sum(crossed), "abs_accel": jnp.sum(abs_accel)
            / jnp.maximum(jnp.sum(vehicles), 1), "collisions": final.traffic.num_collisions}


def at_pair(params, inflow, downstream, penetration):
    road = params.sim.road.replace(inflow_av_fraction=penetration)
    return params.replace(inflow_min=inflow, inflow_max=inflow, downstream_min=downstream,
                          downstream_max=downstream, sim=params.sim.replace(road=road))


def with_drivers(params, human_a: float | None, lc_threshold: float | None):
    """``params`` with the humans' IDM ``a`` and MOBIL threshold replaced where given."""
    sim = params.sim
    if human_a is not None:
        sim = sim.replace(human=sim.human.replace(a=human_a))
    if lc_threshold is not None:
        sim = sim.replace(lane_change=sim.lane_change.replace(threshold=lc_threshold))
    return params.replace(sim=sim)


def controller_rows(env, params, label, policies, pairs, seeds, penetration) -> list[dict]:
    """Rows of one controller: ``policies(state) -> policy`` over the leading axis of
    ``states`` (a run's training seeds) or None (a built-in controller)."""
    inflow = jnp.asarray([p[0] for p in pairs], jnp.float32)
    down = jnp.asarray([p[1] for p in pairs], jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), (len(pairs), seeds))
    zero = jnp.zeros(env.action_space(params).shape)

    def one(q, d, k, state):
        p = at_pair(params, q, d, penetration)
        policy = (lambda obs: zero) if state is None else policies[0](state)
        return episode(env, p, policy, k)

    per_pair = jax.vmap(jax.vmap(one, in_axes=(None, None, 0, None)), in_axes=(0, 0, 0, None))
    if policies is None:
        per = jax.tree.map(lambda x: x[None], jax.jit(
            lambda q, d, k: per_pair(q, d, k, None))(inflow, down, keys))
    else:
        per = jax.jit(jax.vmap(per_pair, in_axes=(None, None, None, 0)))(
            inflow, down, keys, policies[1])
    hours = env.horizon * float(params.sim.dt) / 3600.0
    rows = []
    for i, (q, d) in enumerate(pairs):
        flow = np.asarray(per["crossings"][:, i], np.float64) / hours / env.num_lanes
        rows.append({"controller": label, "inflow": q, "downstream": d,
                     "mpg": float(np.mean(per["mpg"][:, i])),
                     "mpg_per_seed": [float(x) for x in np.mean(per["mpg"][:, i], -1)],
                     "abs_accel": float(np.mean(per["abs_accel"][:, i])),
                     "throughput": float(flow.mean()),
                     "collisions": int(np.sum(per["collisions"][:, i]))})
    return rows


def zero_policy(env, params):
    """Zero actions (ignored by the human and expert controllers)."""
    zero = jnp.zeros(env.action_space(params).shape)
    return lambda obs: zero


def timespace(env, params, policy, path: Path, title: str, every: int = 2) -> None:
    """Per-lane time-space diagram of one episode (key 0) of ``policy``, every ``every``-th
    step, the AVs in black."""
    frames, _ = jax.jit(lambda k: policy_episode(
        env, params, policy, k, lambda step: Frame.of(step.state.traffic)))(jax.random.PRNGKey(0))
    f = jax.tree.map(lambda x: np.asarray(x)[::every], frames)
    plot.lane_time_space_diagrams(f.time, f.position, f.speed, f.active, f.lane,
                                  plot.RoadLayout.of(params.sim.road, ring=False),
                                  marked=f.kind == AV, title=title, path=path, max_speed=30.0)


def table(runs: list[str], pairs, seeds: int, penetration: float, small: bool,
          figures: Path | None = None, drivers: tuple = (None, None)) -> list[dict]:
    from trafjax import runner  # benchmarks may load runs

    loaded = [(r, runner.load_run(r, prepare=False)) for r in runs]  # warm-ups per pair
    base = loaded[0][1].env if loaded else I210ImitationEnv(**(SMALL if small else {}))
    params = with_drivers(loaded[0][1].env_params if loaded else base.default_params(), *drivers)
    q, d = pairs[0]
    rows = []
    for label in ("human", "expert"):
        env = dataclasses.replace(base, controller=label)
        rows += controller_rows(env, params, label, None, pairs, seeds, penetration)
        if figures is not None:
            timespace(env, at_pair(params, q, d, penetration), zero_policy(env, params),
                      figures / f"i210_{label}.png", f"{label}, {q:.0f} veh/h/lane, {d:.0f} m/s")
    for folder, run in loaded:
        env = dataclasses.replace(run.env, controller="policy")
        states = runner.restore_final_states(run, folder)
        run_params = with_drivers(run.env_params, *drivers)
        rows += controller_rows(env, run_params, folder, (run.trainer.policy, states),
                                pairs, seeds, penetration)
        if figures is not None:
            first = jax.tree.map(lambda x: x[0], states)
            timespace(env, at_pair(run_params, q, d, penetration), run.trainer.policy(first),
                      figures / f"i210_{Path(folder).name}.png",
                      f"{Path(folder).name}, {q:.0f} veh/h/lane, {d:.0f} m/s")
    return rows


def print_rows(rows: list[dict]) -> None:
    human = {(r["inflow"], r["downstream"]): r for r in rows if r["controller"] == "human"}
    print("| controller | inflow (veh/h/lane) | downstream (m/s) | MPG all | mean abs accel "
          "(m/s^2) | throughput (veh/h/lane) | collisions |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        h = human[(r["inflow"], r["downstream"])]
        g_mpg = "" if r is h else f" ({r['mpg'] / h['mpg'] - 1:+.1%})"
        g_flow = "" if r is h else f" ({r['throughput'] / max(h['throughput'], 1e-9) - 1:+.1%})"
        print(f"| {r['controller']} | {r['inflow']:.0f} | {r['downstream']:.0f} | "
              f"{r['mpg']:.2f}{g_mpg} | {r['abs_accel']:.3f} | {r['throughput']:.0f}{g_flow} | "
              f"{r['collisions']} |")
    for label in dict.fromkeys(r["controller"] for r in rows):
        mine = [r for r in rows if r["controller"] == label]
        thesis = THESIS.get(label if label in THESIS else "imitated")
        print(f"| **average** {label} | | | {np.mean([r['mpg'] for r in mine]):.2f} | "
              f"{np.mean([r['abs_accel'] for r in mine]):.3f} | "
              f"{np.mean([r['throughput'] for r in mine]):.0f} | thesis: {thesis[0]} mpg, "
              f"{thesis[1]} m/s^2 |")


def parse_pairs(spec: str) -> list[tuple[float, float]]:
    return [tuple(float(x) for x in item.split(":")) for item in spec.split(",")]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", action="append", default=[], help="an i210-imitation-v0 run folder")
    p.add_argument("--pairs", type=parse_pairs, default=parse_pairs("2100:5"),
                   help="inflow:downstream pairs, comma-separated (veh/h/lane : m/s)")
    p.add_argument("--seeds", type=int, default=1, help="episodes per pair")
    p.add_argument("--penetration", type=float, default=0.05, help="AV share of the inflow")
    p.add_argument("--small", action="store_true", help="without --run: the small road")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--figures", type=Path, default=None, help="folder for time-space diagrams")
    p.add_argument("--human-a", type=float, default=None, help="humans' IDM a (m/s^2)")
    p.add_argument("--lc-threshold", type=float, default=None, help="MOBIL threshold (m/s^2)")
    args = p.parse_args()
    compile_cache.enable()
    start = time.perf_counter()
    if args.figures is not None:
        args.figures.mkdir(parents=True, exist_ok=True)
    rows = table(args.run, args.pairs, args.seeds, args.penetration, args.small, args.figures,
                 (args.human_a, args.lc_threshold))
    print_rows(rows)
    print(f"wall time {time.perf_counter() - start:.0f} s (compile included)")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
