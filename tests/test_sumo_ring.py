"""Smoke test of the SUMO ring reference benchmark (skipped when SUMO is not installed)."""

import math

import pytest

pytest.importorskip("libsumo")
import sumo_ring  # noqa: E402  (benchmarks/sumo_ring.py: pyproject's pytest pythonpath)


def test_sumo_ring_throughput_conserves_vehicles_and_moves():
    """22 vehicles stay on the 260 m ring and the rates and mean speed are finite and positive."""
    result = sumo_ring.sumo_ring_throughput(steps=200)
    assert result["vehicle_count"] == 22
    assert result["vehicle_steps_per_s"] == pytest.approx(22 * result["env_steps_per_s"])
    for key in ("env_steps_per_s", "vehicle_steps_per_s", "mean_speed"):
        assert math.isfinite(result[key]) and result[key] > 0, key
