"""What a person looks at: the top-down GIF (sim/animate.py), the per-lane time-space diagrams
(plot.lane_time_space_diagrams) and what ``python -m trafjax.simulate`` writes for them."""

import dataclasses

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.collections import PathCollection  # noqa: E402
from PIL import Image  # noqa: E402

from trafjax import simulate  # noqa: E402
from trafjax.sim import animate, plot  # noqa: E402
from trafjax.sim.state import AV, HUMAN  # noqa: E402
from trafjax.validation import ValidationError  # noqa: E402

# a 600 m road: lane 0 an on-ramp lane from 100 to 300 m, lanes 1-2 the whole way, lane 3 a
# lane that drops at 450 m
LAYOUT = plot.RoadLayout(np.array([100.0, 0.0, 0.0, 0.0]), np.array([300.0, 600.0, 600.0, 450.0]),
                         600.0)


def synthetic_trajectory(steps=30, dt=0.5):
    """Four vehicles at constant speeds 5-20 m/s, slot 3 an AV, slot 0 moving from lane 0 to 1
    half-way, slot 2 entering (inactive) for the first 10 steps."""
    time = dt * np.arange(1, steps + 1)
    speed = np.broadcast_to(np.array([5.0, 10.0, 15.0, 20.0]), (steps, 4)).copy()
    position = np.array([150.0, 20.0, 0.0, 40.0]) + time[:, None] * speed
    lane = np.broadcast_to(np.array([0, 1, 2, 3]), (steps, 4)).copy()
    lane[steps // 2:, 0] = 1
    active = np.ones((steps, 4), bool)
    active[:10, 2] = False
    kind = np.broadcast_to(np.array([HUMAN, HUMAN, HUMAN, AV]), (steps, 4)).copy()
    return {"time": time, "position": position, "speed": speed, "lane": lane,
            "active": active, "kind": kind}


def test_frame_indices_one_per_second_at_most_max_frames():
    np.testing.assert_array_equal(animate.frame_indices(100, 0.1), np.arange(0, 100, 10))
    np.testing.assert_array_equal(animate.frame_indices(7, 0.4), np.arange(0, 7, 2))  # 0.8 s
    long = animate.frame_indices(5000, 0.1, max_frames=300)  # stride ceil(5000 / 300) = 17
    assert len(long) == 295 and long[1] == 17
    assert len(animate.frame_indices(3, 1.0)) == 3


def test_vehicle_boxes_and_window():
    boxes = animate.vehicle_boxes(np.array([10.0, 30.0]), np.array([0, 2]), 5.0)
    np.testing.assert_allclose(boxes[0], [[5, -0.3], [10, -0.3], [10, 0.3], [5, 0.3]])
    np.testing.assert_allclose(boxes[1, :, 1], [1.7, 1.7, 2.3, 2.3])
    shown = animate.visible(np.array([99.0, 101.0, 204.0, 206.0, 150.0]),
                            np.array([True, True, True, True, False]), (100.0, 200.0), 5.0)
    np.testing.assert_array_equal(shown, [False, True, True, False, False])


def test_draw_road_bands_markings_and_lane_ends():
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    animate.draw_road(ax, LAYOUT, (200.0, 500.0))
    bands = sorted((p.get_x(), p.get_x() + p.get_width()) for p in ax.patches)
    assert bands == [(200.0, 300.0), (200.0, 450.0), (200.0, 500.0), (200.0, 500.0)]
    lines = [ln.get_xydata() for ln in ax.lines]
    ends = sorted(xy[0, 0] for xy in lines if xy[0, 0] == xy[1, 0])  # vertical: lane ends
    assert ends == [300.0, 450.0]
    markings = sorted((xy[0, 1], xy[0, 0], xy[1, 0]) for xy in lines if xy[0, 0] != xy[1, 0])
    assert markings == [(0.5, 200.0, 300.0), (1.5, 200.0, 500.0), (2.5, 200.0, 450.0)]
    assert {ln.get_linestyle() for ln in ax.lines if ln.get_color() == "white"} == {"--"}
    plt.close(fig)
    # the ramp (lane 0) joins at 250 m: a solid line up to there, dashed after
    fig, ax = plt.subplots()
    ramp = dataclasses.replace(LAYOUT, change_from=np.array([250.0, 0.0, 0.0, 0.0]))
    animate.draw_road(ax, ramp, (200.0, 500.0))
    first = sorted((ln.get_xydata()[0, 0], ln.get_xydata()[1, 0], ln.get_linestyle())
                   for ln in ax.lines if ln.get_xydata()[0, 1] == 0.5)
    assert first == [(200.0, 250.0, "-"), (250.0, 300.0, "--")]
    plt.close(fig)


def test_write_gif_has_one_frame_per_second(tmp_path):
    path = tmp_path / "road.gif"
    n = animate.write_gif(path, synthetic_trajectory(), LAYOUT, window=(0.0, 400.0), fps=5)
    assert n == 15  # 30 steps of 0.5 s, one frame per second
    with Image.open(path) as gif:
        assert gif.n_frames == 15
        assert gif.info["duration"] == 200  # ms, 5 frames per second
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left


def test_write_gif_refuses_bad_windows_and_rates(tmp_path):
    for window in ((300.0, 100.0), (0.0, 601.0), (-1.0, 10.0), (np.nan, 10.0), (5.0, 5.0)):
        with pytest.raises(ValidationError, match="--animate-window"):
            animate.write_gif(tmp_path / "x.gif", synthetic_trajectory(), LAYOUT, window=window)
    with pytest.raises(ValidationError, match="--animate-fps"):
        animate.check_fps(0)
    with pytest.raises(ValidationError, match=r"\.gif"):
        animate.check_path(tmp_path / "x.mp4")
    assert not list(tmp_path.iterdir())


def test_lane_time_space_diagrams_one_panel_per_lane():
    traj = synthetic_trajectory()
    fig = plot.lane_time_space_diagrams(traj["time"], traj["position"], traj["speed"],
                                        traj["active"], traj["lane"], LAYOUT,
                                        marked=traj["kind"] == AV)
    panels = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    assert len(panels) == 4 and len(fig.axes) == 5  # one per lane and one colour bar
    assert [ax.get_ylabel().split("\n")[0] for ax in panels] == ["lane 3", "lane 2", "lane 1",
                                                                 "lane 0"]
    assert len({ax.get_ylim() for ax in panels}) == 1 and len({ax.get_xlim() for ax in panels}) == 1
    for k, ax in zip((3, 2, 1, 0), panels, strict=True):
        dots = [c for c in ax.collections if isinstance(c, PathCollection)]
        in_lane = traj["active"] & (traj["lane"] == k)
        assert len(dots[0].get_offsets()) == in_lane.sum()  # every vehicle-step of the lane
        marked = len(dots[1].get_offsets()) if len(dots) > 1 else 0
        assert marked == (in_lane & (traj["kind"] == AV)).sum()
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_simulate_animates_a_ring_and_keeps_lanes(tmp_path, capsys):
    out, gif = tmp_path / "run", tmp_path / "figs" / "ring.gif"
    rc = simulate.main(["--scenario", "ring", "--steps", "50", "--out", str(out), "--json",
                        "--animate", str(gif), "--animate-window", "0", "200"])
    assert rc == 0
    with np.load(out / "trajectory.npz") as npz:
        assert npz["lane"].shape == npz["position"].shape == (50, 22)
        assert np.issubdtype(npz["lane"].dtype, np.integer) and not npz["lane"].any()
    with Image.open(gif) as image:
        assert image.n_frames == 5  # 50 steps of 0.1 s
    assert not (out / "timespace_lanes.png").exists()  # single-lane output as before


def test_simulate_multilane_ring_writes_the_lane_panels(tmp_path, capsys):
    out = tmp_path / "run"
    rc = simulate.main(["--scenario", "multilane_ring", "--vehicles", "12", "--length", "300",
                        "--steps", "20", "--out", str(out), "--json"])
    assert rc == 0
    assert (out / "timespace_lanes.png").stat().st_size > 0
    with np.load(out / "trajectory.npz") as npz:
        assert set(np.unique(npz["lane"])) == {0, 1, 2}


@pytest.mark.parametrize("args", [["--animate-window", "300", "100"],
                                  ["--animate-window", "0", "1e9"],
                                  ["--animate-fps", "0"],
                                  ["--animate-window", "0", "10", "--animate", "x.png"]])
def test_simulate_refuses_bad_animation_arguments(tmp_path, capsys, args):
    if "--animate" not in args:
        args = [*args, "--animate", str(tmp_path / "run.gif")]
    with pytest.raises(SystemExit) as exit_info:
        simulate.main(["--steps", "10", "--out", str(tmp_path / "run"), *args])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("python -m trafjax.simulate: error: --animate")
    assert not list(tmp_path.iterdir())  # refused before anything ran or was written
