"""Smoke tests of the SUMO reference of the merge (``benchmarks/sumo_merge.py``, skipped without
SUMO): with right of way no ramp vehicle gets into 2000 veh/h, with Flow's speed mode 1 they
merge and the main-road vehicle behind brakes; the recorded frames are on our merge's axis."""

import numpy as np
import pytest

pytest.importorskip("libsumo")
sumo_merge = pytest.importorskip("sumo_merge")  # benchmarks/ is on pytest's pythonpath


def test_right_of_way_keeps_the_ramp_waiting():
    r = sumo_merge.merge_episode("sumo", None, warmup_s=60.0, measure_s=120.0)
    assert r["merges"] == 0 and r["entry_speed"] is None
    assert 1500.0 < r["throughput"] < 2300.0 and r["collisions"] == 0


def test_speed_mode_one_merges_and_records_frames():
    r = sumo_merge.merge_episode("flow-way", 1, warmup_s=60.0, measure_s=120.0, record=True)
    assert r["merges"] >= 2 and r["entry_speed"][0] > 5.0  # they drive in, no stop
    assert r["follower_min_accel"][0] < -1.0 and r["follower_speed_drop"][0] > 0.0
    f = r["frames"]
    assert f["time"].shape == (120,) and f["position"].shape == f["lane"].shape
    x, lane, act = f["position"][f["active"]], f["lane"][f["active"]], f["active"]
    assert np.all((x >= 0.0) & (x <= 710.0)) and set(np.unique(lane)) <= {0, 1}
    assert np.all(x[lane == 0] >= sumo_merge.RAMP_START) and act.sum(axis=1).max() > 10
