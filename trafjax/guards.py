"""What stops a run early and safely: training that diverges, and SIGINT / SIGTERM.

After each compiled chunk the runner asks ``non_finite`` whether a metric, the periodic
evaluation or the training states' parameters stopped being finite (``NonFiniteError``: that
state is never checkpointed), at the cost of one fused reduction per chunk and nothing per step.
``stop_requests`` turns the first SIGINT / SIGTERM into a request the loop honours at the next
chunk boundary, with a checkpoint (``Interrupted``).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

EPISODE_STATISTICS = ("mean_return", "policy_return", "eval_return")
"""Metrics that are NaN in an iteration where no episode ended (never infinite)."""
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class NonFiniteError(RuntimeError):
    """Training produced a non-finite metric or state: printed as one line, exit status 1."""


class Interrupted(KeyboardInterrupt):
    """Training stopped by SIGINT or SIGTERM (``signum``); the message says where and how to
    resume."""

    def __init__(self, signum: int, message: str):
        super().__init__(message)
        self.signum = signum


@jax.jit
def finite_per_seed(states) -> jnp.ndarray:
    """(seeds,) bool: every floating-point leaf of a seed's training state is finite (one fused
    reduction over the leaves)."""
    leaves = jax.tree.leaves(states)
    flags = [jnp.ones(leaves[0].shape[0], bool)] + [
        jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1) for x in leaves
        if jnp.issubdtype(x.dtype, jnp.floating)]
    return jnp.all(jnp.stack(flags), axis=0)


def first_bad_metric(metrics: dict, started: dict):
    """-> ((iteration in chunk, seed, name, value) of the first metric that must be finite and
    is not, or None; the updated ``started``).

    Episode statistics (``EPISODE_STATISTICS``) may be NaN in any iteration; the others (TD3's
    and the hierarchy's update losses are NaN before the first update) until their first finite
    value for that seed (``started``: name -> (seeds,) bool, carried from chunk to chunk).
    Infinities are never allowed."""
    found, started = [], dict(started)
    for name, value in metrics.items():
        v = np.asarray(value, np.float64)
        finite = np.isfinite(v)
        if name in EPISODE_STATISTICS:
            bad = np.isinf(v)
        else:
            before = started.get(name, np.zeros(v.shape[0], bool))
            bad = ~finite & (np.isinf(v) | before[:, None] | np.logical_or.accumulate(finite, 1))
            started[name] = before | finite.any(axis=1)
        if bad.any():
            i, s = np.argwhere(bad.T)[0]
            found.append((int(i), int(s), name, float(v[s, i])))
    return min(found, default=None), started


def non_finite(metrics: dict, evals, states, started: dict, first_iteration: int):
    """-> (what is non-finite after a chunk, as one line, or None; the updated ``started``):
    a metric, the periodic evaluation, or the training states' parameters."""
    found, started = first_bad_metric(metrics, started)
    if found is not None:
        i, s, name, value = found
        return (f"training diverged at iteration {first_iteration + i + 1} (seed {s}): "
                f"{name} = {value:g}"), started
    last = first_iteration + next(iter(metrics.values())).shape[1]
    if evals is not None and not np.isfinite(evals).all():
        s = int(np.argmin(np.isfinite(evals)))
        return (f"training diverged at iteration {last} (seed {s}): eval_return = "
                f"{float(evals[s]):g}"), started
    finite = np.asarray(finite_per_seed(states))
    if not finite.all():
        return (f"training diverged by iteration {last} (seed {int(np.argmin(finite))}): "
                "parameters are not finite"), started
    return None, started


@contextlib.contextmanager
def stop_requests(run_dir: Path):
    """Inside the block the first SIGINT / SIGTERM only records its number in the yielded dict's
    ``"signum"`` (the loop stops at the next chunk boundary, with a checkpoint) and a second
    raises ``Interrupted`` at once; the previous handlers are restored after. Signals reach the
    main thread only: elsewhere nothing is installed."""
    request = {"signum": None}

    def handle(signum, frame):
        if request["signum"] is not None:
            raise Interrupted(signum, "aborted at once; resume from the last checkpoint with: "
                              f"python -m trafjax.train --resume {run_dir}")
        request["signum"] = signum

    if threading.current_thread() is not threading.main_thread():
        yield request
        return
    previous = {s: signal.signal(s, handle) for s in STOP_SIGNALS}
    try:
        yield request
    finally:
        for s, handler in previous.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)
