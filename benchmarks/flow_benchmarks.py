"""Table 3.1 (thesis Ch. 3.3): ARS, ES, TRPO and PPO on Flow's eleven benchmarks, beside the
thesis's rows.

    python benchmarks/flow_benchmarks.py [--envs figureeight0-v0,merge0-v0,...]
        [--algos ars,es,trpo,ppo] [--iterations 500] [--seeds 3] [--episodes 40]
        [--out runs/flow_table] [--figures DIR] [--json]

Each (algorithm, env) cell trains the shipped experiment of the env's benchmark
(``{algo}_figureeight0``, ``_merge0``, ``_grid0`` or ``_bottleneck0``, with ``--set env=NAME``
for the other variants) for ``--iterations`` iterations of Flow's 50 rollouts (Flow's budget,
and Table 3.1's, is 500) into ``OUT/{algo}_{env}_{iterations}it``. It then runs each seed's
deterministic policy for ``--episodes`` episodes and reports the measure Flow's benchmark scripts
print with ``evaluate = True``, which is what Table 3.1 holds:

- figure eight and merge: the mean speed of all vehicles over the episode (m/s);
- grid: the episode sum of the mean speed / 35 m/s (``info["delay_reward"]``);
- bottleneck: the outflow over the last 500 s (veh/h).

The human column is the same episodes (same keys) with every AV driving as a human; on the grids,
whose agent is the lights, it is Flow's actuated plan on episodes of their own keys
(``grid_baseline.py``). Cells are mean +- std over the training seeds of each seed's mean over
the episodes (Table 3.1's +- is over 40 rollouts). A cell already in ``OUT/table.jsonl`` is not
trained again, so the table can be filled in over several runs; an unfinished run folder
resumes from its last checkpoint. The figures are the learning curves of every cell of an env in
the table so far (mean and min-max band over seeds).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from grid_baseline import PLANS, checkerboard, plan_params, returns_fn

from trafjax import evaluate, experiments, runner
from trafjax.envs.traffic import HasHumanBaseline
from trafjax.rl.trainer import policy_episode
from trafjax.runfolder import learning_curve

ALGOS = ("ars", "es", "trpo", "ppo")
THESIS = {  # Table 3.1: mean, std over 40 rollouts; None: not reported ("-")
    "figureeight0-v0": {"ars": (7.31, 0.54), "es": (6.87, 0.08), "trpo": (8.26, 0.10),
                        "ppo": None, "human": (4.18, 0.09)},
    "figureeight1-v0": {"ars": (6.43, 0.01), "es": None, "trpo": (5.61, 0.55), "ppo": None,
                        "human": (4.18, 0.09)},
    "figureeight2-v0": {"ars": (5.70, 0.01), "es": (5.96, 0.00), "trpo": (5.03, 0.23),
                        "ppo": None, "human": (4.18, 0.09)},
    "merge0-v0": {"ars": (11.3, 0.31), "es": (13.31, 0.54), "trpo": (14.95, 0.12),
                  "ppo": (13.66, 0.40), "human": (7.39, 0.55)},
    "merge1-v0": {"ars": (11.06, 0.32), "es": (17.29, 0.40), "trpo": (13.74, 0.23),
                  "ppo": (14.61, 0.47), "human": (7.39, 0.55)},
    "merge2-v0": {"ars": (11.5, 0.54), "es": (17.36, 0.48), "trpo": (14.14, 0.24),
                  "ppo": (14.54, 0.31), "human": (7.39, 0.55)},
    "grid0-v0": {"ars": (270.2, 0.2), "es": (271.7, 0.6), "trpo": (296.2, 2.5),
                 "ppo": (296.8, 5.3), "human": (280.8, 1.5)},
    "grid1-v0": {"ars": (274.7, 1.0), "es": (274.3, 1.1), "trpo": (296.0, 2.0),
                 "ppo": (296.2, 2.0), "human": (276.8, 1.7)},
    "bottleneck0-v0": {"ars": (1265, 263), "es": (1360, 200), "trpo": (1298, 268),
                       "ppo": (1167, 264), "human": (1023, 263)},
    "bottleneck1-v0": {"ars": (1350, 162), "es": (1378, 192), "trpo": (1375, 61),
                       "ppo": (1258, 200), "human": (1135, 319)},
    "bottleneck2-v0": {"ars": (2284, 231), "es": (2324, 264), "trpo": (2131, 190),
                       "ppo": (2143, 208), "human": (1889, 252)},
}
MEASURES = {"figureeight": "mean speed (m/s)", "merge": "mean speed (m/s)",
            "grid": "sum of mean speed / 35 m/s", "bottleneck": "outflow, last 500 s (veh/h)"}
LAST_S = 500.0  # s: the bottleneck's outflow window, as Flow's baseline script


def benchmark(env_name: str) -> str:
    """``merge1-v0`` -> ``merge``."""
    return env_name.removesuffix("-v0").rstrip("0123456789")


def cell_experiment(algo: str, env_name: str, iterations: int, seeds: int):
    """The shipped experiment of the env's benchmark, on ``env_name``, for ``iterations``
    iterations of its rollouts."""
    name = f"{algo}_{benchmark(env_name)}0"
    base = experiments.load(name)
    budget = (f"num_iterations={iterations}" if algo in ("es", "ars") else
              f"total_steps={iterations * base.config.num_envs * base.config.num_steps}")
    return experiments.load(name, [f"env={env_name}", budget, f"seeds={seeds}"])


def flow_measure(family: str, values, alive, window: int, step_s: float):
    """Flow's measure of one episode from its per-step ``values`` (T,) (the mean speed of all
    vehicles, m/s; the grid's ``delay_reward``; the bottleneck's exits) and ``alive`` (T,) bool:
    the mean over the live steps (speed), their sum (grid), or the exits of the last ``window``
    steps of ``step_s`` s each in veh/h (bottleneck)."""
    values = jnp.where(alive, values, 0.0)
    if family == "grid":
        return jnp.sum(values)
    if family == "bottleneck":
        span = min(window, values.shape[0]) * step_s
        return jnp.sum(values[-window:]) * 3600.0 / span
    return jnp.sum(values) / jnp.maximum(jnp.sum(alive), 1)


def episode_measure(family: str):
    """(env, params, policy, key) -> Flow's measure of one episode (a scalar), the ``measure``
    that ``trafjax.evaluate.compare_with_humans`` takes."""
    field = {"grid": "delay_reward", "bottleneck": "exits"}.get(family, "mean_speed")

    def measure(env, params, policy, key):
        # only the bottleneck's outflow window needs the length of a step (grids: no sub_steps)
        step_s = params.sim.dt * env.sub_steps if family == "bottleneck" else 1.0
        window = int(round(LAST_S / step_s)) if family == "bottleneck" else 0
        (values, alive), _ = policy_episode(env, params, policy, key,
                                            lambda step: (step.info[field], step.alive))
        return flow_measure(family, values, alive, window, step_s)

    return measure


def evaluate_cell(run, states, episodes: int, key) -> tuple[np.ndarray, np.ndarray]:
    """(seeds,) each seed's mean measure over ``episodes`` episodes, and (episodes,) the human
    (or actuated-light) measure of episodes."""
    env, params, family = run.env, run.env_params, benchmark(run.experiment.env)
    measure = episode_measure(family)
    if isinstance(env, HasHumanBaseline):
        trained, human = evaluate.compare_with_humans(run, states, params, episodes, key,
                                                      measure)
    else:  # the grids: Flow's actuated lights
        trained = evaluate.policy_measures(run, states, params, episodes, key, measure)
        plan = PLANS["actuated"]
        _, human = returns_fn(env, episodes)(plan_params(params, plan["plan"], plan["yellow"]),
                                             checkerboard(env, False), key)
    return np.asarray(trained).mean(1), np.asarray(human)


def run_cell(algo: str, env_name: str, args) -> dict:
    """Train (or resume) one cell and evaluate it -> its table row."""
    exp = cell_experiment(algo, env_name, args.iterations, args.seeds)
    run_dir = args.out / f"{algo}_{env_name}_{args.iterations}it"
    t0 = time.perf_counter()
    resume = (run_dir / "config.json").is_file()
    run, states = runner.train(exp, run_dir, resume=resume, progress=not args.json)
    wall = time.perf_counter() - t0
    trained, human = evaluate_cell(run, states, args.episodes, jax.random.PRNGKey(args.eval_seed))
    return {"env": env_name, "algo": algo, "iterations": args.iterations, "seeds": args.seeds,
            "episodes": args.episodes, "measure": MEASURES[benchmark(env_name)],
            "per_seed": trained.tolist(), "mean": float(trained.mean()),
            "std": float(trained.std()), "human": [float(human.mean()), float(human.std())],
            "wall_s": wall, "resumed": resume, "run_dir": str(run_dir),
            "thesis": THESIS[env_name][algo], "thesis_human": THESIS[env_name]["human"]}


def read_rows(path: Path) -> dict:
    if not path.is_file():
        return {}
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return {(r["env"], r["algo"]): r for r in rows}


def markdown(rows: dict, envs, algos) -> str:
    """Table 3.1's layout: one line per env, ours (thesis) per algorithm, then the human column."""
    def cell(mean_std, thesis):
        ours = "" if mean_std is None else f"{mean_std[0]:.4g} +- {mean_std[1]:.2g}"
        theirs = "-" if thesis is None else f"{thesis[0]:g}"
        return f"{ours} ({theirs})" if ours else f"not run ({theirs})"

    head = "| env | measure | " + " | ".join(a.upper() for a in algos) + " | human | iterations |"
    lines = [head, "|" + "---|" * (len(algos) + 4)]
    for env in envs:
        got = [rows.get((env, a)) for a in algos]
        done = [r for r in got if r is not None]
        human = done[0]["human"] if done else None
        iters = ", ".join(sorted({str(r["iterations"]) for r in done})) or "-"
        cells = [cell(None if r is None else (r["mean"], r["std"]), THESIS[env][a])
                 for a, r in zip(algos, got, strict=True)]
        lines.append(f"| {env} | {MEASURES[benchmark(env)]} | " + " | ".join(cells)
                     + f" | {cell(human, THESIS[env]['human'])} | {iters} |")
    return "\n".join(lines)


def curves_figure(rows: dict, env: str, algos, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.8), dpi=120)
    for a in algos:
        if (env, a) in rows:
            learning_curve(rows[(env, a)]["run_dir"], ax=ax, label=a.upper())
    ax.set_title(f"{env}: training return, mean and min-max over seeds")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default=",".join(THESIS))
    p.add_argument("--algos", default=",".join(ALGOS))
    p.add_argument("--iterations", type=int, default=500, help="Flow's budget: 500")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--eval-seed", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path("runs/flow_table"))
    p.add_argument("--figures", type=Path, default=None, help="folder for the learning curves")
    p.add_argument("--json", action="store_true", help="print each row as a JSON line")
    args = p.parse_args(argv)
    envs, algos = args.envs.split(","), args.algos.split(",")
    bad = [e for e in envs if e not in THESIS] + [a for a in algos if a not in ALGOS]
    if bad or args.iterations < 1 or args.seeds < 1 or args.episodes < 1:
        p.error(f"unknown env or algorithm {bad}, or a count < 1; envs: {', '.join(THESIS)}; "
                f"algorithms: {', '.join(ALGOS)}")
    args.out.mkdir(parents=True, exist_ok=True)
    table = args.out / "table.jsonl"
    rows = read_rows(table)
    for env in envs:
        for algo in algos:
            if (env, algo) in rows and rows[(env, algo)]["iterations"] == args.iterations:
                continue
            row = run_cell(algo, env, args)
            rows[(env, algo)] = row
            with table.open("a") as f:
                f.write(json.dumps(row) + "\n")
            if args.json:
                print(json.dumps(row), flush=True)
        if args.figures is not None:
            args.figures.mkdir(parents=True, exist_ok=True)
            curves_figure(rows, env, ALGOS, args.figures / f"{env}.png")  # every cell run
    print(markdown(rows, envs, algos))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
