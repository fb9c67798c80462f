"""Orbax checkpoints of whole training states (atomic: a step directory appears only when its
write completed), for ``--resume``."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp


def _is_empty(x) -> bool:
    return np.size(x) == 0


def _placeholders(tree):
    """Zero-size arrays (e.g. MJX's actuator activations of a model without any) as 0-d
    placeholders: orbax refuses to save zero-size arrays, and they hold nothing to restore."""
    return jax.tree.map(lambda x: np.zeros((), np.asarray(x).dtype) if _is_empty(x) else x,
                        tree)


class Checkpointer:
    """Save and restore pytrees under ``<run dir>/checkpoints/<step>``; keeps the last ``keep``."""

    def __init__(self, run_dir: str | Path, keep: int = 2):
        self.path = Path(run_dir).resolve() / "checkpoints"
        self.manager = ocp.CheckpointManager(
            self.path, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True))

    def save(self, step: int, tree) -> None:
        self.manager.save(step, args=ocp.args.StandardSave(_placeholders(tree)))
        self.manager.wait_until_finished()

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def restore(self, template, step: int | None = None):
        """Restore into the structure (and dtypes) of ``template``; the latest step by default."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.path}")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _placeholders(template))
        restored = self.manager.restore(step, args=ocp.args.StandardRestore(abstract))
        return jax.tree.map(lambda t, r: t if _is_empty(t) else r, template, restored)

    def close(self) -> None:
        self.manager.close()
