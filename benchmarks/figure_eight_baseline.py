"""Table 3.1's human row of the figure eight: all 14 vehicles as IDM humans (the AV slots driven
as humans) on ``figureeight0-v0``, beside the thesis's 4.18 +- 0.09.

    python benchmarks/figure_eight_baseline.py [--episodes 40] [--sensitivity] [--json]

Per row, over ``--episodes`` 1500-step episodes (one vmapped, compiled program): Flow's
evaluation return (the per-step mean speed of all vehicles averaged over the episode, m/s: what
Table 3.1 reports, see ``trafjax.envs.figure_eight``) as mean and std over episodes, the training
return (the sum of eq. 3.3's rewards), the share of vehicle-steps stopped (< 0.1 m/s) and the
crossing conflicts (must be 0). ``--sensitivity`` adds rows with other gap-acceptance settings
of the crossing (``accept_time``, ``window_gap``) and the sqrt(dt)-scaled noise of later Flow.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from trafjax.envs import make

THESIS_HUMAN = 4.18  # m/s, Table 3.1 (+- 0.09)
SENSITIVITY = [  # (label, env options, crossing overrides)
    ("accept_time 0 s", {}, {"accept_time": 0.0}),
    ("accept_time 2 s", {}, {"accept_time": 2.0}),
    ("accept_time 2 s, window_gap 20 m", {}, {"accept_time": 2.0, "window_gap": 20.0}),
    ("noise sqrt(dt)-scaled", {"noise_form": "sqrt_dt"}, {}),
]


def human_episodes(episodes: int, seed: int, options: dict, crossing: dict) -> dict:
    """All-human figureeight0 episodes -> the row's statistics."""
    env, params = make("figureeight0-v0", controller="human", **options)
    params = params.replace(crossing=params.crossing.replace(**crossing))
    env.check_params(params)
    zero = jnp.zeros(env.action_space(params).shape)

    def episode(key):
        k_reset, k_run = jax.random.split(key)
        _, state = env.reset(k_reset, params)

        def body(s, k):
            _, s, r, _, _, info = env.step(k, s, zero, params)
            stopped = jnp.mean(s.traffic.speed < 0.1)
            return s, (r, info["mean_speed"], stopped, info["crossing_conflicts"])

        return jax.lax.scan(body, state, jax.random.split(k_run, env.horizon))[1]

    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    reward, speed, stopped, conflict = jax.jit(jax.vmap(episode))(keys)
    per_episode = np.asarray(speed).mean(axis=1)
    return {"mean_speed": float(per_episode.mean()), "mean_speed_std": float(per_episode.std()),
            "return": float(np.asarray(reward).sum(axis=1).mean()),
            "stopped_share": float(np.asarray(stopped).mean()),
            "conflicts": int(np.asarray(conflict).sum()), "episodes": episodes}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sensitivity", action="store_true")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    rows = [("default", {}, {})] + (SENSITIVITY if args.sensitivity else [])
    if not args.json:
        print(f"{'setting':34} {'mean speed (m/s)':>17} {'vs 4.18':>8} {'return':>8} "
              f"{'stopped':>8} {'conflicts':>9}")
    for label, options, crossing in rows:
        row = {"setting": label, **human_episodes(args.episodes, args.seed, options, crossing)}
        row["vs_thesis"] = row["mean_speed"] / THESIS_HUMAN - 1.0
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            print(f"{label:34} {row['mean_speed']:8.3f} +- {row['mean_speed_std']:5.3f} "
                  f"{row['vs_thesis']:>+8.1%} {row['return']:8.1f} {row['stopped_share']:8.1%} "
                  f"{row['conflicts']:9d}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
