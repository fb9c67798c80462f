"""Smoke test of the SUMO ring reference benchmark (skipped when SUMO is not installed)."""

import importlib.util
import math
from pathlib import Path

import pytest

pytest.importorskip("libsumo")

BENCHMARK = Path(__file__).resolve().parents[1] / "benchmarks" / "sumo_ring.py"


def _load_benchmark():
    """Import ``benchmarks/sumo_ring.py`` from its path (``benchmarks`` is not a package)."""
    spec = importlib.util.spec_from_file_location("sumo_ring", BENCHMARK)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_sumo_ring_throughput_conserves_vehicles_and_moves():
    """22 vehicles stay on the 260 m ring and the rates and mean speed are finite and positive."""
    result = _load_benchmark().sumo_ring_throughput(steps=200)
    assert result["vehicle_count"] == 22
    assert result["vehicle_steps_per_s"] == pytest.approx(22 * result["env_steps_per_s"])
    for key in ("env_steps_per_s", "vehicle_steps_per_s", "mean_speed"):
        assert math.isfinite(result[key]) and result[key] > 0, key
