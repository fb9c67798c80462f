"""The Ray backend of ``python -m trafjax.grid``: every block (the cells one compiled program
trains together) is one Ray task, so blocks train in parallel across the cluster's workers.

``--address`` joins a running cluster (``ray start --head`` on one machine, ``ray start
--address HEAD:6379`` on the others); without it a local Ray instance starts, and its tasks are
parallel processes on this machine. A task rebuilds its cells from the grid's spec, trains the
block with the same ``grid_run.train_block`` the local backend runs, in a temporary folder on
its worker, and sends the cell folders back as bytes; the driver writes them into the grid
folder. No shared file system is needed; every machine needs the same trafjax installed. The
same blocks compile to the same programs, so a grid gives the same numbers on either backend
(on CPUs of one kind: XLA compiles for the host it runs on). A resumed grid sends a block's
unfinished cell folders (checkpoints included) with its task; a block whose task was interrupted
starts again from the checkpoints it had before the task began.
"""

from __future__ import annotations

import shutil
import tempfile
import warnings
from pathlib import Path

from tqdm import tqdm

from trafjax import compile_cache
from trafjax.grid_plan import Cell, Spec, cells_of
from trafjax.grid_run import block_steps, train_block
from trafjax.runfolder import clear_run_files

FORK_WARNING = r"os\.fork\(\) was called"  # JAX's warning when a subprocess starts
MISSING = "--backend ray needs Ray: pip install -e '.[ray]' (or pip install 'ray>=2.40')"


def available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def folder_files(folder: Path) -> dict[str, bytes]:
    """Relative path -> bytes of every file under ``folder`` (none if it does not exist)."""
    if not folder.is_dir():
        return {}
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def put_files(folder: Path, files: dict[str, bytes]) -> None:
    for name, data in files.items():
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)


def replace_cell(folder: Path, files: dict[str, bytes]) -> None:
    """Replace a cell folder's run files (config, metrics, checkpoints, figures, summary) by
    the ones a task sent back; other files in it stay. The files land in a sibling folder
    first and move in once all are written."""
    incoming = folder.with_name(f".{folder.name}.incoming")
    if incoming.exists():
        shutil.rmtree(incoming)
    put_files(incoming, files)
    folder.mkdir(parents=True, exist_ok=True)
    clear_run_files(folder)
    for path in sorted(incoming.iterdir()):
        path.rename(folder / path.name)
    incoming.rmdir()


def remote_block(spec_json: dict, names: list[str], files: dict[str, dict[str, bytes]],
                 shown_root: str, cache: str | None) -> dict[str, dict[str, bytes]]:
    """The body of a Ray task: train the cells ``names`` of the grid ``spec_json`` as one
    block, from the cell folders ``files`` (empty for a fresh block), with the compilation
    cache ``cache`` (``--compile-cache``) -> the cell folders."""
    compile_cache.enable(cache)
    spec = Spec.from_json(spec_json)
    by_name = {c.name: c for c in cells_of(spec, only=set(names))}
    block = [by_name[n] for n in names]
    with tempfile.TemporaryDirectory(prefix="trafjax-grid-") as tmp:
        root = Path(tmp)
        for name, cell_files in files.items():
            put_files(root / name, cell_files)
        train_block(block, root, {"signum": None}, tqdm(disable=True),
                    f"python -m trafjax.grid --resume {shown_root}", Path(shown_root))
        return {name: folder_files(root / name) for name in names}


def run_ray(todo: list[list[Cell]], out: Path, spec: Spec, bar, *, address: str | None,
            task_cpus: float, cache: str | None) -> None:
    """Submit every block as a Ray task (``task_cpus`` CPUs each) and write the cell folders
    as tasks finish; a task's error is raised here as the error it raised. Joins the cluster
    at ``address``, or starts a local one (shut down at the end) if none is connected."""
    import ray

    started = not ray.is_initialized()
    if started:
        with warnings.catch_warnings():  # Ray's daemons start by fork + exec, which is safe
            warnings.filterwarnings("ignore", FORK_WARNING, RuntimeWarning)
            ray.init(address=address, include_dashboard=False, logging_level="ERROR",
                     log_to_driver=False)
    futures = {}
    try:
        task = ray.remote(num_cpus=task_cpus, max_retries=0)(remote_block)
        futures = {task.remote(spec.to_json(), [c.name for c in block],
                               {c.name: folder_files(out / c.name) for c in block}, str(out),
                               cache):
                   block for block in todo}
        while futures:
            [ready], _ = ray.wait(list(futures), num_returns=1)
            block = futures.pop(ready)
            try:
                results = ray.get(ready)
            except ray.exceptions.RayTaskError as err:
                raise err.cause from None
            total, done = block_steps(block, out)
            for name, files in results.items():
                replace_cell(out / name, files)
            bar.update(total - done)
    except BaseException:
        for future in futures:  # on a cluster that outlives this driver, too
            ray.cancel(future, force=True)
        raise
    finally:
        if started:
            ray.shutdown()
