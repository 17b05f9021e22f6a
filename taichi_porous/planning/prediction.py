"""Prediction sets over time slabs (DESIGN section 4, "Prediction set").

For a candidate of length L flown from t0 (s) with deadline T (s) at speeds in [v_min, v_max], the
arc lengths the UAV can occupy at time t are ``lo(t) = max(v_min (t - t0), L - v_max (T - t))`` to
``hi(t) = min(v_max (t - t0), L)``, clipped to [0, L]. Both grow with t, so over slab
[t_k, t_k+1] it stays within [lo(t_k), hi(t_k+1)]. The agent's prediction set for slab k is the
union of those arcs over its family, dilated: the occupancy kernel marks it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .paths import Family


@dataclass(frozen=True)
class Slabs:
    """Global time slabs: edges (K+1,) seconds from 0; every edge is a multiple of the time step."""

    edges: np.ndarray

    @property
    def count(self) -> int:
        return len(self.edges) - 1

    @property
    def duration(self) -> float:
        return float(self.edges[1] - self.edges[0])

    @staticmethod
    def cover(horizon: float, time_step: float, target_count: int = 64, align: float | None = None) -> "Slabs":
        """About ``target_count`` slabs of a whole number of time steps; with ``align`` (s, e.g. the
        update interval) the slab duration divides it, so updates fall on slab edges."""
        steps = max(1, int(np.ceil(horizon / target_count / time_step - 1e-9)))
        if align:
            per = max(1, int(round(align / time_step)))
            divisors = [d for d in range(1, per + 1) if per % d == 0]
            steps = min(divisors, key=lambda d: (abs(d - steps), -d))
        dt = steps * time_step
        k = int(np.ceil(horizon / dt - 1e-9))
        return Slabs(np.arange(k + 1) * dt)

    def index(self, t: float) -> int:
        """Slab containing time t (the last one for t at or past the end)."""
        return int(self.indices(np.asarray(t, float)))

    def indices(self, t: np.ndarray) -> np.ndarray:
        """``index`` of every time in ``t`` (any shape), int32."""
        return np.clip(np.searchsorted(self.edges, t, side="right") - 1, 0, self.count - 1).astype(np.int32)

    def nodes(self, t0: float, deadline: float):
        """Time nodes for a speed profile from t0 to the deadline: t0, the edges strictly between,
        the deadline; and the slab of each step. Returns (node_times (M+1,), slab_of_step (M,))."""
        inner = self.edges[(self.edges > t0 + 1e-9) & (self.edges < deadline - 1e-9)]
        times = np.concatenate([[t0], inner, [deadline]])
        return times, self.indices(0.5 * (times[:-1] + times[1:]))


FINE_SLAB_BYTES = 64 << 20  # count grid (int16) + scratch (uint8) allowed for time-step slabs
UPDATE_SLAB_BYTES = 512 << 20  # the same, for the short slabs of decentralized planning with updates
UPDATE_SLAB_SWEEP = 3.0  # with updates, a slab lasts at most this many separations at v_max


def slab_target(scenario, slab_count: int | None, method: str = "decentralized",
                update_interval: float | None = None) -> int:
    """Target number of slabs: ``slab_count`` when given; else 64, or more in two cases while the
    count grid and scratch stay under a budget. The planners that know the others' trajectories
    (centralized, sequential) get one slab per time step (``FINE_SLAB_BYTES``): a slab's union is
    conservative by v_max x its duration, which known trajectories need not pay. Decentralized
    planning with updates gets slabs of at most ``UPDATE_SLAB_SWEEP`` separations at the fastest
    v_max (``UPDATE_SLAB_BYTES``): an agent that holds its trajectory at an update has its slab
    sweep for a set, and one longer than that covers the agents near it (measured on the scale
    bench city: 6 s slabs, 90 m sweeps, stopped 300 agents at t = 120 s; 2 s ones planned the
    whole flight). Otherwise prediction sets are wide anyway and pay in vertices (the arc step
    shrinks with the slab)."""
    if slab_count:
        return int(slab_count)
    budget = 3 * scenario.grid.cells
    if method in ("centralized", "sequential"):
        steps = int(np.ceil(scenario.horizon / scenario.time_step - 1e-9))
        return int(max(64, min(steps, FINE_SLAB_BYTES // budget)))
    if update_interval and scenario.separation > 0:
        longest = UPDATE_SLAB_SWEEP * scenario.separation / max(a.v_max for a in scenario.agents)
        wanted = int(np.ceil(scenario.horizon / max(longest, scenario.time_step) - 1e-9))
        return int(max(64, min(wanted, UPDATE_SLAB_BYTES // budget)))
    return 64


def plan_slabs(scenario, slab_count: int | None, method: str, update_interval: float | None) -> Slabs:
    """The slabs a planner of ``method`` uses on ``scenario`` (``slab_target``, aligned to the updates)."""
    target = slab_target(scenario, slab_count, method, update_interval)
    return Slabs.cover(scenario.horizon, scenario.time_step, target, update_interval)


def epoch_times(scenario, update_interval) -> tuple[float | None, list]:
    """(update interval rounded to the time step (s), or None without updates; the planning
    epochs' start times (s), from 0): every update, and every event, which is an information
    update for everyone (every agent replans from its state then)."""
    step, horizon = scenario.time_step, scenario.horizon
    interval = max(step, round(update_interval / step) * step) if update_interval else None
    regular = list(np.arange(0.0, horizon, interval)) if interval else [0.0]
    event_times = sorted({round(ev.at / step) * step for ev in scenario.events if ev.at < horizon})
    return interval, sorted({round(t, 9) for t in regular + event_times})


def windows(family: Family, slabs: Slabs, t0: float, deadline: float, v_min: float, v_max: float,
            after_arrival: str = "hold", present_from: float | None = None) -> np.ndarray:
    """(C, K, 2) float32 arc windows [lo, hi] per candidate and slab; lo > hi marks an empty window
    (before t0, or after the deadline for a UAV that leaves on arrival). With ``present_from`` the
    UAV is already in the airspace from then and waits at arc 0 until t0."""
    L = family.length[:, None]
    ta = np.maximum(slabs.edges[:-1], t0)[None, :]
    tb = np.maximum(slabs.edges[1:], t0)[None, :]
    lo = np.clip(np.maximum(v_min * (ta - t0), L - v_max * (deadline - ta)), 0, L)
    hi = np.clip(np.minimum(v_max * (tb - t0), L), 0, L)
    empty = (slabs.edges[1:] <= t0)[None, :].repeat(len(L), 0)
    if present_from is not None:  # waiting at arc 0 from present_from to t0
        empty &= (slabs.edges[1:] <= present_from)[None, :]
    if after_arrival == "remove":
        empty |= (slabs.edges[:-1] >= deadline)[None, :]
    lo = np.where(empty, 1.0, lo)
    hi = np.where(empty, 0.0, hi)
    return np.stack([lo, hi], axis=-1).astype(np.float32)


def mark_radius(separation: float, arc_step: float, v_max: float, omega_max: float, time_step: float) -> float:
    """Dilation radius (m) of every prediction set so that a UAV centre in an unmarked cell is at
    least ``separation`` from the set, for continuous motion: vertex spacing on both sides
    (arc_step/2 each) and the chord sagitta of linear motion between samples on both sides
    (curvature <= omega_max / v_max over a chord <= v_max time_step: v_max omega dt^2 / 8, doubled
    for safety)."""
    sagitta = v_max * omega_max * time_step**2 / 8.0
    return float(separation + arc_step + 4.0 * sagitta)
