"""Smoke test of the SUMO side of the multi-lane benchmarks (skipped without SUMO): the straight
multi-lane road that ``benchmarks/sumo_multilane.py`` builds for the bottleneck has Flow's lanes
per edge, and SUMO's IDM + LC2013 fills it from the per-lane inflows."""

import math
import xml.etree.ElementTree as ET

import pytest

pytest.importorskip("libsumo")
import sumo_multilane  # noqa: E402  (benchmarks/sumo_multilane.py: pyproject's pytest pythonpath)

EDGES = [(100.0, 4, 23.0), (310.0, 4, 23.0), (140.0, 4, 23.0), (280.0, 2, 23.0), (155.0, 1, 23.0)]
IDM = {"v0": 30.0, "T": 1.0, "a": 1.0, "b": 1.5, "delta": 4.0, "s0": 2.0}


def test_open_road_has_the_lanes_of_each_edge(tmp_path):
    vtype = sumo_multilane.sumo_ring.idm_vtype(sumo_multilane.VTYPE_ID, IDM)
    net, _ = sumo_multilane.build_open_road(tmp_path, EDGES, 625.0, 10.0, vtype)
    edges = {e.get("id"): e for e in ET.parse(net).getroot().iter("edge")}
    for i, (length, lanes, speed) in enumerate(EDGES):
        got = edges[f"e{i}"].findall("lane")
        assert len(got) == lanes
        assert float(got[0].get("length")) == pytest.approx(length, abs=0.1)
        assert float(got[0].get("speed")) == pytest.approx(speed)


def test_sumo_fills_the_bottleneck_from_the_inflows():
    r = sumo_multilane.sumo_open_road_throughput(EDGES, 625.0, 10.0, IDM, 0.5, 120, 20)
    assert r["vehicles"] > 20  # 2500 veh/h for 60 s, most still on the 985 m road
    for key in ("env_steps_per_s", "vehicle_steps_per_s", "cpu_vehicle_steps_per_s"):
        assert math.isfinite(r[key]) and r[key] > 0, key
