"""Multi-lane open-road scenarios: the I-210-like highway (Ch. 5), the open merge (Ch. 7) and
Flow's lane-drop bottleneck (Ch. 3.3).

Each builder returns ``(Scenario, SimParams)`` like those of ``trafjax.sim.scenarios``, on an
empty road fed by per-lane inflows (``trafjax.sim.inflow``), vehicles changing lanes by MOBIL
and making mandatory changes where their lane ends (``trafjax.sim.lane_change``):

    scenario, params = i210(inflow_per_lane=2050.0, av_fraction=0.05)
    state = scenario.init(params)
    state = scenario.sim.step(params, state, key)

Lanes are numbered from 0, the rightmost. Numbers: ``docs/results.md`` ("Multi-lane open
roads") and the dissertation's scenario tables.
"""

from __future__ import annotations

import numpy as np

from trafjax.sim.junction import ACCEPTANCE, JunctionParams
from trafjax.sim.lane_change import LaneChangeParams, decision_capacity
from trafjax.sim.lanes import Segment, road_from_segments
from trafjax.sim.network import Network
from trafjax.sim.scenarios import Scenario, checked, default_human
from trafjax.sim.step import SimParams, Simulator
from trafjax.validation import fail

JAM_SPACING = 7.0
"""Metres of lane a stopped vehicle takes: its 5 m length and IDM's 2 m minimum gap."""


def jam_capacity(segments: tuple[Segment, ...], spacing: float = JAM_SPACING) -> int:
    """Vehicles the road of ``segments`` holds at standstill, ``spacing`` m each (the lane
    length summed over lanes / spacing, rounded up): enough slots that the road can never
    refuse a vehicle for want of one."""
    lane_metres = sum(s.length * s.num_lanes for s in segments)
    return int(np.ceil(lane_metres / spacing))


def change_zone_capacity(road, spacing: float = JAM_SPACING) -> int:
    """How many vehicles stand where a lane change is open on the (concrete) ``road`` at jam
    density: per lane, the stretches that it shares with each lane beside it, both open to
    changes there (``lanes.change_open_at``), summed, at ``spacing`` m a vehicle (rounded up,
    plus one). Not a hard bound (vehicles braking hard can stand closer than ``spacing``): a
    step with more eligible slots than the capacity evaluates every slot instead
    (``lane_change.change_lanes``), with the same result."""
    start = np.maximum(np.asarray(road.lane_start), np.asarray(road.lane_change_from))
    end = np.asarray(road.lane_end)
    metres = sum(max(0.0, min(end[k], end[j]) - max(start[k], start[j]))
                 for k in range(len(end)) for j in (k - 1, k + 1) if 0 <= j < len(end))
    return int(np.ceil(metres / spacing)) + 1


def open_multilane(segments: tuple[Segment, ...], inflow_rate, inflow_speed, *,
                   num_slots: int, av_fraction: float = 0.0, lane_change_from=None,
                   dt: float, noise: float, human_model: str = "idm", human: dict | None = None,
                   lane_change: dict | None = None, **sim_options):
    """An empty multi-lane open road made of ``segments`` with ``num_slots`` vehicle slots.

    ``inflow_rate`` (veh/h) and ``inflow_speed`` (m/s): per lane (L,) or one number for all,
    each lane fed at its start; ``av_fraction`` of the inserted vehicles are AVs (every k-th),
    driven by ``sim_options["av_controller"]`` (default ``external`` when there are AVs) and
    keeping their lane. ``lane_change_from`` (L,) m: where each lane opens to changes (default:
    its start). ``human`` / ``lane_change`` override fields of the human-model and
    ``LaneChangeParams`` defaults; the other ``sim_options`` go to ``Simulator``
    (``merge_courtesy`` defaults to whether some lane ends before the exit;
    ``lane_change_capacity`` to the most decisions due in one step of ``dt``,
    ``lane_change.decision_capacity``, or to ``change_zone_capacity`` where fewer vehicles fit
    where changes are open (an on-ramp): the same results, less work).
    """
    fields = {} if lane_change_from is None else {"lane_change_from": lane_change_from}
    lanes_held = max((s.lanes.stop for s in segments), default=0)
    num_lanes, road = road_from_segments(
        segments, inflow_rate=_per_lane(inflow_rate, lanes_held),
        inflow_speed=_per_lane(inflow_speed, lanes_held), inflow_av_fraction=av_fraction,
        **fields)
    if num_lanes < 2:
        raise fail("lanes", num_lanes, ">= 2 (a single-lane road is scenarios.open_road)")
    sim_options.setdefault("av_controller", "external" if av_fraction > 0 else "human")
    sim_options.setdefault("merge_courtesy", bool(np.any(np.asarray(road.lane_end) < road.length)))
    lane_change_params = LaneChangeParams(**(lane_change or {}))
    sim_options.setdefault("lane_change_capacity", min(decision_capacity(
        num_slots, dt, float(lane_change_params.decision_period)), change_zone_capacity(road)))
    sim = Simulator(Network("open", num_slots, num_lanes=num_lanes), human_model=human_model,
                    **sim_options)
    params = SimParams(dt=dt, road=road, human=default_human(human_model, **(human or {})),
                       noise=noise, lane_change=lane_change_params)
    return checked(Scenario(sim, num_initial=0), params)


def _per_lane(value, num_lanes: int):
    """A per-lane value as a float32 array (L,): a number for every lane, or one per lane (a
    sequence of another length is refused by ``Scenario.check_params``)."""
    return np.full(num_lanes, value, np.float32) if np.ndim(value) == 0 else np.asarray(
        value, np.float32)


def i210(num_lanes: int = 5, length: float = 2400.0, *, inflow_per_lane=2050.0,
         inflow_speed: float = 25.5, av_fraction: float = 0.0, slow_speed: float = 6.0,
         slow_length: float = 100.0, speed: float = 29.06, dt: float = 0.4, noise: float = 0.3,
         num_slots: int = 1200, human_model: str = "idm", human: dict | None = None,
         **options):
    """The I-210-like highway of Ch. 5: ``num_lanes`` lanes of ``length`` m at ``speed`` m/s
    whose last ``slow_length`` m are limited to ``slow_speed`` (5-7 m/s in the thesis), fed
    ``inflow_per_lane`` veh/h per lane (a number or (L,); the thesis draws 1900-2300) at
    ``inflow_speed`` (Flow's 25.5 m/s), dt 0.4 s, IDM a 1.3, b 2.0, noise 0.3. Humans change
    lanes by MOBIL; an ``av_fraction`` of the inserted vehicles (every k-th) are AVs that keep
    their lane. The slow section's capacity (about 1660 veh/h/lane at 6 m/s) is below the
    inflow, so a queue with stop-and-go waves grows upstream of it; ``num_slots`` (1200) hold
    the road once the queue fills it, and vehicles that cannot enter wait (``EntryQueue``).
    ``options``: ``lane_change`` overrides, ``Simulator`` options (``av_controller``, ...).
    """
    if not (np.isfinite(slow_length) and 0.0 < slow_length < length):
        raise fail("slow_length", slow_length, f"in (0, length = {length:g}) m")
    if not (isinstance(num_lanes, int) and num_lanes >= 2):
        raise fail("num_lanes", num_lanes, "an integer >= 2 (one lane: scenarios.open_road)")
    human = {"a": 1.3, "b": 2.0, **(human or {})} if human_model == "idm" else human
    segments = (Segment(length - slow_length, num_lanes, speed),
                Segment(slow_length, num_lanes, slow_speed))
    return open_multilane(segments, inflow_per_lane, inflow_speed, num_slots=num_slots,
                          av_fraction=av_fraction, dt=dt, noise=noise, human_model=human_model,
                          human=human, **options)


def merge(*, main_inflow: float = 2000.0, ramp_inflow: float = 100.0,
          main_speed_in: float = 10.0, ramp_speed_in: float = 7.5, av_fraction: float = 0.0,
          pre_merge: float = 600.0, post_merge: float = 100.0, ramp_length: float = 200.0,
          join_length: float = 50.0, speed: float = 30.0, dt: float = 0.2, noise: float = 0.2,
          num_slots: int | None = None, merge_model: str = "lane_change",
          junction: dict | None = None, **options):
    """The open merge of Ch. 7 (Flow's merge): a single-lane main road (lane 1) of
    ``pre_merge`` (100 + 500) + ``post_merge`` (100) m at ``speed`` m/s, and an on-ramp (lane 0)
    of ``ramp_length`` m that runs beside it up to the junction at ``pre_merge``, closed to lane
    changes until there (``lane_change_from``), then ``join_length`` m where its vehicles must
    change into the main lane (mandatory, urgency towards the end; with no gap they stop at
    its end and wait). Inflows: ``main_inflow`` veh/h entering at ``main_speed_in`` (Flow: 2000
    at 10 m/s) and ``ramp_inflow`` at ``ramp_speed_in`` (100 at 7.5 m/s); dt 0.2 s; Flow's IDM
    (a 1, b 1.5, T 1, v0 30) with noise 0.2. ``av_fraction`` counts over all inserted vehicles.
    ``merge_model``: ``lane_change`` (the above), or a priority junction at ``pre_merge``
    (``sim.junction``: ramp vehicles wait at a stop line there unless accepted, then enter the
    main lane at their own speed; no lane changes) with ``sim.junction.ACCEPTANCE``'s
    ``yield`` (SUMO's right of way) or ``forced`` (Flow's merge, whose drivers ignore right of
    way); ``junction`` overrides fields of ``JunctionParams``. ``num_slots`` defaults to the
    road's jam capacity (``jam_capacity``: 136 vehicles on the default 950 m of lane).
    """
    if merge_model not in MERGE_MODELS:
        raise fail("merge_model", merge_model, f"one of {list(MERGE_MODELS)}")
    if not (np.isfinite(join_length) and 0.0 < join_length < post_merge):
        raise fail("join_length", join_length, f"in (0, post_merge = {post_merge:g}) m")
    if not (np.isfinite(ramp_length) and 0.0 < ramp_length < pre_merge):
        raise fail("ramp_length", ramp_length, f"in (0, pre_merge = {pre_merge:g}) m")
    segments = (Segment(pre_merge - ramp_length, 1, speed, first_lane=1),
                Segment(ramp_length, 2, speed),
                Segment(join_length, 2, speed),
                Segment(post_merge - join_length, 1, speed, first_lane=1))
    if merge_model != "lane_change":
        options = {"junction": (0, 1), "lane_changes": False, **options}
        junction = {**ACCEPTANCE[merge_model], **(junction or {})}
    scenario, params = open_multilane(
        segments, (ramp_inflow, main_inflow), (ramp_speed_in, main_speed_in),
        num_slots=num_slots or jam_capacity(segments), av_fraction=av_fraction,
        lane_change_from=(pre_merge, 0.0), dt=dt, noise=noise, **options)
    return checked(scenario, params.replace(junction=JunctionParams(**(junction or {}))))


MERGE_MODELS = ("lane_change", *ACCEPTANCE)
"""How ramp vehicles join the main road in ``merge``: MOBIL's mandatory change into a safe gap
along the join zone, or a priority junction at its start (``sim.junction``) where they yield
(SUMO's right of way) or force their way in (Flow's merge)."""


BOTTLENECK_EDGES = ((100.0, 4), (310.0, 4), (140.0, 4), (280.0, 2), (155.0, 1))
"""Flow's bottleneck: (length m, lanes per unit of the scaling factor N) of each edge."""


def bottleneck(scale: int = 1, *, inflow: float | None = None, inflow_speed: float = 10.0,
               av_fraction: float = 0.0, speed: float = 23.0, dt: float = 0.5,
               noise: float = 0.2, num_slots: int | None = None, **options):
    """Flow's bottleneck with scaling factor N = ``scale``: 100 / 310 / 140 / 280 / 155 m
    with 4N / 4N / 4N / 2N / N lanes at ``speed`` (23 m/s), so lanes 2N .. 4N-1 end at 550 m
    and N .. 2N-1 at 830 m (their vehicles make mandatory changes towards lane 0). ``inflow``:
    the total (default 2500 N veh/h, Table 3.1's; other descriptions say 1900 / 3800), split
    evenly over the 4N lanes, entering at ``inflow_speed`` (Flow's 10 m/s); dt 0.5 s, IDM with
    Flow's defaults and noise 0.2. ``num_slots`` defaults to 400 N (the road holds about 416 N
    vehicles at jam density, 7 m each).
    """
    if not (isinstance(scale, int) and 1 <= scale <= 4):
        raise fail("scale", scale, "an integer in [1, 4] (at most 16 lanes)")
    total = 2500.0 * scale if inflow is None else inflow
    segments = tuple(Segment(length, lanes * scale, speed) for length, lanes in BOTTLENECK_EDGES)
    rate = np.full(4 * scale, total / (4 * scale))
    return open_multilane(segments, rate, inflow_speed, num_slots=num_slots or 400 * scale,
                          av_fraction=av_fraction, dt=dt, noise=noise, **options)


SCENARIOS = {"i210": i210, "merge": merge, "bottleneck": bottleneck}
"""Name -> builder of the multi-lane open-road scenarios (``python -m trafjax.simulate``)."""
