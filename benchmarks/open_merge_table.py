"""The open merge of Ch. 7 (``open-merge-v0``): throughput and speed, all human and with trained
AVs, beside the thesis's numbers, and time-space diagrams.

    python benchmarks/open_merge_table.py [--seeds 4] [--runs DIR,...]
        [--human dt0.2,dt0.5,unscaled] [--sumo sumo,flow-way] [--figures docs/figures/open_merge]
        [--json] [--curves DIR,...]

Rows: the all-human merge (every AV driving as a human, ``controller="human"``; ``--human``
also at the merge benchmark's dt 0.5 x 2 steps, or with the 2018 papers' unscaled noise, to
see what changes the human traffic), then each ``--runs`` folder (a run trained on
``open-merge-v0`` or on ``perturbed-ring-v0``: its deterministic policy, seed 0, run on the
open merge at the run's penetration). Per row, mean +- std over ``--seeds`` episodes
(vmapped, one program): the throughput (vehicles leaving the road per hour over the 600 s
episode, after the env's warm-up), the mean speed of all vehicles (m/s), the share of
vehicle-seconds on the main road below 5 m/s (the stop-and-go waves), the env's return, and
the vehicles waiting to enter at the end (and, in ``--json``, the most vehicles present at a
control step and the steps an arrival found no free slot, ``max_present`` / ``full_steps``:
what ``num_slots`` must hold). A time-space diagram of seed 0 of each row goes to
``--figures``. ``--sumo`` adds the reference: Flow's merge network in SUMO through libsumo
(``sumo_flow_nets.build_merge``) at ``--sumo-dt`` (0.2 s), a 100 s warm-up and 600 s measured,
driven by SUMO's own IDM (``sumo``, ``sumo-sm1``) or the Flow way (``flow-way``, ``flow-way-sm9``:
IDM + N(0, 0.2) in Python), in SUMO's default speed mode or Flow's (``SUMO_VARIANTS``), one
episode per seed, with the same metrics and how the ramp vehicles merge (``sumo_merge.py``);
every row also gives the mean speed at which ramp vehicles join the main lane. ``--curves``
draws the learning curves of run folders (mean and min-max band over seeds) on one axis,
``transfer_curves.png`` (thesis Fig. 7.5: the merge trained from scratch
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
            "max_present": jnp.max(jnp.sum(out["active"], axis=-1)),
            "full_steps": state.traffic.entry.full_steps,
            "collisions": state.traffic.num_collisions,
        }
        return metrics, out

    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    metrics, frames = jax.jit(jax.vmap(one))(keys)
    return ({k: np.asarray(v) for k, v in metrics.items()},
            jax.tree.map(lambda x: np.asarray(x[0]), frames))


def draw(params, frames, title: str, path: Path) -> None:
    """Seed 0's time-space diagram, one panel per lane (``frames["av"]`` None: nobody marked)."""
    layout = plot.RoadLayout.of(params.sim.road, ring=False)
    keep = frames["alive"]
    marked = None if frames["av"] is None else frames["av"][keep]
    plot.lane_time_space_diagrams(frames["time"][keep], frames["position"][keep],
                                  frames["speed"][keep], frames["active"][keep],
                                  frames["lane"][keep], layout, marked=marked,
                                  title=title, path=path, max_speed=30.0)


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_")[:60]


def summarise(name: str, metrics: dict, wall_s: float) -> dict:
    row = {"row": name, "wall_s": wall_s}
    for key, values in metrics.items():
        row[key] = [float(values.mean()), float(values.std())]
    row["throughput_vs_thesis_human"] = row["throughput"][0] / THESIS["human_throughput"] - 1.0
    return row


HUMAN_VARIANTS = {
    "dt0.2": ("human, dt 0.2 x 5", {}),
    "dt0.5": ("human, dt 0.5 x 2", {"dt": 0.5, "sub_steps": 2}),
    "yield": ("human, dt 0.2 x 5, yielding junction", {"merge_model": "yield"}),
    "lane_change": ("human, dt 0.2 x 5, lane-change merge", {"merge_model": "lane_change"}),
    "lane_change_dt0.5": ("human, dt 0.5 x 2, lane-change merge",
                          {"merge_model": "lane_change", "dt": 0.5, "sub_steps": 2}),
    "slots64": ("human, dt 0.2 x 5, 64 slots", {"num_slots": 64}),
    "unscaled": ("human, dt 0.2 x 5, unscaled noise", {"noise_form": "unscaled"}),
    "unscaled_long": ("human, dt 0.2 x 5, unscaled noise, 500 s warm-up",
                      {"noise_form": "unscaled", "warmup_steps": 2500}),
}
"""All-human rows: the env as registered (ramp vehicles forcing their way in at the junction),
at the merge benchmark's step, with a junction where they yield (SUMO's right of way) or the
lane-change merge (the env's before Dec 18), and with the noise of the 2018 papers (N(0, 0.2)
per step, not scaled by sqrt(dt)), also after a 500 s warm-up."""

SUMO_VARIANTS = {
    "sumo": ("SUMO IDM, right of way", "sumo", None, {}),
    "sumo-sm1": ("SUMO IDM, speed mode 1", "sumo", 1, {}),
    "flow-way": ("Flow way, speed mode 1 (Flow's merge)", "flow-way", 1, {}),
    "flow-way-sm9": ("Flow way, speed mode 9", "flow-way", 9, {}),
    "flow-way-euler": ("Flow way, speed mode 1, Euler", "flow-way", 1, {"ballistic": False}),
    "krauss-sm1": ("SUMO Krauss (merge0's humans), speed mode 1", "sumo", 1, {"krauss": True}),
}
"""SUMO rows (``sumo_merge.merge_episode``): name -> (row, way, speed mode, options). Flow's
merge files give their humans ``obey_safe_speed`` (speed mode 1: safe speed only, right of way
ignored); Flow runs SUMO's Euler update (ours and the other rows: ballistic); merge0's humans
are SUMO's Krauss."""


def sumo_rows(variants: list[str], seeds: int, dt: float, figures: Path) -> list[dict]:
    """One row per SUMO variant at step ``dt``: ``seeds`` episodes (SUMO's own IDM is
    deterministic: one), 100 s warm-up, 600 s measured; seed 0's time-space diagram goes to
    ``figures``."""
    import sumo_merge  # the sibling script (benchmarks/ is on the path); needs libsumo
    _, params = make("open-merge-v0", controller="human")
    out = []
    for variant in variants:
        name, way, mode, options = SUMO_VARIANTS[variant]
        t0 = time.perf_counter()
        runs = [sumo_merge.merge_episode(way, mode, seed=k, dt=dt, record=k == 0, **options)
                for k in range(seeds if way == "flow-way" else 1)]
        frames = {**runs[0].pop("frames"), "av": None}
        frames["alive"] = np.ones(len(frames["time"]), bool)
        draw(params, frames, f"{name}, dt {dt:g}", figures / f"{_slug(f'{name} dt {dt:g}')}.png")
        metrics = {k: np.array([r[k] for r in runs], float)
                   for k in ("throughput", "mean_speed", "slow_share", "waiting_end",
                             "collisions")}
        row = summarise(f"{name}, dt {dt:g}", metrics, time.perf_counter() - t0)
        row["merges"] = {k: runs[0][k] for k in ("merges", "entry_speed", "stopped_s",
                                                 "follower_min_accel", "follower_speed_drop",
                                                 "share_stopped")}
        out.append(row)
    return out


def entry_speeds(frames) -> np.ndarray:
    """Speeds (m/s) of seed 0's ramp vehicles at the first control step they are on the main
    lane (a slot on the ramp one step and on the main lane the next, moving forward)."""
    lane, act, x, v = (frames[k] for k in ("lane", "active", "position", "speed"))
    joined = act[1:] & act[:-1] & (lane[:-1] != MAIN_LANE) & (lane[1:] == MAIN_LANE) & (
        x[1:] >= x[:-1])
    return v[1:][joined]


def human_rows(variants: list[str], junction: dict | None = None):
    """(name, env, params, policy) of the all-human merge variants; ``junction`` overrides
    fields of the junction's traced ``JunctionParams`` (the row name says which)."""
    for variant in variants:
        name, extra = HUMAN_VARIANTS[variant]
        env, params = make("open-merge-v0", controller="human", **extra)
        if junction:
            sim = params.sim.replace(junction=params.sim.junction.replace(**junction))
            env.check_params(params := params.replace(sim=sim))
            name += ", " + ", ".join(f"{k} {v:g}" for k, v in junction.items())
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
    p.add_argument("--junction", default="", metavar="FIELD=VALUE,...",
                   help="override JunctionParams fields in the human rows (e.g. foe_decel=9)")
    p.add_argument("--sumo", default="",
                   help=f"SUMO rows, comma-separated, of {', '.join(SUMO_VARIANTS)}")
    p.add_argument("--sumo-dt", type=float, default=0.2, help="the SUMO rows' step (s)")
    p.add_argument("--figures", type=Path, default=Path("docs/figures/open_merge"))
    p.add_argument("--curves", default="",
                   help="run folders (comma-separated) whose learning curves share one plot")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    args.figures.mkdir(parents=True, exist_ok=True)
    if args.curves:
        transfer_curves(args.curves.split(","), args.figures / "transfer_curves.png")
    sumo = [v for v in args.sumo.split(",") if v]
    for out in sumo_rows(sumo, args.seeds, args.sumo_dt, args.figures):
        print(json.dumps(out) if args.json else _line(out), flush=True)
    compile_cache.enable(None)
    junction = {k: float(v) for k, v in (kv.split("=") for kv in args.junction.split(",") if kv)}
    rows = list(human_rows([h for h in args.human.split(",") if h], junction))
    rows += list(run_rows([r for r in args.runs.split(",") if r]))
    for name, env, params, policy in rows:
        t0 = time.perf_counter()
        metrics, frames = episodes(env, params, policy, args.seeds)
        out = summarise(name, metrics, time.perf_counter() - t0)
        joined = entry_speeds(frames)
        out["merges"] = {"merges": len(joined), "entry_speed": [
            float(joined.mean()), float(joined.std())] if len(joined) else None}
        draw(params, frames, name, args.figures / f"{_slug(name)}.png")
        print(json.dumps(out) if args.json else _line(out), flush=True)
    return 0


def _line(out: dict) -> str:
    """One row as text."""
    ret = f"return {out['return'][0]:6.1f}  " if "return" in out else ""
    entry = (out["merges"] or {}).get("entry_speed")
    return (f"{out['row']:44} throughput {out['throughput'][0]:6.0f} +-{out['throughput'][1]:4.0f}"
            f" veh/h ({out['throughput_vs_thesis_human']:+.1%} vs 1604)  speed "
            f"{out['mean_speed'][0]:5.2f} +-{out['mean_speed'][1]:4.2f} m/s  below 5 m/s "
            f"{out['slow_share'][0]:5.1%}  {ret}waiting {out['waiting_end'][0]:4.1f}  "
            f"collisions {out['collisions'][0]:.0f}  entry speed "
            f"{'-' if entry is None else f'{entry[0]:.1f}'} m/s  ({out['wall_s']:.0f} s)")


if __name__ == "__main__":
    raise SystemExit(main())
