"""Ch. 4 report on the traffic tasks: the hierarchy's variants and flat TD3 on ring-hrl-v0 and
highway-hrl-v0 (thesis Fig. 4.5-4.7).

    python benchmarks/hrl_report.py --runs runs/hrl [--episodes 2] [--figures docs/figures]

Reads the run folders ``<runs>/<method>_<task>`` written by ``python -m trafjax.train --exp
<method>_<task> --out <runs>/<method>_<task>`` (methods td3 (``td3_<task>_hrl``), hrl, hiro,
hac, cher, cher_dyn; tasks ring, highway; missing runs are skipped, and a task without runs gets
no table and no panel). Every training seed's final
deterministic policy drives ``--episodes`` evaluation episodes; the tables give the return, the
mean speed of all vehicles (m/s), the throughput (veh/h past x = 0 on the ring, past the end of the
control range x = 2300 m on the highway), collisions, and for the hierarchies the goal-tracking
error (mean |assigned goal - achieved AV speed| over the controlled AVs, m/s). The all-human
baseline (the runs' env's ``human_twin``, on their params) is evaluated the same way.

Figures (in ``--figures``): ``hrl_learning_curves.png`` (training-episode returns, mean and
min-max over seeds, one panel per task), ``hrl_goal_tracking.png`` (assigned goal and achieved
AV speed along one evaluation episode, CHER against HRL), ``hrl_timespace_<task>.png`` (the
all-human baseline next to the best method's seed-0 policy).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from trafjax import runfolder, runner  # noqa: E402
from trafjax.hrl import goals  # noqa: E402
from trafjax.rl.trainer import EpisodeStep, PolicyWithMemory, policy_episode  # noqa: E402
from trafjax.sim import metrics, plot  # noqa: E402
from trafjax.sim.step import Frame  # noqa: E402

METHODS = {"td3": "TD3", "hrl": "HRL", "hiro": "HIRO", "hac": "HAC", "cher": "CHER",
           "cher_dyn": "CHER (dynamic lambda)"}
TASKS = {"ring": "ring-hrl-v0", "highway": "highway-hrl-v0"}
SMOOTH = 50  # learning curves: trailing mean over this many iterations (the returns vary
# about 3x with the ring length an episode draws)


def zero_policy(env, params):
    """Zero actions (what the all-human baseline's ignored actions are)."""
    zero = jnp.zeros(env.action_space(params).shape)
    return lambda obs: zero


def run_name(method: str, task: str) -> str:
    return f"td3_{task}_hrl" if method == "td3" else f"{method}_{task}"


def episode(env, params, policy, key):
    """One episode; -> dict of per-step arrays: frames (Frame, leading axis horizon), reward,
    goal (goal_dim,) held by a hierarchy (NaN for flat policies), achieved goal entries of the
    next observation, whether the episode was still running, and the ring length (NaN off the
    ring)."""
    memory_policy = isinstance(policy, PolicyWithMemory)
    idx = jnp.asarray(env.goal_indices)

    def record(step: EpisodeStep) -> dict:
        goal = step.memory[0] if memory_policy else jnp.full(idx.shape, jnp.nan)
        return {"frames": Frame.of(step.state.traffic), "reward": step.reward, "goal": goal,
                "achieved": goals.goal_part(step.next_obs, idx), "alive": step.alive}

    out, state = policy_episode(env, params, policy, key, record)
    out["length"] = getattr(state, "length", jnp.nan)
    return out


def episode_numbers(env, params, out) -> dict:
    frames, alive = out["frames"], out["alive"]
    ring = not np.isnan(float(out["length"]))
    x = 0.0 if ring else float(params.control_max)
    dt = float(params.sim.dt)
    ring_length = out["length"] if ring else None
    if env.name.startswith("highway"):  # padded AV slots have zero speed and goal: drop them
        present = np.asarray(out["achieved"]) > 0
    else:
        present = np.ones(np.shape(out["achieved"]), bool)
    error = np.abs(np.asarray(out["goal"]) - np.asarray(out["achieved"]))
    keep = present & np.asarray(alive)[:, None]
    return {"return": float(jnp.sum(jnp.where(alive, out["reward"], 0.0))),
            "mean_speed": float(metrics.mean_speed(frames.speed, frames.active)),
            "throughput": float(metrics.throughput(frames.position, frames.active, x, dt,
                                                   ring_length)),
            "collisions": int(jnp.sum(frames.collided)),
            "goal_error": float(np.mean(error[keep])) if keep.any() else float("nan")}


def evaluate_policies(env, params, policies, keys) -> list[dict]:
    rows = []
    run = jax.jit(lambda p_index, key: episode(env, params, policies[p_index], key),
                  static_argnums=0)
    for i in range(len(policies)):
        for key in keys:
            rows.append(episode_numbers(env, params, jax.device_get(run(i, key))))
    return rows


def summarise(rows: list[dict]) -> dict:
    """Mean over episodes of each number, NaN entries left out (NaN if all are)."""
    def mean(values):
        finite = [v for v in values if not np.isnan(v)]
        return float(np.mean(finite)) if finite else float("nan")
    return {k: mean([r[k] for r in rows]) for k in rows[0]}


def seed_policies(run, states):
    return [runner.final_policy(run, states, s) for s in range(run.num_seeds)]


def runs_of(runs: Path, task: str) -> list[tuple[str, str, Path]]:
    """(method, label, run folder) of every finished run of ``task`` under ``runs``."""
    found = [(method, label, runs / run_name(method, task)) for method, label in METHODS.items()]
    return [row for row in found if (row[2] / "summary.json").is_file()]


def human_baseline(runs) -> tuple:
    """(env, params) of the all-human baseline of ``runs`` (``runner.Run``s of one task): the
    first run's ``human_twin`` with its params, so the baseline drives the env the runs were
    trained on; runs trained on differently configured envs are a ``ValueError``."""
    twins = {run.env.human_twin() for run in runs}
    if len(twins) > 1:
        raise ValueError(f"the runs were trained on differently configured envs: {twins}")
    return twins.pop(), runs[0].env_params


def report_task(task: str, found, keys, figures: Path, curve_ax, track_axes) -> None:
    """Print ``task``'s table (all-human first, then every run in ``found``), draw its learning
    curves on ``curve_ax``, CHER's and HRL's goal tracking on ``track_axes`` (ring only) and
    save the all-human against best-method time-space pair."""
    env_name = TASKS[task]
    print(f"\n### {env_name}\n")
    print("| method | seeds | env steps | train wall (s) | eval return | mean speed (m/s) "
          "| throughput (veh/h) | collisions | goal error (m/s) | final lambda |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    runs = [runner.load_run(run_dir) for _, _, run_dir in found]
    base_env, base_params = human_baseline(runs)
    base = summarise(evaluate_policies(base_env, base_params,
                                       [zero_policy(base_env, base_params)], keys))
    print(f"| all human | - | - | - | {base['return']:.4g} | {base['mean_speed']:.2f} | "
          f"{base['throughput']:.0f} | {base['collisions']:.1f} | - | - |")
    best = None
    for (method, label, run_dir), run in zip(found, runs, strict=True):
        policies = seed_policies(run, runner.restore_final_states(run, run_dir))
        numbers = summarise(evaluate_policies(run.env, run.env_params, policies, keys))
        info = runfolder.summary(run_dir)
        final_lambda = runfolder.final_metric(run_dir, "lambda")
        lam = "" if np.isnan(final_lambda) else f"{final_lambda:.3g}"
        goal_error = "" if np.isnan(numbers["goal_error"]) else f"{numbers['goal_error']:.2f}"
        print(f"| {label} | {run.num_seeds} | {info['env_steps']:.0f} | {info['wall_s']:.0f} "
              f"| {numbers['return']:.4g} | {numbers['mean_speed']:.2f} | "
              f"{numbers['throughput']:.0f} | {numbers['collisions']:.1f} | {goal_error} "
              f"| {lam} |")
        runfolder.learning_curve(run_dir, ax=curve_ax, label=label, smooth=SMOOTH)
        if best is None or numbers["return"] > best[1]:
            best = (label, numbers["return"], run, policies[0])
        if task == "ring" and method in ("hrl", "cher"):
            plot_goal_tracking(run, policies[0], keys[0], label,
                               track_axes[0 if method == "hrl" else 1])
    curve_ax.set_title(f"{env_name} (trailing mean of {SMOOTH} iterations)")
    timespace_pair(base_env, base_params, best, figures / f"hrl_timespace_{task}.png")


def plot_goal_tracking(run, policy, key, label: str, ax) -> None:
    """The assigned goal and the AV's speed along one evaluation episode (thesis Fig. 4.6)."""
    out = jax.device_get(jax.jit(lambda k: episode(run.env, run.env_params, policy, k))(key))
    time_s = np.arange(len(out["reward"])) * float(run.env_params.sim.dt)
    ax.plot(time_s, np.asarray(out["goal"])[:, 0], label="assigned goal")
    ax.plot(time_s, np.asarray(out["achieved"])[:, 0], label="AV speed")
    ax.set_title(f"{label} on {run.env.name}, seed 0")
    ax.set_xlabel("time since control start (s)")
    ax.set_ylabel("speed (m/s)")
    ax.legend()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=Path, default=Path("runs/hrl"))
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--figures", type=Path, default=Path("docs/figures"))
    args = p.parse_args(argv)
    found = {task: runs_of(args.runs, task) for task in TASKS}
    tasks = [task for task in TASKS if found[task]]
    if not tasks:
        p.error(f"no finished run under {args.runs} (expected folders such as "
                f"{args.runs / run_name('cher', 'ring')})")
    args.figures.mkdir(parents=True, exist_ok=True)
    curves, axes = plt.subplots(1, len(tasks), figsize=(6 * len(tasks), 4), dpi=120,
                                squeeze=False)
    tracking, track_axes = plt.subplots(1, 2, figsize=(12, 3.6), dpi=120, sharey=True)
    keys = list(jax.random.split(jax.random.PRNGKey(2026), args.episodes))
    for task, ax in zip(tasks, axes[0], strict=True):
        report_task(task, found[task], keys, args.figures, ax, track_axes)
    curves.tight_layout()
    curves.savefig(args.figures / "hrl_learning_curves.png")
    if "ring" in tasks:
        tracking.tight_layout()
        tracking.savefig(args.figures / "hrl_goal_tracking.png")
    return 0


def timespace_pair(base_env, base_params, best, path: Path) -> None:
    """All-human baseline next to the best method's policy (thesis Fig. 4.7)."""
    label, _, run, policy = best
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2), dpi=120, sharey=True)
    key = jax.random.PRNGKey(7)
    for ax, (env, params, pol, title) in zip(axes, [
            (base_env, base_params, zero_policy(base_env, base_params), "all human"),
            (run.env, run.env_params, policy, f"{label}, seed 0")], strict=True):
        out = jax.device_get(jax.jit(lambda k, e=env, pa=params, po=pol: episode(
            e, pa, po, k))(key))
        frames = out["frames"]
        ring = not np.isnan(float(out["length"]))
        plot.time_space_diagram(np.asarray(frames.time), np.asarray(frames.position),
                                np.asarray(frames.speed), np.asarray(frames.active),
                                ring_length=float(out["length"]) if ring else None,
                                max_speed=8.0 if ring else 30.0, title=f"{env.name}: {title}",
                                ax=ax)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
