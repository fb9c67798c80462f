"""The open merge of Ch. 7 (``open-merge-v0``): throughput and speed, all human and with trained
AVs, beside the thesis's numbers, and time-space diagrams.

    python benchmarks/open_merge_table.py [--seeds 4] [--runs DIR,...]
        [--human dt0.2,dt0.5,unscaled] [--figures docs/figures/open_merge] [--json]
        [--curves DIR,...]

Rows: the all-human merge (every AV driving as a human, ``controller="human"``; ``--human``
also at the merge benchmark's dt 0.5 x 2 steps, or with the 2018 papers' unscaled noise, to
see what changes the human traffic), then each ``--runs`` folder (a run trained on
``open-merge-v0`` or on ``perturbed-ring-v0``: its deterministic policy, seed 0, run on the
open merge at the run's penetration). Per row, mean +- std over ``--seeds`` episodes
(vmapped, one program): the throughput (vehicles leaving the road per hour over the 600 s
episode, after the env's warm-up), the mean speed of all vehicles (m/s), the share of
vehicle-seconds on the main road below 5 m/s (the stop-and-go waves), the env's return, and
the vehicles waiting to enter at the end. A time-space diagram of seed 0 of each row goes to
``--figures``. ``--curves`` draws the learning curves of run folders (mean and min-max band over
seeds) on one axis, ``transfer_curves.png`` (thesis Fig. 7.5: the merge trained from scratch
against the merge warm-started from the ring policy).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from trafjax import compile_cache, runfolder, runner
from trafjax.envs import make
from trafjax.fileio import save_figure
from trafjax.rl.trainer import policy_episode
from trafjax.sim import plot

THESIS = {"human_throughput": 1604.0, "free_flow": 2000.0, "av10_throughput_gain": 0.13}
"""Ch. 7.4: all-human throughput 1604 veh/h (free flow 2000); 10% AVs about +13%, speeds
nearly doubled."""
SLOW = 5.0  # m/s: below this a vehicle is in a wave
MAIN_LANE = 1  # the merge's main road (lane 0 is the ramp)


def frame(step):
    """What an episode keeps per control step: metrics and the drawing's positions."""
    s = step.state.traffic
    main = s.active & (s.lane == MAIN_LANE)
    return {"alive": step.alive, "reward": step.reward, "exits": step.info["exits"],
            "mean_speed": step.info["mean_speed"], "main": jnp.sum(main),
            "slow": jnp.sum(main & (s.speed < SLOW)), "position": s.position, "speed": s.speed,
            "active": s.active, "lane": s.lane, "av": s.kind == 1, "time": s.time}


def episodes(env, params, policy, seeds: int):
    """``seeds`` episodes of ``policy`` (vmapped) -> per-episode metrics and seed 0's frames."""
    def one(key):
        out, state = policy_episode(env, params, policy, key, frame)
        alive = out["alive"]
        span = jnp.sum(alive) * env.sub_steps * params.sim.dt
        metrics = {
            "throughput": jnp.sum(jnp.where(alive, out["exits"], 0)) * 3600.0 / span,
            "mean_speed": jnp.sum(jnp.where(alive, out["mean_speed"], 0.0)) / jnp.sum(alive),
            "slow_share": jnp.sum(out["slow"]) / jnp.maximum(jnp.sum(out["main"]), 1),
            "return": jnp.sum(jnp.where(alive, out["reward"], 0.0)),
            "waiting_end": jnp.sum(state.traffic.entry.waiting),
            "collisions": state.traffic.num_collisions,
        }
        return metrics, out

    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    metrics, frames = jax.jit(jax.vmap(one))(keys)
    return ({k: np.asarray(v) for k, v in metrics.items()},
            jax.tree.map(lambda x: np.asarray(x[0]), frames))


def draw(env, params, frames, title: str, path: Path) -> None:
    layout = plot.RoadLayout.of(params.sim.road, ring=False)
    keep = frames["alive"]
    plot.lane_time_space_diagrams(frames["time"][keep], frames["position"][keep],
                                  frames["speed"][keep], frames["active"][keep],
                                  frames["lane"][keep], layout, marked=frames["av"][keep],
                                  title=title, path=path, max_speed=30.0)


def summarise(name: str, metrics: dict, wall_s: float) -> dict:
    row = {"row": name, "wall_s": wall_s}
    for key, values in metrics.items():
        row[key] = [float(values.mean()), float(values.std())]
    row["throughput_vs_thesis_human"] = row["throughput"][0] / THESIS["human_throughput"] - 1.0
    return row


HUMAN_VARIANTS = {
    "dt0.2": ("human, dt 0.2 x 5", {}),
    "dt0.5": ("human, dt 0.5 x 2", {"dt": 0.5, "sub_steps": 2}),
    "unscaled": ("human, dt 0.2 x 5, unscaled noise", {"noise_form": "unscaled"}),
    "unscaled_long": ("human, dt 0.2 x 5, unscaled noise, 500 s warm-up",
                      {"noise_form": "unscaled", "warmup_steps": 2500}),
}
"""All-human rows: the env as registered, at the merge benchmark's step, and with the noise of
the 2018 papers (N(0, 0.2) per step, not scaled by sqrt(dt)), also after a 500 s warm-up (the
waves it starts reach the entry after about 500 s)."""


def human_rows(variants: list[str]):
    """(name, env, params, policy) of the all-human merge variants."""
    for variant in variants:
        name, extra = HUMAN_VARIANTS[variant]
        env, params = make("open-merge-v0", controller="human", **extra)
        zero = jnp.zeros(env.action_shape)
        yield name, env, params, lambda obs, zero=zero: zero


def run_rows(run_dirs: list[str]):
    """(name, env, params, policy) of each run's seed-0 policy on the open merge."""
    for run_dir in run_dirs:
        run = runner.load_run(run_dir)
        states = runner.restore_final_states(run, run_dir)
        if run.experiment.env == "open-merge-v0":
            env, params = run.env, run.env_params
        else:  # a ring policy, zero-shot on the merge
            env, params = make("open-merge-v0", av_fraction=run.env.av_fraction)
        fraction = float(params.sim.road.inflow_av_fraction)
        yield (f"{run.experiment.name} ({Path(run_dir).name}), {fraction:.1%} AVs", env, params,
               runner.final_policy(run, states))


def transfer_curves(run_dirs: list[str], path: Path) -> None:
    """The runs' training returns against env steps on one axis (Fig. 7.5)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4), dpi=120)
    for run_dir in run_dirs:
        runfolder.learning_curve(run_dir, ax=ax, label=Path(run_dir).name)
    ax.set_title("open-merge-v0: TRPO from scratch and warm-started")
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--runs", default="", help="run folders (comma-separated) to evaluate")
    p.add_argument("--human", default="dt0.2",
                   help=f"all-human rows, comma-separated, of {', '.join(HUMAN_VARIANTS)} "
                        "(empty: none)")
    p.add_argument("--figures", type=Path, default=Path("docs/figures/open_merge"))
    p.add_argument("--curves", default="",
                   help="run folders (comma-separated) whose learning curves share one plot")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    args.figures.mkdir(parents=True, exist_ok=True)
    if args.curves:
        transfer_curves(args.curves.split(","), args.figures / "transfer_curves.png")
    compile_cache.enable(None)
    rows = list(human_rows([h for h in args.human.split(",") if h]))
    rows += list(run_rows([r for r in args.runs.split(",") if r]))
    for name, env, params, policy in rows:
        t0 = time.perf_counter()
        metrics, frames = episodes(env, params, policy, args.seeds)
        out = summarise(name, metrics, time.perf_counter() - t0)
        slug = "".join(c if c.isalnum() else "_" for c in name).strip("_")[:60]
        draw(env, params, frames, name, args.figures / f"{slug}.png")
        if args.json:
            print(json.dumps(out), flush=True)
            continue
        print(f"{name:44} throughput {out['throughput'][0]:6.0f} +-{out['throughput'][1]:4.0f} "
              f"veh/h ({out['throughput_vs_thesis_human']:+.1%} vs 1604)  speed "
              f"{out['mean_speed'][0]:5.2f} +-{out['mean_speed'][1]:4.2f} m/s  below 5 m/s "
              f"{out['slow_share'][0]:5.1%}  return {out['return'][0]:6.1f}  waiting "
              f"{out['waiting_end'][0]:4.1f}  collisions {out['collisions'][0]:.0f}  "
              f"({out['wall_s']:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
