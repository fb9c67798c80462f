"""Orbax checkpoints of whole training states, sealed by manifests.

Orbax writes a step into a temporary folder and renames it, so ``checkpoints/<step>`` appears only
once its write completed. ``save`` then seals the step: ``<step>/trafjax_manifest.json`` records
the size (bytes) and SHA-256 of every file of the step. ``restore`` checks the seal first and
refuses a step with a changed, missing or truncated file, or without a manifest
(``CheckpointError``), so a damaged checkpoint is never loaded; ``intact_steps`` lists the steps
that can be fallen back to. Orbax's ``max_to_keep`` deletes a step folder with the manifest
inside it.

A state that gained a field after a run was saved (``TrafficState.entry``: None on every network
but multi-lane open roads) no longer matches the saved tree's structure. ``restore`` then reads
the template's arrays by their field names from the saved tree (``restore_by_name``): fields the
template leaves at None need not be on disk; a field the template needs and the step lacks, or
a shape or dtype kind that changed, is still refused, except the ``REBUILT_FIELDS``, which
the code rebuilds from the rest of the state: they take the template's value.

The rest of a run folder (what a fresh run may go into, ``metrics.csv``) is
``trafjax.runfolder``.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from trafjax.fileio import write_text_atomic
from trafjax.runfolder import RunFolderError, one_line

MANIFEST = "trafjax_manifest.json"
READ_BLOCK = 1 << 20  # bytes read at a time while hashing


class CheckpointError(ValueError):
    """A checkpoint that cannot be restored (damaged, unsealed, absent, or of another state):
    printed as one line, exit status 2."""


def saved_steps(run_dir: str | Path) -> list[int]:
    """The steps under ``<run_dir>/checkpoints``, oldest first, from the folder names alone
    (a step whose orbax metadata is gone still counts, and is then found damaged)."""
    path = Path(run_dir) / "checkpoints"
    if not path.is_dir():
        return []
    return sorted(int(p.name) for p in path.iterdir() if p.is_dir() and p.name.isdigit())


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(READ_BLOCK), b""):
            digest.update(block)
    return digest.hexdigest()


def digests(step_dir: Path) -> dict[str, list]:
    """Relative path -> [size in bytes, SHA-256 hex] of every file of a step folder but the
    manifest."""
    files = (p for p in sorted(step_dir.rglob("*")) if p.is_file())
    return {p.relative_to(step_dir).as_posix(): [p.stat().st_size, sha256(p)] for p in files
            if p.relative_to(step_dir).as_posix() != MANIFEST}


def seal(step_dir: Path) -> None:
    """Write the manifest of a completed step folder."""
    write_text_atomic(step_dir / MANIFEST, json.dumps({"files": digests(step_dir)}, indent=1))


def read_manifest(step_dir: Path) -> dict[str, tuple[int, str]] | str:
    """The sealed files of a step folder, or what is wrong with its manifest."""
    try:
        raw = json.loads((step_dir / MANIFEST).read_text())["files"]
        return {str(name): (int(size), str(digest)) for name, (size, digest) in raw.items()}
    except FileNotFoundError:
        return f"it has no {MANIFEST} (its save did not finish, or it predates manifests)"
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return f"its {MANIFEST} is unreadable"


def damage(step_dir: Path) -> str | None:
    """What is wrong with a step folder (a file changed, missing or truncated since it was
    sealed, no manifest), or None when every sealed file is as it was saved."""
    sealed = read_manifest(step_dir)
    if isinstance(sealed, str):
        return sealed
    for name, (size, digest) in sealed.items():
        path = step_dir / name
        if not path.is_file():
            return f"{name} is missing"
        if path.stat().st_size != size:
            return f"{name} has {path.stat().st_size} bytes, {size} were saved"
        if sha256(path) != digest:
            return f"{name} changed since it was saved (SHA-256 differs)"
    return None


def _is_empty(x) -> bool:
    return np.size(x) == 0


def _placeholders(tree):
    """Zero-size arrays (e.g. MJX's actuator activations of a model without any) as 0-d
    placeholders: orbax refuses to save zero-size arrays, and they hold nothing to restore."""
    return jax.tree.map(lambda x: np.zeros((), np.asarray(x).dtype) if _is_empty(x) else x,
                        tree)


def _child(node, key):
    """The entry of a saved tree (orbax's nested dicts and lists) that a tree path key names."""
    if isinstance(key, jax.tree_util.SequenceKey):
        return node[key.idx]
    if isinstance(key, jax.tree_util.GetAttrKey):
        return node[key.name]
    return node[key.key]  # DictKey, FlattenedIndexKey


REBUILT_FIELDS = frozenset({"position_order"})
"""State fields that need not be on disk: ``TrafficState.position_order`` (multi-lane open
roads) is any permutation of the slots, sorted again exactly by the next step
(``trafjax.sim.order``), so a step saved before it existed takes the template's."""


def _rebuilt(path) -> bool:
    return any(isinstance(k, jax.tree_util.GetAttrKey) and k.name in REBUILT_FIELDS
               for k in path)


def restore_by_name(abstract, saved, template=None):
    """``abstract``'s structure (shape-dtype leaves) filled from ``saved`` (a step restored
    without a template) by each leaf's path of field names, keys and indices. Entries of ``saved``
    that ``abstract`` lacks are ignored; a ``REBUILT_FIELDS`` leaf that ``saved`` lacks comes
    from ``template`` (``abstract``'s structure, values). ``KeyError`` / ``IndexError``: a leaf
    missing from the step; ``ValueError``: a shape that changed."""
    values = {} if template is None else {
        jax.tree_util.keystr(p): v for p, v in jax.tree_util.tree_flatten_with_path(template)[0]}

    def fill(path, leaf):
        node = saved
        try:
            for key in path:
                node = _child(node, key)
        except (KeyError, IndexError):
            if not (_rebuilt(path) and jax.tree_util.keystr(path) in values):
                raise
            node = values[jax.tree_util.keystr(path)]
        value = np.asarray(node)
        if not isinstance(leaf, jax.ShapeDtypeStruct):  # a Python number (the chunk, wall_s)
            return type(leaf)(value)
        if value.shape != leaf.shape:
            raise ValueError(f"{jax.tree_util.keystr(path)} has shape {value.shape} on disk, "
                             f"{leaf.shape} in this state")
        return value.astype(leaf.dtype)

    return jax.tree_util.tree_map_with_path(fill, abstract)


class Checkpointer:
    """Save and restore pytrees under ``<run dir>/checkpoints/<step>``; keeps the last ``keep``."""

    def __init__(self, run_dir: str | Path, keep: int = 2):
        self.run_dir = Path(run_dir).resolve()
        self.path = self.run_dir / "checkpoints"
        self.manager = ocp.CheckpointManager(
            self.path, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True))

    def save(self, step: int, tree) -> None:
        """Save ``tree`` as ``step``, wait for orbax to finish, then seal the step."""
        self.manager.save(step, args=ocp.args.StandardSave(_placeholders(tree)))
        self.manager.wait_until_finished()
        seal(self.path / str(step))

    def latest_step(self) -> int | None:
        """The newest step folder, intact or not (None if there is none)."""
        return max(saved_steps(self.run_dir), default=None)

    def intact_steps(self) -> list[int]:
        """The steps that pass ``check``, newest first."""
        return [s for s in reversed(saved_steps(self.run_dir)) if damage(self.path / str(s))
                is None]

    def check(self, step: int) -> None:
        """Raise ``CheckpointError`` naming the step, the damaged file and the way out, unless
        every file of ``step`` is as it was saved."""
        problem = damage(self.path / str(step))
        if problem is not None:
            raise CheckpointError(
                f"checkpoint {step} in {self.path} is damaged: {problem}; resume from the "
                f"newest intact one with: python -m trafjax.train --resume {self.run_dir} "
                "--fallback")

    def remove(self, step: int) -> None:
        """Delete the folder of ``step`` (a damaged one, before the run recomputes it)."""
        shutil.rmtree(self.path / str(step))
        self.manager.reload()

    def restore(self, template, step: int | None = None):
        """Restore into the structure (and dtypes) of ``template``; the latest step by default.
        The step's files are checked against its manifest first."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.path}")
        self.check(step)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _placeholders(template))
        try:
            restored = self.manager.restore(step, args=ocp.args.StandardRestore(abstract))
        except Exception as err:  # orbax's errors are many and multi-line: one line here
            try:
                saved = self.manager.restore(step, args=ocp.args.StandardRestore())
                restored = restore_by_name(abstract, saved, _placeholders(template))
            except (KeyError, IndexError, TypeError, ValueError) as by_name:
                raise CheckpointError(
                    f"checkpoint {step} in {self.path} cannot be restored into this run's "
                    f"state: {one_line(err)} (by field name: {one_line(by_name)})") from None
        # a rebuilt field that the step lacks comes back as None from orbax: the template's
        return jax.tree_util.tree_map_with_path(
            lambda p, t, r: t if _is_empty(t) or (r is None and _rebuilt(p)) else r,
            template, restored)

    def close(self) -> None:
        self.manager.close()


def open_checkpoints(run_dir: Path) -> Checkpointer:
    """The checkpoints of a run folder that holds some (else ``RunFolderError``, creating
    nothing)."""
    if not saved_steps(run_dir):
        raise RunFolderError(f"{run_dir} holds no checkpoint (checkpoints/ is empty or missing); "
                             f"start the run afresh with --exp NAME --out {run_dir} --overwrite")
    return Checkpointer(run_dir)


