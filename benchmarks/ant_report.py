"""Ch. 4 report on the ant tasks: the hierarchy's variants and flat TD3 on Ant Gather, Ant Maze
and Ant Four Rooms (thesis Fig. 4.5), success per evaluation corner, and worker transfer from Ant
Gather (Fig. 4.9).

    python benchmarks/ant_report.py --runs runs/ant [--episodes 2] [--figures docs/figures]

Reads the run folders written by

    python -m trafjax.train --exp <method>_<task> --out <runs>/<method>_<task>
    python -m trafjax.train --exp <method>_<target> --out <runs>/transfer_<method>_<target> \\
        --set frozen_worker=<runs>/<method>_antgather

(methods td3, hrl, hiro, hac, cher; tasks antgather, antmaze, antfourrooms; transfer targets
antmaze, antfourrooms; missing folders are skipped). Every training seed's final deterministic
policy drives ``--episodes`` episodes per evaluation setting. Printed as markdown tables:

``goal reach`` is the mean (x, y) distance from the ant of the goals the manager set in the
evaluation episodes (m): a small goal error with a small reach means easy goals, not a better
worker. ``goal error`` is the hierarchy's last training ``goal_error`` (mean over seeds of
|manager target - reached qpos| per goal entry, m and rad mixed: how reachable the manager's goals
are for its worker).

- Ant Gather: the episode return (apples - bombs) and the steps survived;
- Ant Maze / Ant Four Rooms: per evaluation corner, the success rate (final torso distance under
  5 m) and the mean final distance (m); the same for the transfer runs.

Figures (in ``--figures``): ``ant_learning_curves.png`` (training-episode returns and the
hierarchies' goal error against env steps, mean and min-max over seeds, a column per task;
``--curves-only`` redraws just this one) and ``ant_topdown.png`` (CHER's seed-0
policy from above: its path and the manager's goals towards each Ant Maze corner, and one Ant
Gather episode).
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
from trafjax.ant.plot import plot_topdown  # noqa: E402
from trafjax.rl.trainer import EpisodeStep, PolicyWithMemory, policy_episode  # noqa: E402

METHODS = {"td3": "TD3", "hrl": "HRL", "hiro": "HIRO", "hac": "HAC", "cher": "CHER"}
TASKS = {"antgather": "ant-gather-v0", "antmaze": "ant-maze-v0",
         "antfourrooms": "ant-four-rooms-v0"}
NAVIGATION = ("antmaze", "antfourrooms")
TRANSFER_WORKERS = ("hrl", "hiro", "cher")


def episode(env, params, policy, key):
    """One episode -> per-step arrays: obs (after the step), reward, alive (still running
    before the step), the torso distance to the goal (NaN on Gather), the manager's absolute
    (x, y) target of every step and its (x, y) distance from the ant (m; both NaN for flat
    policies), and the final env state."""
    hierarchy = isinstance(policy, PolicyWithMemory)

    def record(step: EpisodeStep) -> dict:
        # the hierarchy's memory: (goal relative to the obs it was held at, steps, that obs)
        goal, _, held_at = step.memory if hierarchy else (None, None, None)
        return {"obs": step.next_obs, "reward": step.reward, "alive": step.alive,
                "target": held_at[:2] + goal[:2] if hierarchy else jnp.full(2, jnp.nan),
                "reach": jnp.linalg.norm(goal[:2]) if hierarchy else jnp.nan,
                "distance": step.info.get("distance", jnp.nan)}

    return policy_episode(env, params, policy, key, record)


def make_rollouts(run):
    """Compiled ``episode`` of every seed's final policy for every key: (states with a leading
    seed axis, env params, keys (E, 2)) -> arrays with leading axes (seeds, E). The params are
    traced, so every evaluation corner runs the same program."""

    def one(state, key, params):
        return episode(run.env, params, run.trainer.policy(state), key)

    batched = jax.vmap(jax.vmap(one, in_axes=(None, 0, None)), in_axes=(0, None, None))
    return jax.jit(lambda states, params, keys: batched(states, keys, params))


def goal_reach(out) -> float:
    """Mean (x, y) distance (m) from the ant of the goals the manager set (every k = 10 steps
    while the episode ran); NaN for flat policies."""
    reach, alive = np.asarray(out["reach"])[..., ::10], np.asarray(out["alive"])[..., ::10]
    return float(np.mean(reach[alive])) if alive.any() else float("nan")


def corner_numbers(run, states, keys) -> tuple[list[tuple[float, float]], float]:
    """Per evaluation corner: (success rate, mean final distance in m) over seeds and keys; and
    the goal reach over all of them."""
    rollouts, out, reach = make_rollouts(run), [], []
    for corner in range(len(run.env.eval_goals)):
        params = run.env.with_goal(run.env_params, corner)
        episodes = jax.device_get(rollouts(states, params, keys)[0])
        final = np.asarray(episodes["distance"])[..., -1]
        out.append((float(np.mean(final < float(params.success_distance))),
                    float(np.mean(final))))
        reach.append(goal_reach(episodes))
    return out, float(np.mean(reach))


def gather_numbers(run, states, keys) -> tuple[float, float, float]:
    """(mean return = apples - bombs, mean steps survived, goal reach) over seeds and keys."""
    out, _ = jax.device_get(make_rollouts(run)(states, run.env_params, keys))
    return (float(np.mean(np.sum(out["reward"] * out["alive"], axis=-1))),
            float(np.mean(np.sum(out["alive"], axis=-1))), goal_reach(out))


def number(x: float, fmt: str = ".2f") -> str:
    return "-" if np.isnan(x) else format(x, fmt)


def load(run_dir: Path):
    run = runner.load_run(run_dir)
    return run, runner.restore_final_states(run, run_dir)


def corner_header(env) -> str:
    corners = " | ".join(f"({x:.0f}, {y:.0f})" for x, y in env.eval_goals)
    return f"success at {corners} | final distance (m) at {corners}"


def corner_row(numbers) -> str:
    return (" | ".join(f"{s:.2f}" for s, _ in numbers) + " | "
            + " | ".join(f"{d:.1f}" for _, d in numbers))


def topdown_figure(runs: Path, keys, path: Path) -> None:
    """CHER's seed-0 policy: its path and manager goals to each Ant Maze corner, one Gather
    episode."""
    panels = []
    maze_dir, gather_dir = runs / "cher_antmaze", runs / "cher_antgather"
    first = lambda tree: jax.tree.map(lambda x: np.asarray(x)[0, 0], tree)  # noqa: E731
    if (maze_dir / "summary.json").is_file():
        run, states = load(maze_dir)
        seed0, rollouts = jax.tree.map(lambda x: x[:1], states), make_rollouts(run)
        for corner in range(len(run.env.eval_goals)):
            params = run.env.with_goal(run.env_params, corner)
            out, _ = first(jax.device_get(rollouts(seed0, params, keys[:1])))
            panels.append((run.env, out, None, np.asarray(run.env.eval_goals[corner]),
                           f"CHER on {run.env.name}, goal {corner}"))
    if (gather_dir / "summary.json").is_file():
        run, states = load(gather_dir)
        seed0 = jax.tree.map(lambda x: x[:1], states)
        out, state = first(jax.device_get(make_rollouts(run)(seed0, run.env_params, keys[:1])))
        panels.append((run.env, out, state, None, f"CHER on {run.env.name}"))
    if not panels:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.4), dpi=110)
    for ax, (env, out, state, goal, title) in zip(np.atleast_1d(axes), panels, strict=True):
        alive = np.asarray(out["alive"])
        xy = np.asarray(out["obs"])[alive, :2]
        targets = np.asarray(out["target"])[alive][::10]  # one per meta-period
        objects = collected = None
        if state is not None:
            objects, collected = state.objects, state.collected
        plot_topdown(env, path=xy, goal=goal, manager_goals=targets, objects=objects,
                     collected=collected, ax=ax, title=title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def curves_figure(runs: Path, path: Path) -> None:
    """Training-episode returns (top row) and the hierarchies' goal error (bottom row) against
    env steps, a column per task that has runs."""
    tasks = {task: [(label, runs / f"{method}_{task}") for method, label in METHODS.items()
                    if (runs / f"{method}_{task}" / "metrics.csv").is_file()]
             for task in TASKS}
    tasks = {task: found for task, found in tasks.items() if found}
    if not tasks:
        return
    fig, axes = plt.subplots(2, len(tasks), figsize=(5 * len(tasks), 7.5), dpi=120,
                             sharex="col", squeeze=False)
    thousands = matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1e3:g}k")
    for column, (task, found) in enumerate(tasks.items()):
        for label, run_dir in found:
            runfolder.learning_curve(run_dir, ax=axes[0, column], label=label)
            if label != METHODS["td3"]:
                runfolder.learning_curve(run_dir, ax=axes[1, column], label=label,
                                      column="goal_error")
        axes[0, column].set_title(TASKS[task])
        axes[0, column].set_xlabel("")
        axes[1, column].xaxis.set_major_formatter(thousands)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=Path, default=Path("runs/ant"))
    p.add_argument("--episodes", type=int, default=2, help="episodes per seed and setting")
    p.add_argument("--figures", type=Path, default=Path("docs/figures"))
    p.add_argument("--curves-only", action="store_true",
                   help="only redraw ant_learning_curves.png from the metrics (no evaluation)")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be at least 1")
    args.figures.mkdir(parents=True, exist_ok=True)
    keys = jax.random.split(jax.random.PRNGKey(2026), args.episodes)
    curves_figure(args.runs, args.figures / "ant_learning_curves.png")
    if args.curves_only:
        return 0
    for task, env_name in TASKS.items():
        print(f"\n### {env_name}\n")
        header_printed = False
        for method, label in METHODS.items():
            run_dir = args.runs / f"{method}_{task}"
            if not (run_dir / "summary.json").is_file():
                continue
            run, states = load(run_dir)
            info = runfolder.summary(run_dir)
            error = runfolder.final_metric(run_dir, "goal_error")
            lead = (f"| {label} | {run.num_seeds} | {info['env_steps']:.0f} | "
                    f"{info['wall_s']:.0f} | {number(error, '.3f')}")
            if not header_printed:
                extra = (corner_header(run.env) if task in NAVIGATION
                         else "eval return (apples - bombs) | steps survived")
                print(f"| method | seeds | env steps | train wall (s) | goal error | goal reach "
                      f"(m) | {extra} |")
                print("|---" * (6 + extra.count("|") + 1) + "|")
                header_printed = True
            if task in NAVIGATION:
                corners, reach = corner_numbers(run, states, keys)
                print(f"{lead} | {number(reach)} | {corner_row(corners)} |")
            else:
                ret, survived, reach = gather_numbers(run, states, keys)
                print(f"{lead} | {number(reach)} | {ret:.2f} | {survived:.0f} |")

    print("\n### Worker transfer from ant-gather-v0 (frozen worker, new manager)\n")
    for task in NAVIGATION:
        header_printed = False  # one header per target: the corners differ
        for method in TRANSFER_WORKERS:
            run_dir = args.runs / f"transfer_{method}_{task}"
            if not (run_dir / "summary.json").is_file():
                continue
            run, states = load(run_dir)
            if not header_printed:
                print(f"| target | worker | seeds | env steps | goal reach (m) | "
                      f"{corner_header(run.env)} |")
                print("|---" * 11 + "|")
                header_printed = True
            corners, reach = corner_numbers(run, states, keys)
            info = runfolder.summary(run_dir)
            print(f"| {TASKS[task]} | {METHODS[method]} | {run.num_seeds} | "
                  f"{info['env_steps']:.0f} | {number(reach)} | {corner_row(corners)} |")
    topdown_figure(args.runs, keys, args.figures / "ant_topdown.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
