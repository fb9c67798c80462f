"""Smoke tests of the SUMO side of the benchmark envs' speed table (skipped without SUMO): the
networks ``benchmarks/sumo_flow_nets.py`` generates have our envs' lengths, SUMO runs them with
the right vehicle counts, and the Flow-way step drives every vehicle without collisions."""

import importlib.util
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

libsumo = pytest.importorskip("libsumo")

BENCHMARK = Path(__file__).resolve().parents[1] / "benchmarks" / "sumo_flow_nets.py"


@pytest.fixture(scope="module")
def nets():
    spec = importlib.util.spec_from_file_location("sumo_flow_nets", BENCHMARK)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _lane_lengths(net: Path) -> dict[str, float]:
    return {e.get("id"): float(e.find("lane").get("length"))
            for e in ET.parse(net).getroot().iter("edge") if e.get("function") != "internal"}


def test_figure_eight_lengths_by_hand(nets):
    lengths = nets.figure_eight_lengths(30.0)
    assert lengths["bottom"] == 30.0 and lengths["upper_ring"] == pytest.approx(45 * math.pi)
    assert sum(lengths.values()) == pytest.approx(120 + 90 * math.pi)  # 402.74 m, our lap


def test_merge_net_has_flows_lengths(nets, tmp_path):
    net, _ = nets.build_merge(tmp_path)
    assert _lane_lengths(net) == pytest.approx({"inflow_highway": 100.0, "left": 500.0,
                                                "center": 100.0, "inflow_merge": 100.0,
                                                "bottom": 100.0}, abs=0.1)


def test_sumo_merge_fills_from_both_inflows(nets, tmp_path):
    with nets._running("merge", tmp_path, 120, 0.5):
        ramp, departed, arrived = 0, 0, 0
        for _ in range(120):  # 60 s of 2000 + 100 veh/h: about 33 + 2 vehicles in
            libsumo.simulationStep()
            ramp += sum(v.startswith("ramp") for v in libsumo.simulation.getDepartedIDList())
            departed += libsumo.simulation.getDepartedNumber()
            arrived += libsumo.simulation.getArrivedNumber()
        present = libsumo.vehicle.getIDCount()
    assert ramp >= 1 and 30 <= departed <= 37
    assert departed == present + arrived


@pytest.mark.parametrize("way", ["sumo", "flow-way"])
def test_figure_eight_runs_ten_steps_with_fourteen_vehicles(nets, tmp_path, way):
    rng = np.random.default_rng(0)
    with nets._running("figure_eight", tmp_path, 10, 0.1):
        assert nets.sumo_ring.ring_lane_length() == pytest.approx(120 + 90 * math.pi, abs=0.5)
        collisions = 0
        for _ in range(10):
            nets.flow_way_step(0.1, rng) if way == "flow-way" else libsumo.simulationStep()
            collisions += libsumo.simulation.getCollidingVehiclesNumber()
        ids = libsumo.vehicle.getIDList()
        speeds = [libsumo.vehicle.getSpeed(v) for v in ids]
    assert len(ids) == nets.FIGURE_EIGHT_VEHICLES and collisions == 0
    assert all(0.0 < v < 1.5 for v in speeds)  # from rest, at most 1 m/s^2 for 1 s (+ noise)


def test_grid0_has_flows_lights_and_fills(nets, tmp_path):
    with nets._running("grid0", tmp_path, 30, 1.0):
        edges = [e for e in libsumo.edge.getIDList() if not e.startswith(":")]
        assert len(edges) == 12 * 4  # 12 lines (3 rows, 3 columns, both ways) of 4 edges
        assert len(libsumo.trafficlight.getIDList()) == 9
        assert libsumo.lane.getLength("row0_east_0_0") == pytest.approx(300.0, abs=0.1)
        assert libsumo.lane.getLength("row0_east_3_0") == pytest.approx(100.0, abs=0.1)
        departed, arrived, collisions = 0, 0, 0
        for _ in range(30):  # one vehicle per line every 12 s, the first at 0 s
            libsumo.simulationStep()
            departed += libsumo.simulation.getDepartedNumber()
            arrived += libsumo.simulation.getArrivedNumber()
            collisions += libsumo.simulation.getCollidingVehiclesNumber()
        present = libsumo.vehicle.getIDCount()
    assert 24 <= departed <= 36 and departed == present + arrived and collisions == 0
