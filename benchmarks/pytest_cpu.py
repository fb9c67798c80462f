"""A pytest plugin that records each test phase's CPU seconds, for keeping the suite inside CI's
budget on a shared machine (wall times there move with the load; CPU times much less).

    TRAFJAX_COMPILE_CACHE=$(mktemp -d) PYTHONPATH=benchmarks \
        python -m pytest tests/test_x.py -p pytest_cpu

writes ``pytest_cpu.txt`` (``$PYTEST_CPU_OUT`` to choose): one line per setup / call / teardown,
the most CPU first: CPU seconds (user + sys of this process and of the subprocesses it waited
for) and wall seconds, then the totals. An empty compilation cache, as above, measures what a
clean CI clone pays. Processes nobody waits for (Ray's workers) are not counted.
"""

from __future__ import annotations

import os
import resource
import time

import pytest

ROWS: list[tuple[float, float, str, str]] = []  # (CPU s, wall s, phase, test id)


def cpu_seconds() -> float:
    """User + system CPU seconds of this process and its waited-for children."""
    own, children = (resource.getrusage(who) for who in
                     (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def timed(phase: str):
    @pytest.hookimpl(hookwrapper=True)
    def hook(item):
        cpu, wall = cpu_seconds(), time.perf_counter()
        yield
        ROWS.append((cpu_seconds() - cpu, time.perf_counter() - wall, phase, item.nodeid))
    return hook


pytest_runtest_setup = timed("setup")
pytest_runtest_call = timed("call")
pytest_runtest_teardown = timed("teardown")


def pytest_sessionfinish(session):
    lines = [f"{cpu:8.2f} cpu {wall:8.2f} wall {phase:8s} {name}"
             for cpu, wall, phase, name in sorted(ROWS, reverse=True)]
    lines.append(f"TOTAL {sum(r[0] for r in ROWS):.1f} cpu {sum(r[1] for r in ROWS):.1f} wall")
    with open(os.environ.get("PYTEST_CPU_OUT", "pytest_cpu.txt"), "w") as f:
        f.write("\n".join(lines) + "\n")
