"""Cost of the human drivers' safe-velocity cap (``Simulator.human_failsafe``) on the ring.

    python benchmarks/human_failsafe_cost.py [--batch 1024] [--steps 500]

The 22-vehicle all-human IDM ring (noise 0.2, dt 0.1), ``batch`` rings vmapped inside one
``lax.scan`` of ``steps`` steps, with the cap on and off; best of 5 calls each, interleaved, so
both see the same machine load. Prints vehicle-steps/s for each. (``ring_step_profile.py``
times the same program across noise generators too.)
"""

from __future__ import annotations

import argparse
import time

import jax
from ring_step_profile import program

from trafjax.sim import scenarios


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--steps", type=int, default=500)
    args = p.parse_args()
    scenario, params = scenarios.ring(22, 0, 260.0, av_controller="human")
    runs = {on: program(scenario, params, "threefry", on, args.batch, args.steps)
            for on in (True, False)}
    for run in runs.values():
        run(jax.random.PRNGKey(0)).block_until_ready()
    best = dict.fromkeys(runs, float("inf"))
    for rep in range(5):
        for on, run in runs.items():
            t = time.perf_counter()
            run(jax.random.PRNGKey(rep)).block_until_ready()
            best[on] = min(best[on], time.perf_counter() - t)
    for on, seconds in best.items():
        rate = args.batch * args.steps * scenario.num_slots / seconds
        print(f"human_failsafe={on}: {rate:.3e} vehicle-steps/s")


if __name__ == "__main__":
    main()
