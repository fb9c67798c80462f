"""One gradient step, epochs of shuffled minibatches, and the Adam every TD3 learner and the
hierarchy's lambda use.

``adam(learning_rate)`` is ``optax.adam`` with the learning rate held in its state
(``optax.inject_hyperparams``): ``init`` records the rate, which may be traced (one per replica
of a vmapped sweep), and ``update`` reads the recorded rate. ``stored_adam(opt_state)`` is that
optimiser again at the rate its state holds, so a learner's update needs no hyperparameters.
Adam's other constants stay Python floats (static), as in ``optax.adam``.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import optax

ADAM_CONSTANTS = ("b1", "b2", "eps", "eps_root")
"""Adam's arguments kept static (not converted to state arrays by ``inject_hyperparams``)."""


def adam(learning_rate) -> optax.GradientTransformation:
    """Adam (optax defaults) whose state holds ``learning_rate`` (a float or traced scalar)."""
    return optax.inject_hyperparams(optax.adam, static_args=ADAM_CONSTANTS)(
        learning_rate=learning_rate)


def stored_adam(opt_state) -> optax.GradientTransformation:
    """The ``adam`` that made ``opt_state``, at the learning rate the state holds."""
    return adam(opt_state.hyperparams["learning_rate"])


def gradient_step(loss_fn: Callable, params, opt_state, tx: optax.GradientTransformation):
    """One optimiser step on ``loss_fn(params) -> (loss, aux)``; -> (params, opt_state, loss,
    aux)."""
    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss, aux


def minibatch_epochs(step: Callable, carry, data, key, num_epochs: int, num_minibatches: int):
    """``num_epochs`` passes over ``data`` (a pytree, leaves (N, ...), N divisible by
    ``num_minibatches``), each a ``lax.scan`` of ``step(carry, minibatch) -> (carry, out)`` over
    ``num_minibatches`` minibatches (leaves (N / num_minibatches, ...)) of a fresh random
    permutation; ``key`` is split into one permutation key per epoch.
    -> (carry, outs with leading (num_epochs, num_minibatches) axes)."""

    def epoch(carry, k):
        perm = jax.random.permutation(k, jax.tree.leaves(data)[0].shape[0])
        minibatches = jax.tree.map(
            lambda x: x[perm].reshape((num_minibatches, -1) + x.shape[1:]), data)
        return jax.lax.scan(step, carry, minibatches)

    return jax.lax.scan(epoch, carry, jax.random.split(key, num_epochs))
