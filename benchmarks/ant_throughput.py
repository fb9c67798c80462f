"""Ant task throughput on the ant's pipelines (``mjx``: MuJoCo's MJX called directly; Brax's
``spring``, ``positional``, ``generalized``) against MuJoCo's C engine on the same ant model.

    python benchmarks/ant_throughput.py [--json] [--batch-sizes 1,8,64,256,1024]
        [--pipelines mjx,spring,positional] [--tasks ant-maze-v0,ant-four-rooms-v0,ant-gather-v0]

Brax is optional: without it the Brax pipelines and the ``agreement`` part are left out (a note
on stderr). Parts:
- ``agreement``: per task, ``mjx`` against ``brax-mjx`` (Brax's wrapper around the same MJX
  model and options): 4 envs reset and stepped 50 times with the same keys and random torques;
  the largest absolute difference of the observations (reset included) and of the rewards, and
  the first env step at which an observation differs (None: bit-identical).
- ``physics``: per pipeline, is the physics sound? The ant standing with zero torques for 2 s
  (torso height after, m) and 16 random-torque rollouts of 5 s (mean / max torso height, all
  finite), next to the same for MuJoCo C (``mujoco.mj_step``, the same MJCF). A pipeline is
  ``sound`` when everything is finite, the standing height is within 5 cm of MuJoCo's and the
  mean torso height under random torques within 10 cm of MuJoCo's.
- ``rows``: env steps/s of ``env.step`` (``jax.vmap`` over ``batch`` envs, ``steps`` steps in one
  ``lax.scan``, random torques), with the compile time of the first call: every task on the
  first sound pipeline of ``--pipelines`` (the default, ``mjx``); ``ant-maze-v0`` on the
  other sound pipelines at the batch sizes up to 64 (the physics is the same in every task, and
  ``generalized`` runs about 200 env steps/s); and every task at the largest batch up to 256
  split over the machine's cores as XLA host devices (``x2 dev``; this script sets
  ``XLA_FLAGS=--xla_force_host_platform_device_count=2``; at batch 1024 the 2-device program
  hung on the 2-core development machine). Each rate is the best of 3 timed calls.
- ``walls``: the cost of the analytic walls: the maze with an empty layout (no walls), the maze
  (6 boxes) and Four Rooms (14 boxes) timed in turn at one batch size (256 or the largest below).
- ``mujoco``: one env stepped by MuJoCo C (``mj_step`` x 5 per env step in a Python loop, random
  torques), and the ratio of each task's best JAX rate to it.

With ``--json`` it prints one JSON object with all of the above.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import NamedSharding  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402

from trafjax.ant import BRAX_PIPELINES, AntNavigationEnv, AntPhysics  # noqa: E402
from trafjax.ant.model import CTRL_LIMIT, FRAME_SKIP, ant_xml, init_qpos  # noqa: E402
from trafjax.ant.physics import brax_pipeline  # noqa: E402
from trafjax.envs import make  # noqa: E402

TASKS = ("ant-maze-v0", "ant-four-rooms-v0", "ant-gather-v0")
NO_WALLS = "ant-maze-v0 (no walls)"


def mujoco_model():
    model = mujoco.MjModel.from_xml_string(ant_xml())
    return model, mujoco.MjData(model)


def mujoco_physics(seconds_stand: float = 2.0, seconds_random: float = 5.0, runs: int = 16):
    """Standing height and random-torque torso heights under MuJoCo C."""
    model, data = mujoco_model()
    data.qpos[:] = init_qpos()
    for _ in range(int(round(seconds_stand / model.opt.timestep))):
        mujoco.mj_step(model, data)
    stand = float(data.qpos[2])
    rng = np.random.default_rng(0)
    zs = []
    for _ in range(runs):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = init_qpos()
        for _ in range(int(round(seconds_random / 0.1))):
            data.ctrl[:] = rng.uniform(-CTRL_LIMIT, CTRL_LIMIT, 8)
            for _ in range(FRAME_SKIP):
                mujoco.mj_step(model, data)
            zs.append(data.qpos[2])
    zs = np.asarray(zs)
    return {"pipeline": "mujoco C", "stand_z": stand, "random_z_mean": float(zs.mean()),
            "random_z_max": float(zs.max()), "finite": bool(np.all(np.isfinite(zs)))}


def pipeline_physics(pipeline: str, reference: dict, runs: int = 16) -> dict:
    """The checks of ``mujoco_physics`` on one pipeline (0.1 s steps of ``AntPhysics``)."""
    physics = AntPhysics(pipeline)
    q0, qd0 = jnp.asarray(init_qpos()), jnp.zeros(14)

    @jax.jit
    def run(key):
        stand = jax.lax.scan(lambda s, _: (physics.step(s, jnp.zeros(8)), None),
                             physics.init(q0, qd0), None, 20)[0]

        def one(k):
            def body(s, kk):
                a = jax.random.uniform(kk, (8,), minval=-CTRL_LIMIT, maxval=CTRL_LIMIT)
                s = physics.step(s, a)
                return s, s.q[2]

            return jax.lax.scan(body, physics.init(q0, qd0), jax.random.split(k, 50))[1]

        return stand.q[2], jax.vmap(one)(jax.random.split(key, runs))

    stand, zs = jax.device_get(run(jax.random.key(0)))
    finite = bool(np.isfinite(stand) and np.all(np.isfinite(zs)))
    out = {"pipeline": pipeline, "stand_z": float(stand), "random_z_mean": float(np.mean(zs)),
           "random_z_max": float(np.max(zs)), "finite": finite}
    out["sound"] = bool(finite and abs(out["stand_z"] - reference["stand_z"]) < 0.05
                        and abs(out["random_z_mean"] - reference["random_z_mean"]) < 0.1)
    return out


def make_env(task: str, pipeline: str):
    if task == NO_WALLS:
        env = AntNavigationEnv(layout=("r",), pipeline=pipeline, name=NO_WALLS)
        return env, env.default_params()
    return make(task, pipeline=pipeline)


def rollout(env, params, batch: int, steps: int, keep_obs: bool = False):
    """run(key) -> rewards (steps, batch), or with ``keep_obs`` (reset obs (batch, n), obs
    (steps, batch, n), rewards): ``steps`` vmapped env steps of ``batch`` envs with random
    torques in one scan."""

    def run(key):
        k_reset, k_run = jax.random.split(key)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, batch),
                                                           params)

        def body(s, k):
            k_act, k_step = jax.random.split(k)
            a = jax.random.uniform(k_act, (batch, 8), minval=-CTRL_LIMIT, maxval=CTRL_LIMIT)
            step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
            o, s, reward, *_ = step(jax.random.split(k_step, batch), s, a, params)
            return s, ((o, reward) if keep_obs else reward)

        out = jax.lax.scan(body, state, jax.random.split(k_run, steps))[1]
        return (obs, *out) if keep_obs else out

    return run


def compiled_rollout(task: str, pipeline: str, batch: int, steps: int, devices: int = 1):
    """(jitted run(key) -> rewards (steps, batch), key maker): ``rollout`` of ``batch`` envs.
    With ``devices`` > 1 the batch is split over that many XLA host devices (``shard_map``, one
    CPU thread each)."""
    env, params = make_env(task, pipeline)
    local = rollout(env, params, batch // devices, steps)

    def run(key):
        return local(key[0] if key.shape else key)  # a block of one key under shard_map

    if devices == 1:
        return jax.jit(run), jax.random.key
    mesh = jax.make_mesh((devices,), ("batch",))
    run = jax.shard_map(run, mesh=mesh, in_specs=P("batch"), out_specs=P(None, "batch"),
                        check_vma=False)
    sharding = NamedSharding(mesh, P("batch"))
    return jax.jit(run), lambda i: jax.device_put(jax.random.split(jax.random.key(i), devices),
                                                  sharding)


def agreement(task: str, batch: int = 4, steps: int = 50) -> dict:
    """``mjx`` against ``brax-mjx`` on ``task``: the same keys and torques, observations and
    rewards compared (see the module docstring)."""
    outs = []
    for pipeline in ("mjx", "brax-mjx"):
        env, params = make_env(task, pipeline)
        outs.append(jax.device_get(jax.jit(rollout(env, params, batch, steps, keep_obs=True))(
            jax.random.key(0))))
    (obs0_a, obs_a, rew_a), (obs0_b, obs_b, rew_b) = outs
    obs_a, obs_b = np.concatenate([obs0_a[None], obs_a]), np.concatenate([obs0_b[None], obs_b])
    diff = np.abs(obs_a - obs_b).reshape(steps + 1, -1).max(-1)  # per env step, 0 = reset
    differs = np.flatnonzero(diff > 0)
    return {"task": task, "batch": batch, "steps": steps, "max_abs_obs_diff": float(diff.max()),
            "max_abs_reward_diff": float(np.abs(rew_a - rew_b).max()),
            "first_step_differing": int(differs[0]) if differs.size else None,
            "finite": bool(np.all(np.isfinite(obs_a)) and np.all(np.isfinite(obs_b)))}


def has_brax() -> bool:
    try:
        brax_pipeline("brax-mjx")
    except ImportError as e:
        print(f"note: {e}; the Brax pipelines and the agreement part are left out",
              file=sys.stderr)
        return False
    return True


def timed_call(run, key) -> tuple[float, jnp.ndarray]:
    t0 = time.perf_counter()
    out = jax.block_until_ready(run(key))
    return time.perf_counter() - t0, out


def env_row(task: str, pipeline: str, batch: int, steps: int, devices: int = 1,
            repeats: int = 3) -> dict:
    """Compile time (first call) and env steps/s (best of ``repeats`` calls) of one rollout."""
    run, key = compiled_rollout(task, pipeline, batch, steps, devices)
    first, _ = timed_call(run, key(0))
    times, rewards = zip(*(timed_call(run, key(i + 1)) for i in range(repeats)), strict=True)
    best = min(times)
    name = pipeline if devices == 1 else f"{pipeline} x{devices} dev"
    return {"task": task, "pipeline": name, "batch": batch, "steps": steps,
            "compile_s": first - best, "env_steps_per_s": batch * steps / best,
            "finite": bool(jnp.all(jnp.isfinite(rewards[-1])))}


def wall_cost(pipeline: str, batch: int, steps: int, repeats: int = 5) -> dict:
    """Env steps/s of the maze without walls, with its 6 wall boxes and Four Rooms (14 boxes),
    timed in turn (best of ``repeats`` each) so that a busy machine slows all alike."""
    tasks = (NO_WALLS, "ant-maze-v0", "ant-four-rooms-v0")
    runs = {t: compiled_rollout(t, pipeline, batch, steps) for t in tasks}
    for run, key in runs.values():
        timed_call(run, key(0))
    best = dict.fromkeys(tasks, np.inf)
    for i in range(repeats):
        for t, (run, key) in runs.items():
            best[t] = min(best[t], timed_call(run, key(i + 1))[0])
    rate = {t: batch * steps / best[t] for t in tasks}
    return {"pipeline": pipeline, "batch": batch, "steps": steps, "env_steps_per_s": rate,
            "cost_vs_no_walls": {t: rate[NO_WALLS] / rate[t] - 1.0 for t in tasks[1:]}}


def mujoco_row(steps: int = 1000) -> dict:
    """One ant stepped by MuJoCo C: random torques, ``mj_step`` x 5 per env step."""
    model, data = mujoco_model()
    data.qpos[:] = init_qpos()
    actions = np.random.default_rng(0).uniform(-CTRL_LIMIT, CTRL_LIMIT, (steps, 8))
    t0 = time.perf_counter()
    for a in actions:
        data.ctrl[:] = a
        for _ in range(FRAME_SKIP):
            mujoco.mj_step(model, data)
    return {"task": "ant (physics only)", "pipeline": "mujoco C", "batch": 1, "steps": steps,
            "compile_s": 0.0, "env_steps_per_s": steps / (time.perf_counter() - t0),
            "finite": bool(np.all(np.isfinite(data.qpos)))}


def steps_for(batch: int) -> int:
    """Timed steps per run: about 4096 env steps, between 10 and 200 scan steps."""
    return int(np.clip(4096 // batch, 10, 200))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch-sizes", default="1,8,64,256,1024")
    p.add_argument("--pipelines", default="mjx,spring,positional,generalized",
                   help="pipelines to check against MuJoCo C; the sound ones are timed")
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    batches = [int(b) for b in args.batch_sizes.split(",")]
    tasks = args.tasks.split(",")

    brax = has_brax()
    agree = [agreement(task) for task in tasks] if brax else []
    for r in agree:
        print(json.dumps(r), file=sys.stderr, flush=True)
    reference = mujoco_physics()
    physics = [reference] + [pipeline_physics(name, reference)
                             for name in args.pipelines.split(",")
                             if brax or name not in BRAX_PIPELINES]
    sound = [r["pipeline"] for r in physics if r.get("sound")]

    rows = []
    for k, pipeline in enumerate(sound):
        timed = tasks if k == 0 else [t for t in tasks if t == "ant-maze-v0"]
        for task in timed:
            for batch in batches if k == 0 else [b for b in batches if b <= 64]:
                rows.append(env_row(task, pipeline, batch, steps_for(batch)))
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    devices = len(jax.devices())
    split = [b for b in batches if devices <= b <= 256]
    if sound and devices > 1 and split:  # every task's batch split over the host devices
        for task in tasks:
            batch = max(split)
            rows.append(env_row(task, sound[0], batch, steps_for(batch), devices=devices))
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    walls = None
    if sound:
        batch = max(b for b in batches if b <= 256) if min(batches) <= 256 else min(batches)
        walls = wall_cost(sound[0], batch, steps_for(batch))
    mj = mujoco_row()
    ratios = {task: max((r["env_steps_per_s"] for r in rows if r["task"] == task), default=0.0)
              / mj["env_steps_per_s"] for task in tasks}
    result = {"device": str(jax.devices()[0]), "agreement": agree, "physics": physics,
              "rows": rows + [mj],
              "walls": walls,
              "mujoco_env_steps_per_s": mj["env_steps_per_s"], "best_ratio_vs_mujoco": ratios}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"Ant tasks on {result['device']}; one env step = 0.1 s of physics")
    for r in agree:
        first = r["first_step_differing"]
        print(f"mjx vs brax-mjx, {r['task']}: {r['batch']} envs x {r['steps']} steps, max |obs "
              f"diff| {r['max_abs_obs_diff']:.3g}, max |reward diff| "
              f"{r['max_abs_reward_diff']:.3g}, "
              + ("bit-identical" if first is None else f"first differing step {first}"))
    print(f"{'physics':<12} {'stand z':>8} {'rand z mean':>12} {'rand z max':>11} {'sound':>6}")
    for r in physics:
        print(f"{r['pipeline']:<12} {r['stand_z']:>8.3f} {r['random_z_mean']:>12.3f} "
              f"{r['random_z_max']:>11.3f} {str(r.get('sound', 'ref')):>6}")
    print(f"{'task':<24} {'pipeline':<11} {'batch':>6} {'steps':>6} {'compile s':>10} "
          f"{'env steps/s':>12}")
    for r in rows + [mj]:
        print(f"{r['task']:<24} {r['pipeline']:<11} {r['batch']:>6} {r['steps']:>6} "
              f"{r['compile_s']:>10.1f} {r['env_steps_per_s']:>12.4g}")
    if walls:
        cost = ", ".join(f"{t} {100 * c:+.1f}%" for t, c in walls["cost_vs_no_walls"].items())
        print(f"walls on {walls['pipeline']}, batch {walls['batch']}: time per step vs no walls: "
              f"{cost}")
    for task, ratio in ratios.items():
        print(f"{task}: best JAX / MuJoCo C = {ratio:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
