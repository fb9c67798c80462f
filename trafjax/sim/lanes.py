"""Lanes of a road: a road as a sequence of segments, and where each lane begins and ends.

A road is a sequence of ``Segment`` s, each with its length (m), its lanes and its speed limit
(m/s). Lanes are numbered across the whole road, lane 0 the rightmost; a segment holds the
contiguous lanes ``first_lane .. first_lane + num_lanes - 1``. A lane therefore begins where the
first segment holding it begins and ends where the last one ends: an on-ramp's acceleration lane
is a lane held by a few segments only, a lane drop (Flow's bottleneck, 4N -> 2N -> N lanes) is
lanes that the next segment no longer holds. ``road_from_segments`` turns the segments into the
traced ``RoadParams`` arrays: ``lane_start`` / ``lane_end`` (L,) and the speed-limit segments.

On a ring every lane runs the whole way round (its extent is not read). On an open road a lane
whose end lies before the road's exit is a *virtual obstacle*: a vehicle on it sees a stopped
leader at the lane's end (``lane_end_obstacle``), so that with no gap to leave it slows and waits
there; it never drives off the end of its lane.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from trafjax.sim.network import MAX_LANES, RoadParams
from trafjax.sim.state import FREE_GAP
from trafjax.validation import ValidationError, fail


@dataclasses.dataclass(frozen=True)
class Segment:
    """A stretch of road: ``length`` (m) holding lanes ``first_lane`` ..
    ``first_lane + num_lanes - 1`` at speed limit ``speed`` (m/s)."""

    length: float
    num_lanes: int
    speed: float
    first_lane: int = 0

    def __post_init__(self):
        if not (np.isfinite(self.length) and self.length > 0):
            raise fail("segment length", self.length, "a finite number > 0 (m)")
        if not (isinstance(self.num_lanes, int) and 1 <= self.num_lanes <= MAX_LANES):
            raise fail("segment num_lanes", self.num_lanes, f"an integer in [1, {MAX_LANES}] "
                       "(a road segment needs lanes)")
        if not (isinstance(self.first_lane, int) and self.first_lane >= 0):
            raise fail("segment first_lane", self.first_lane, "an integer >= 0")
        if not (np.isfinite(self.speed) and self.speed > 0):
            raise fail("segment speed", self.speed, "a finite number > 0 (m/s)")

    @property
    def lanes(self) -> range:
        return range(self.first_lane, self.first_lane + self.num_lanes)


def road_from_segments(segments: tuple[Segment, ...], **fields) -> tuple[int, RoadParams]:
    """(number of lanes L, ``RoadParams``) of the road made of ``segments`` in driving order.

    ``length`` is the sum of the segment lengths, one speed-limit segment per ``Segment``,
    ``lane_start`` / ``lane_end`` (L,) where each lane begins and ends (m); ``fields`` are the other
    ``RoadParams`` fields (inflow, ...); ``lane_change_from`` defaults to ``lane_start`` (a
    lane can be changed into and out of from where it begins). A lane that stops and begins
    again is refused.
    """
    if not segments:
        raise ValidationError("a road needs at least one segment")
    starts = np.concatenate([[0.0], np.cumsum([s.length for s in segments])])
    num_lanes = max(s.lanes.stop for s in segments)
    if num_lanes > MAX_LANES:
        raise fail("lanes", num_lanes, f"at most {MAX_LANES}")
    lane_start, lane_end = np.full(num_lanes, np.nan), np.full(num_lanes, np.nan)
    for i, seg in enumerate(segments):
        for lane in seg.lanes:
            if np.isnan(lane_start[lane]):
                lane_start[lane] = starts[i]
            elif lane_end[lane] != starts[i]:
                raise ValidationError(f"lane {lane} ends at {lane_end[lane]:g} m and begins "
                                      f"again at {starts[i]:g} m: a lane must be one stretch")
            lane_end[lane] = starts[i + 1]
    missing = [k for k in range(num_lanes) if np.isnan(lane_start[k])]
    if missing:
        raise ValidationError(f"lanes {missing} are held by no segment: number lanes "
                              "contiguously from 0 (the rightmost)")
    fields.setdefault("lane_change_from", lane_start)
    road = RoadParams(
        length=float(starts[-1]),
        limit_starts=jnp.asarray(starts[:-1], jnp.float32),
        limit_speeds=jnp.asarray([s.speed for s in segments], jnp.float32),
        lane_start=jnp.asarray(lane_start, jnp.float32),
        lane_end=jnp.asarray(lane_end, jnp.float32),
        **{**fields, "lane_change_from": jnp.asarray(fields["lane_change_from"], jnp.float32)},
    )
    return num_lanes, road


def ends_early(road: RoadParams):
    """(L,) bool: lanes that end before the road's exit (their end is an obstacle)."""
    return road.lane_end < road.length


def lane_open_at(road: RoadParams, lane, front, rear):
    """Whether a vehicle whose front is at ``front`` and rear at ``rear`` (m) fits inside
    ``lane`` (an int array; lanes outside [0, L) are never open). Shapes broadcast."""
    num_lanes = road.lane_start.shape[-1]
    k = jnp.clip(lane, 0, num_lanes - 1)
    inside = (road.lane_start[k] <= rear) & (front < road.lane_end[k])
    return (lane >= 0) & (lane < num_lanes) & inside


def distance_to_end(road: RoadParams, lane, x):
    """Distance (m) from ``x`` to the end of ``lane`` where that lane ends early, else
    ``FREE_GAP`` (the lane continues to the exit)."""
    k = jnp.clip(lane, 0, road.lane_start.shape[-1] - 1)
    return jnp.where(ends_early(road)[k], road.lane_end[k] - x, FREE_GAP)


def hops_to_longer(road: RoadParams):
    """(L,) int: lane changes from each lane to the nearest lane that runs further (L where
    none does: the lanes that reach the exit). In Flow's 4 -> 2 lane drop lanes 2 and 3 both end
    at 550 m, lane 2 is one change from lane 1 and lane 3 two, so a mandatory change from lane 3
    to lane 2 is progress although both end at the same place."""
    num_lanes = road.lane_end.shape[-1]
    k = jnp.arange(num_lanes)
    longer = road.lane_end[None, :] > road.lane_end[:, None]  # [k, j]: lane j runs further
    return jnp.min(jnp.where(longer, jnp.abs(k[None, :] - k[:, None]), num_lanes), axis=1)


def change_open_at(road: RoadParams, lane, x):
    """Whether a vehicle at ``x`` (m) may change into or out of ``lane`` (int array, clipped to
    [0, L)): x >= ``lane_change_from`` of that lane (a ramp joins the road only there)."""
    return x >= road.lane_change_from[jnp.clip(lane, 0, road.lane_start.shape[-1] - 1)]


def lane_end_obstacle(road: RoadParams, lane, x, gap, v_lead):
    """Gap (m) and leader speed (m/s) with the end of ``lane`` as a stopped leader where it is
    closer than the real one."""
    to_end = distance_to_end(road, lane, x)
    closer = to_end < gap
    return jnp.where(closer, to_end, gap), jnp.where(closer, 0.0, v_lead)
