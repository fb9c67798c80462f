"""Reference equivalence: the JAX open-road step against an independent plain NumPy loop.

The NumPy step below is written from the documented semantics (``step.Simulator.step``,
``network.speed_limit_ahead``, ``network.find_leaders``, ``step.apply_outflow``,
``step.apply_inflow``), one vehicle at a time, in float64, with no jax:

1. every active vehicle's IDM acceleration from its current leader, gap and leader speed, with
   the desired speed capped by the speed limit ahead (no noise), then capped by the safe
   velocity gap/dt + (v_lead - v)/2 on the gap less the 1 cm rounding margin (stop if negative);
2. ballistic integration with a >= -v/dt;
3. outflow: a vehicle whose front passed the end of the road leaves and frees its slot;
4. inflow: the credit grows by rate/3600 dt; one vehicle enters at x = 0 into the next free slot
   (slots are used in decreasing order, cyclically) if the credit is >= 1, that slot is free and
   the previously inserted vehicle is at least insert_min_gap + insert_headway v_in ahead;
5. leaders: the leader of slot i is slot i + 1 (cyclic) when both are active and it is ahead,
   otherwise the road is free (gap FREE_GAP, leader speed = own speed).
"""

import math

import jax
import numpy as np

from trafjax.sim import scenarios
from trafjax.sim.step import HUMAN_FAILSAFE_MARGIN

FREE_GAP = 1e4  # m
MIN_GAP = 1e-3  # m


class NumpyOpenRoad:
    """Single-lane open road with inflow; all vehicles human IDM drivers, float64."""

    def __init__(self, params, num_slots):
        road, h = params.road, params.human
        self.n = num_slots
        self.dt = float(params.dt)
        self.length = float(road.length)
        self.starts = [float(s) for s in np.asarray(road.limit_starts)]
        self.limits = [float(v) for v in np.asarray(road.limit_speeds)]
        self.limit_decel = float(params.limit_decel)
        self.rate = float(road.inflow_rate)
        self.v_in = float(road.inflow_speed)
        self.min_entry_gap = float(road.insert_min_gap) + float(road.insert_headway) * self.v_in
        self.idm = {k: float(getattr(h, k)) for k in ("v0", "T", "a", "b", "delta", "s0")}
        self.veh_length = scenarios.VEHICLE_LENGTH
        self.x = [0.0] * num_slots
        self.v = [0.0] * num_slots
        self.active = [False] * num_slots
        self.credit = 0.0
        self.insert_slot = num_slots - 1  # empty road: the first vehicle takes the last slot
        self.num_inserted = 0
        self.num_exited = 0
        self.gap, self.v_lead = self._leaders()

    def _speed_limit(self, x):
        current = self.limits[0]
        for s, v in zip(self.starts, self.limits, strict=True):
            if x >= s:
                current = v
        for s, v in zip(self.starts, self.limits, strict=True):
            if s > x:
                current = min(current, math.sqrt(v * v + 2.0 * self.limit_decel * (s - x)))
        return current

    def _idm(self, v, v_lead, gap, v0):
        p = self.idm
        h = max(gap, MIN_GAP)
        dyn = v * p["T"] + v * (v - v_lead) / (2.0 * math.sqrt(p["a"] * p["b"]))
        s_star = p["s0"] + max(0.0, dyn)
        return p["a"] * (1.0 - (v / v0) ** p["delta"] - (s_star / h) ** 2)

    def _leaders(self):
        gaps, v_leads = [], []
        for i in range(self.n):
            j = (i + 1) % self.n
            if self.active[i] and self.active[j] and self.x[j] > self.x[i]:
                gaps.append(self.x[j] - self.veh_length - self.x[i])
                v_leads.append(self.v[j])
            else:
                gaps.append(FREE_GAP)
                v_leads.append(self.v[i])
        return gaps, v_leads

    def _safe(self, a, v, v_lead, gap):
        """The safe-velocity cap: v + a dt <= gap/dt + (v_lead - v)/2, stopping when even
        v = 0 is above it."""
        v_safe = gap / self.dt + 0.5 * (v_lead - v)
        if v + a * self.dt <= v_safe:
            return a
        return (v_safe - v) / self.dt if v_safe > 0 else -v / self.dt

    def step(self):
        dt = self.dt
        # 1-2. accelerations and ballistic integration
        for i in range(self.n):
            if not self.active[i]:
                continue
            v0 = min(self.idm["v0"], self._speed_limit(self.x[i]))
            a = self._idm(self.v[i], self.v_lead[i], self.gap[i], v0)
            a = self._safe(a, self.v[i], self.v_lead[i], self.gap[i] - HUMAN_FAILSAFE_MARGIN)
            a = max(a, -self.v[i] / dt)
            self.x[i] += self.v[i] * dt + 0.5 * a * dt * dt
            self.v[i] = max(self.v[i] + a * dt, 0.0)
        # 3. outflow
        for i in range(self.n):
            if self.active[i] and self.x[i] > self.length:
                self.active[i] = False
                self.v[i] = 0.0
                self.num_exited += 1
        # 4. inflow
        self.credit += self.rate / 3600.0 * dt
        slot = self.insert_slot
        tail = (slot + 1) % self.n
        room = (not self.active[tail]) or (
            self.x[tail] - self.veh_length >= self.min_entry_gap
        )
        if self.credit >= 1.0 and not self.active[slot] and room:
            self.x[slot], self.v[slot], self.active[slot] = 0.0, self.v_in, True
            self.credit -= 1.0
            self.num_inserted += 1
            self.insert_slot = (slot - 1) % self.n
        # 5. leaders for the next step
        self.gap, self.v_lead = self._leaders()


def test_jax_open_road_matches_numpy_reference():
    num_slots, steps = 60, 450
    scenario, params = scenarios.open_road(num_slots=num_slots, noise=0.0, av_controller="human")
    state = scenario.init(params)
    assert int(state.active.sum()) == 0

    def body(s, key):
        s = scenario.sim.step(params, s, key)
        return s, (s.position, s.speed, s.active, s.num_inserted, s.num_exited)

    keys = jax.random.split(jax.random.PRNGKey(0), steps)
    _, (pos, speed, active, inserted, exited) = jax.jit(lambda s: jax.lax.scan(body, s, keys))(
        state
    )
    pos, speed, active = np.asarray(pos), np.asarray(speed), np.asarray(active)
    inserted, exited = np.asarray(inserted), np.asarray(exited)

    ref = NumpyOpenRoad(params, num_slots)
    for t in range(steps):
        ref.step()
        ref_active = np.asarray(ref.active)
        np.testing.assert_array_equal(active[t], ref_active, err_msg=f"active, step {t}")
        assert inserted[t] == ref.num_inserted, t
        assert exited[t] == ref.num_exited, t
        # float32 positions up to 2800 m (ulp 2.4e-4 m) drift from float64: measured <= 0.01 m
        np.testing.assert_allclose(pos[t][ref_active], np.asarray(ref.x)[ref_active],
                                   rtol=1e-4, atol=5e-2, err_msg=f"position, step {t}")
        np.testing.assert_allclose(speed[t], np.asarray(ref.v), rtol=1e-3, atol=1e-2,
                                   err_msg=f"speed, step {t}")

    # the comparison covered the interesting regimes: the slots filled up, vehicles queued at
    # the 6 m/s segment and left at the end, and the inflow was held back for lack of slots
    assert ref.num_inserted > num_slots
    assert ref.num_exited > 0
    assert active.sum(axis=1).max() == num_slots
    assert ref.credit > 1.0
    assert speed[-1][active[-1]].min() < 8.0
