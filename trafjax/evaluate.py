"""Evaluate an AV controller on ``ring-v0`` across ring lengths (thesis Fig. 3.6), or the trained
policies of a run folder against the human baseline.

    python -m trafjax.evaluate --env ring-v0 --controller follower_stopper --lengths 220:270:10
    python -m trafjax.evaluate --run runs/cher_ring --json [--lengths 220,260] [--seeds 3]
    python -m trafjax.evaluate --scenario platoon --trajectory DIR --controller expert --json

``--scenario platoon`` evaluates the human baseline, the Ch. 6 expert or a trained run folder on
any I-24 drive folder (Table 6.4's columns; see ``trafjax.evaluate_ch6``).

``--run DIR`` works on every run folder of a traffic env, flat or hierarchical: for each training
seed, ``--seeds`` episodes of its deterministic policy and the same episodes (same keys, same
params) with the AVs driving as humans; one JSON object per training seed with ``seed``,
``mean_speed`` (all vehicles, m/s, over the control steps), ``human_mean_speed`` and
``speed_gain``, and on ring tasks with ``--lengths`` the same per ring length.

For every length L and seed it runs one episode (the warm-up with the AV driving as a human, then
the horizon with the controller) and reports, averaged over seeds: the mean speed of all vehicles
over the last 100 s, the uniform-flow speed v*(L) solved from the IDM parameters, MPG (RAV4 v2,
all vehicles, same window), mean |acceleration| (same window) and collisions (whole episode).
FollowerStopper's desired speed U is v*(L_cal) of ``--calibration-length`` (260 m by default),
as the thesis calibrated the hand-crafted controllers to one density. Episodes whose traffic
state became non-finite are counted per length (``numerically_invalid_episodes``), never folded
into the collision count; bad lengths (negative, NaN, too short for the vehicles) are refused with
one line and exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from trafjax import compile_cache
from trafjax.envs import make, registered
from trafjax.envs.ring import RingEnv, RingParams
from trafjax.envs.traffic import HasHumanBaseline
from trafjax.rl.trainer import policy_episode
from trafjax.sim import energy, metrics, models, plot, scenarios
from trafjax.sim.step import Frame
from trafjax.validation import ValidationError

CONTROLLERS = ("human", "follower_stopper", "pi_saturation")
FS_VARIANTS = {
    "plain": models.FollowerStopperParams,
    "gap_recovery": models.follower_stopper_gap_recovery,
    "time_headway": models.follower_stopper_time_headway,
}
WINDOW_S = 100.0


def parse_lengths(spec: str) -> list[int]:
    """'220:270:10' -> [220, 230, ..., 270] (inclusive stop); '260' or '230,260' also work."""
    try:
        if ":" in spec:
            start, stop, step = (int(x) for x in spec.split(":"))
            if step <= 0 or stop < start:
                raise ValueError
            return list(range(start, stop + 1, step))
        return [int(x) for x in spec.split(",")]
    except ValueError:
        raise ValueError(f"bad --lengths {spec!r}: use START:STOP:STEP (e.g. 220:270:10) "
                         "or a comma list") from None


def uniform_flow_speed(env: RingEnv, params: RingParams, length):
    """v*(L) in m/s: the speed at which evenly spaced humans neither accelerate nor brake."""
    gap = jnp.asarray(length, jnp.float32) / env.num_vehicles - scenarios.VEHICLE_LENGTH
    return models.equilibrium_speed(env.scenario.sim.accel_fn, params.sim.human, gap)


def run_episode(env: RingEnv, params: RingParams, key, policy=None):
    """One episode at ``params`` (fix the length with length_min = length_max); returns the
    ``Frame`` of every control step (leading axis = horizon). ``policy(obs) -> action``; the
    default sends zero actions (ignored by built-in controllers). A ``PolicyWithMemory`` (a
    hierarchy's manager and worker) carries its memory along the episode."""
    if policy is None:
        zero = jnp.zeros(env.action_space(params).shape)
        policy = lambda obs: zero  # noqa: E731
    frames, _ = policy_episode(env, params, policy, key, lambda step: Frame.of(step.state.traffic))
    return frames


def episode_metrics(env: RingEnv, params: RingParams, frames: Frame) -> dict:
    """Metrics of one episode over its last ``WINDOW_S`` seconds (collisions over all of it)."""
    dt = params.sim.dt
    window = jnp.minimum(jnp.round(WINDOW_S / dt).astype(jnp.int32), env.horizon)
    last = jnp.arange(env.horizon) >= env.horizon - window
    act = frames.active & last[:, None]
    return {
        "mean_speed": metrics.mean_speed(frames.speed, act),
        "mpg": energy.mpg(energy.RAV4_V2, frames.speed, frames.accel, dt, act),
        "mean_abs_accel": metrics.mean_abs_accel(frames.accel, act),
        "collisions": jnp.sum(frames.collided),
        "numerically_invalid": jnp.any(frames.invalid),
    }


def evaluate_lengths(env: RingEnv, params: RingParams, lengths, seeds: int, key,
                     policy_of=None, states=None):
    """Per-length metrics averaged over ``seeds`` episodes: all lengths and seeds run as one
    vmapped, compiled program. Returns a list of dicts (one per length).

    With trained ``states`` (a leading axis of training seeds) and ``policy_of(state) -> policy``,
    every training seed's policy drives ``seeds`` episodes per length; the means are over all of
    them and ``per_seed_mean_speed`` lists each training seed's mean.
    """
    for length in lengths:
        env.check_params(params.replace(length_min=int(length), length_max=int(length)))
    lengths = jnp.asarray(lengths, jnp.int32)

    def one(length, k, state):
        p = params.replace(length_min=length, length_max=length)
        policy = None if state is None else policy_of(state)
        return episode_metrics(env, p, run_episode(env, p, k, policy))

    def per_policy(length, keys, state):
        return jax.vmap(one, in_axes=(None, 0, None))(length, keys, state)

    keys = jax.random.split(key, (lengths.shape[0], seeds))
    if states is None:
        per = jax.jit(jax.vmap(lambda L, k: per_policy(L, k, None)))(lengths, keys)
        per = jax.tree.map(lambda x: x[:, None], per)  # (lengths, 1 policy, seeds)
    else:
        over_states = jax.vmap(per_policy, in_axes=(None, None, 0))
        per = jax.jit(jax.vmap(over_states, in_axes=(0, 0, None)))(lengths, keys, states)
    v_star = jax.vmap(lambda L: uniform_flow_speed(env, params, L))(lengths)
    rows = []
    for i, length in enumerate(np.asarray(lengths)):
        row = {
            "length": int(length),
            "mean_speed": float(jnp.mean(per["mean_speed"][i])),
            "uniform_flow_speed": float(v_star[i]),
            "mpg": float(jnp.mean(per["mpg"][i])),
            "mean_abs_accel": float(jnp.mean(per["mean_abs_accel"][i])),
            "collisions": int(jnp.sum(per["collisions"][i])),
            "numerically_invalid_episodes": int(jnp.sum(per["numerically_invalid"][i])),
        }
        if states is not None:
            row["per_seed_mean_speed"] = [float(x) for x in jnp.mean(per["mean_speed"][i], -1)]
        rows.append(row)
    return rows


def policy_timespace(env, params, policy, path, length: int = 260, title: str = "",
                     seed: int = 0, warmup_steps: int | None = None):
    """Time-space diagram of one episode driven by ``policy`` (after ``warmup_steps`` all-human
    steps, the env's own warm-up by default). Ring envs run at ring length ``length`` (m); open
    roads (no ``length_min`` in their params) ignore it."""
    if warmup_steps is not None:
        env = dataclasses.replace(env, warmup_steps=warmup_steps)
    ring_road = is_ring_task(params)
    if ring_road:
        params = params.replace(length_min=length, length_max=length)
        title = f"{title} (L = {length} m)".strip()
    frames = jax.jit(lambda k: run_episode(env, params, k, policy))(jax.random.PRNGKey(seed))
    plot.time_space_diagram(np.asarray(frames.time), np.asarray(frames.position),
                            np.asarray(frames.speed), np.asarray(frames.active),
                            ring_length=float(length) if ring_road else None,
                            max_speed=8.0 if ring_road else None, title=title, path=path)


def controller_env(env_name: str, controller: str, fs_variant: str, calibration_length: float,
                   **env_options):
    """The env with ``controller`` driving the AV, and params with U calibrated."""
    env, params = make(env_name, av_controller=controller, **env_options)
    if not (math.isfinite(calibration_length) and calibration_length > 0):
        raise ValidationError(f"--calibration-length {calibration_length}: must be a finite "
                              "length > 0 m")
    fs = FS_VARIANTS[fs_variant]()
    u = uniform_flow_speed(env, params, calibration_length)
    return env, params.replace(sim=params.sim.replace(follower_stopper=fs.replace(U=u)))


def evaluate_run(run_dir, lengths, episodes: int, key):
    """``evaluate_lengths`` with the trained policies of a run folder (every training seed)."""
    from trafjax import runner

    run = runner.load_run(run_dir)
    if not isinstance(run.env, RingEnv):
        raise FileNotFoundError(f"{run_dir}: trained on {run.experiment.env}, not a ring env")
    states = runner.restore_final_states(run, run_dir)
    rows = evaluate_lengths(run.env, run.env_params, lengths, episodes, key,
                            policy_of=run.trainer.policy, states=states)
    return rows, f"{run.experiment.algorithm} ({run.experiment.name})"


def speed_record(step):
    """What ``policy_episode`` keeps of a step for the speed comparison: the mean speed of all
    vehicles (m/s) and whether the episode was still running."""
    return step.info["mean_speed"], step.alive


def mean_while_alive(values, alive):
    """Mean of the per-step ``values`` (T,) over the steps where the episode ran (``alive``)."""
    return jnp.sum(jnp.where(alive, values, 0.0)) / jnp.maximum(jnp.sum(alive), 1)


def episode_mean_speed(env, params, policy, key):
    """Mean over the control steps of one episode of the mean speed of all vehicles (m/s)."""
    (speeds, alive), _ = policy_episode(env, params, policy, key, speed_record)
    return mean_while_alive(speeds, alive)


def human_twin(env):
    """The same env with the AVs driving as humans after the warm-up (``HasHumanBaseline``):
    with the same params and keys its episodes are the trained policy's episodes without the
    policy."""
    if not isinstance(env, HasHumanBaseline):
        raise ValidationError(f"{env.name} has no human baseline (it does not declare "
                              "HasHumanBaseline)")
    return env.human_twin()


def ring_at(params, length: int):
    """Ring-task params with every episode on a ring of ``length`` m."""
    return params.replace(length_min=length, length_max=length)


def is_ring_task(params) -> bool:
    return {"length_min", "length_max"} <= {f.name for f in dataclasses.fields(params)}


def policy_measures(run, states, params, episodes: int, key, measure=episode_mean_speed):
    """(seeds, episodes) ``measure(env, params, policy, key)`` (default: the mean speed of all
    vehicles, m/s) of each training seed's policy on the episodes of ``key``."""
    keys = jax.random.split(key, episodes)

    def per_seed(state):
        policy = run.trainer.policy(state)
        return jax.vmap(lambda k: measure(run.env, params, policy, k))(keys)

    return jax.jit(jax.vmap(per_seed))(states)


def compare_with_humans(run, states, params, episodes: int, key, measure=episode_mean_speed):
    """(seeds, episodes) ``measure`` of each training seed's policy (``policy_measures``) and
    (episodes,) that of the same episodes (same keys, same params) with the AVs driving as
    humans."""
    human = human_twin(run.env)
    zero = jnp.zeros(run.env.action_space(params).shape)
    keys = jax.random.split(key, episodes)
    baseline = jax.jit(jax.vmap(lambda k: measure(human, params, lambda o: zero, k)))(keys)
    return policy_measures(run, states, params, episodes, key, measure), baseline


def evaluate_run_per_seed(run_dir, lengths, episodes: int, key) -> list[dict]:
    """One dict per training seed of a run folder (any traffic env, flat or hierarchical):
    ``seed``, ``mean_speed`` (all vehicles, m/s, mean over ``episodes`` episodes and their
    control steps), ``human_mean_speed`` (the same episodes with the AVs driving as humans) and
    ``speed_gain`` (their ratio less 1); with ``lengths`` (ring tasks only) the same per ring
    length under ``lengths`` and the means over lengths at the top."""
    from trafjax import runner

    run = runner.load_run(run_dir)
    if lengths is not None and not is_ring_task(run.env_params):
        raise ValidationError(f"--lengths: {run.experiment.env} is not a ring task")
    states = runner.restore_final_states(run, run_dir)
    settings = [None] if lengths is None else lengths
    per = []
    for length in settings:
        params = run.env_params if length is None else ring_at(run.env_params, length)
        run.env.check_params(params)
        trained, human = compare_with_humans(run, states, params, episodes, key)
        per.append((length, np.asarray(trained).mean(1), float(np.mean(human))))
    rows = []
    for s in range(run.num_seeds):
        mean = float(np.mean([t[s] for _, t, _ in per]))
        human = float(np.mean([h for _, _, h in per]))
        row = {"seed": s, "env": run.experiment.env, "experiment": run.experiment.name,
               "episodes": episodes, "mean_speed": mean, "human_mean_speed": human,
               "speed_gain": mean / human - 1.0}
        if lengths is not None:
            row["lengths"] = [{"length": int(length), "mean_speed": float(t[s]),
                               "human_mean_speed": h} for length, t, h in per]
        rows.append(row)
    return rows


def print_per_seed(rows: list[dict]) -> None:
    """The per-seed comparison as a text table."""
    print(f"{rows[0]['experiment']} on {rows[0]['env']}: mean speed of all vehicles (m/s) over "
          f"{rows[0]['episodes']} episodes per seed, trained AVs against the same episodes "
          "with the AVs driving as humans")
    print(f"{'seed':>4} {'L (m)':>6} {'trained':>8} {'human':>8} {'gain':>7}")
    for r in rows:
        for part in r.get("lengths", []):
            gain = part["mean_speed"] / part["human_mean_speed"] - 1.0
            print(f"{r['seed']:>4} {part['length']:>6} {part['mean_speed']:>8.3f} "
                  f"{part['human_mean_speed']:>8.3f} {gain:>+7.1%}")
        print(f"{r['seed']:>4} {'all':>6} {r['mean_speed']:>8.3f} {r['human_mean_speed']:>8.3f} "
              f"{r['speed_gain']:>+7.1%}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m trafjax.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="ring-v0", help=f"one of: {', '.join(registered())}")
    p.add_argument("--controller", default="human",
                   help=f"ring: one of {', '.join(CONTROLLERS)}; --scenario platoon: human, "
                        "expert or a run folder trained on platoon-imitation-v0")
    p.add_argument("--scenario", choices=("platoon",), default=None,
                   help="platoon: Table 6.4's columns on the drive --trajectory (Ch. 6)")
    p.add_argument("--trajectory", type=Path, default=None,
                   help="--scenario platoon: a drive folder (trajectory.csv, speed.csv, "
                        "segments.json) or a shipped I-24 drive's name")
    p.add_argument("--run", type=Path, default=None,
                   help="a training run folder (any traffic env): each training seed's policy "
                        "against the same episodes with the AVs driving as humans")
    p.add_argument("--lengths", default=None,
                   help="START:STOP:STEP (inclusive) or a comma list, m (controllers: default "
                        "220:270:10; --run: ring tasks only, default the task's own draw)")
    p.add_argument("--seeds", type=int, default=3,
                   help="episodes per length (controllers) or per training seed (--run)")
    p.add_argument("--seed", type=int, default=0, help="base random seed")
    p.add_argument("--calibration-length", type=float, default=260.0,
                   help="ring length (m) whose uniform-flow speed is FollowerStopper's U")
    p.add_argument("--fs-variant", choices=sorted(FS_VARIANTS), default="plain")
    p.add_argument("--json", action="store_true",
                   help="print a JSON list: one object per length (controllers) or per "
                        "training seed (--run)")
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    compile_cache.enable()
    if args.scenario is not None:
        return evaluate_scenario(parser, args)
    if args.controller not in CONTROLLERS:
        parser.error(f"argument --controller: invalid choice: {args.controller!r} (choose from "
                     f"{', '.join(CONTROLLERS)})")
    if args.env != "ring-v0" and args.run is None:
        parser.error(f"--env {args.env!r}: only ring-v0 is evaluated by length")
    if args.seeds < 1:
        parser.error("--seeds must be >= 1")
    if not 0 <= args.seed < 2**31:
        parser.error(f"--seed {args.seed}: must be in [0, 2^31)")
    try:
        key = jax.random.PRNGKey(args.seed)
        if args.run is not None:
            lengths = None if args.lengths is None else parse_lengths(args.lengths)
            rows = evaluate_run_per_seed(args.run, lengths, args.seeds, key)
        else:
            lengths = parse_lengths(args.lengths or "220:270:10")
            env, params = controller_env(args.env, args.controller, args.fs_variant,
                                         args.calibration_length)
            rows = evaluate_lengths(env, params, lengths, args.seeds, key)
    except (ValueError, FileNotFoundError) as err:
        parser.error(str(err))
    if args.run is not None and args.json:
        print(json.dumps(rows))
    elif args.run is not None:
        print_per_seed(rows)
    if args.run is not None:
        return 0
    label = args.controller
    for row in rows:
        row["controller"] = label
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"controller {label}, {args.seeds} seeds, metrics over the last "
          f"{WINDOW_S:.0f} s")
    print(f"{'L (m)':>6} {'mean v':>8} {'v*(L)':>8} {'v/v*':>6} {'mpg':>7} {'|a|':>7} {'coll':>5}")
    for r in rows:
        print(f"{r['length']:>6} {r['mean_speed']:>8.3f} {r['uniform_flow_speed']:>8.3f} "
              f"{r['mean_speed'] / r['uniform_flow_speed']:>6.3f} {r['mpg']:>7.2f} "
              f"{r['mean_abs_accel']:>7.3f} {r['collisions']:>5}")
    return 0


def evaluate_scenario(parser, args) -> int:
    """``--scenario platoon``: Table 6.4's columns of one controller on one drive
    (``trafjax.evaluate_ch6``); a missing or malformed drive is one line, exit status 2."""
    from trafjax import evaluate_ch6

    try:
        if args.trajectory is None:
            raise ValueError("--scenario platoon needs --trajectory DIR (a drive folder)")
        row = evaluate_ch6.evaluate_drive(args.trajectory, args.controller, args.seed)
    except (ValueError, FileNotFoundError) as err:
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(row))
        return 0
    print(f"{row['controller']} on {row['drive']} ({row['steps']} steps): distance travelled "
          f"{row['distance_km']:.2f} km, MPG AVs {row['mpg_av']:.2f}, MPG all "
          f"{row['mpg_all']:.2f}, collisions {row['collisions']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
