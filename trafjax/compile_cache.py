"""JAX's persistent compilation cache for the command-line tools.

A training program takes seconds to minutes to compile (``cher_ring``: about a minute on 2 cores);
with the cache on, a second run of the same program (the same experiment and shapes, any seed or
traced hyperparameter) loads the compiled executable from disk instead. The CLIs turn it on with
``enable(folder)`` at start-up; the folder is

- ``--compile-cache DIR`` where a CLI offers it, else
- the environment variable ``TRAFJAX_COMPILE_CACHE``, else
- ``~/.cache/trafjax/jax`` (``$XDG_CACHE_HOME/trafjax/jax`` when that is set);

``off`` (or ``0``, ``none``) as either value disables it. Entries are keyed by the program, the
JAX version and the backend, so a stale entry is never used; delete the folder to reclaim space.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import jax

ENV_VAR = "TRAFJAX_COMPILE_CACHE"
OFF = ("off", "0", "none", "")
MIN_COMPILE_S = 0.5  # programs that compile faster than this are not worth a disk entry


def default_folder() -> Path:
    """``$XDG_CACHE_HOME/trafjax/jax``, or ``~/.cache/trafjax/jax``."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "trafjax" / "jax"


def resolve(choice: str | None) -> Path | None:
    """The cache folder for a CLI's ``--compile-cache`` value (None: not given), or None when
    the cache is off."""
    value = choice if choice is not None else os.environ.get(ENV_VAR)
    if value is None:
        return default_folder()
    return None if value.strip().lower() in OFF else Path(value).expanduser()


def enable(choice: str | None = None) -> Path | None:
    """Turn the persistent cache on in the folder ``resolve(choice)`` names (or leave it off);
    -> the folder. A folder that cannot be created leaves the cache off (compiling still
    works), with a one-line note."""
    folder = resolve(choice)
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        print(f"note: compilation cache off ({folder}: {err.strerror})", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    return folder
