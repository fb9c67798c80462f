"""Shared pytest setup: make the repository importable without an install (plain ``pytest``),
choose the number of pytest-xdist workers, compile with LLVM's cheapest optimisation level, and
give each test process one persistent compilation cache from its first test on."""

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


WORKERS = 2  # CI's 2 cores; PYTEST_XDIST_AUTO_NUM_WORKERS overrides, as does -n N

FAST_COMPILE = "--xla_backend_optimization_level=0"
"""Most of the suite's time is XLA compiling small programs once each: LLVM at -O0 cuts the CPU time
of the compile-bound files by about a third (docs/results.md, "Test-suite CPU time"). Results can
differ from an optimised build's in the last bits (no fast-math either way, but floating-point
contraction differs), so a learning test's bound must not hang on those bits. Set before JAX
starts its backend, so the workers and the CLI subprocesses the tests start inherit it; an
``XLA_FLAGS`` that sets the level itself is kept."""
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}".strip()


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (pyproject's addopts) -> ``WORKERS`` processes for a run over several test
    files (``python -m pytest``, as CI runs it), or 0 (tests run in this process, as without
    xdist) when the command names a single file or tests of one file."""
    if "PYTEST_XDIST_AUTO_NUM_WORKERS" in os.environ:
        return None  # xdist reads it
    files = {Path(arg.split("::")[0]).resolve() for arg in config.args}
    one_file = len(files) == 1 and next(iter(files)).is_file()
    return 0 if one_file else WORKERS


@pytest.fixture(scope="session", autouse=True)
def jax_compilation_cache():
    """The CLIs' persistent compilation cache (``$TRAFJAX_COMPILE_CACHE``, else
    ``~/.cache/trafjax/jax``; ``off`` leaves it off), turned on before the first test -> the
    folder or None.

    JAX opens the cache folder at the first compilation after one is set and keeps that folder
    for the rest of the process: later ``jax_compilation_cache_dir`` updates (a CLI's
    ``compile_cache.enable``, the module caches of test_grid and test_run_safety) change only
    what subprocesses are told. Set here, every pytest-xdist worker uses the same folder
    whichever file it is given first, and a program one test compiled (in this run or an
    earlier one) loads from disk in the next test that builds it.
    """
    from trafjax import compile_cache

    return compile_cache.enable()
