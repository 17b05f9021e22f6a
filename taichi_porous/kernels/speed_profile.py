"""Speed profiles of many candidates against time-slabbed forbidden vertices.

Each candidate c is a polyline of ``count[c]`` vertices at uniform arc spacing ``ds_c``
(``arc_step[c]``, m); vertex N_c = count[c] - 1 is the goal. Time nodes
``tau_0 = t_start < ... < tau_M = deadline`` (s) are shared by all candidates; step m runs from
tau_m to tau_{m+1} inside slab ``slab_of_step[m]``. A profile puts the flyer at vertex n_m at
tau_m (n_0 = 0) and moves it at constant speed within each step:

- ordinary step (n_{m+1} < N): ``v_min <= (n_{m+1} - n_m) ds / dt_m <= v_max`` (v_min = 0: hover);
- arrival step (n_{m+1} = N): only ``(N - n_m) ds <= v_max dt_m``. The flyer moves at
  ``v_arr = max(v_min, (N - n_m) ds / dt_m)``, i.e. the slowest admissible constant speed, so
  ``arrival_time = tau_m + (N - n_m) ds / v_arr`` (= tau_{m+1} unless v_min forces it earlier),
  and then stays at the goal;
- a step from n to n' in slab k needs vertices max(n-1, 0) .. min(n'+1, N) free in slab k (one
  extra vertex each side covers the segments next to the end points);
- hold=True: the goal vertex must also be free in every slab from the arrival slab to K-1.

Speed bounds are tested in vertex units with a tolerance of 1e-9 vertex (``_EPS``).

Search: one Taichi thread per candidate propagates the reachable set of vertices node by node,
bit-packed (one u32 word per 32 vertices per node, kept for backtracking: C (M+1) P / 8 bytes)
with its index span. A step costs O(span + v_max dt / ds) through a prefix sum of the current
set, never more than O(P). The earliest arrival step wins. Backtracking then takes, at each
node, the admissible predecessor closest to the uniform-progress index ``n' (tau_j - tau_0) /
(tau_{j+1} - tau_0)`` (ties: the smaller index), which keeps speeds even and is deterministic.
"""
from dataclasses import dataclass

import numpy as np
import taichi as ti

from .. import runtime

_EPS = 1e-9


@dataclass(frozen=True)
class SpeedProfiles:
    """Result for C candidates over M steps.

    feasible: (C,) bool; arrival_time: (C,) float64 s (NaN if infeasible);
    node_index: (C, M+1) int32 vertex index at each node, N_c after arrival, -1 if infeasible;
    arrival_step: (C,) int32 step that reaches the goal (-1 if infeasible);
    first_blocked: (C,) int32 first step after which no vertex is reachable (-1 if the set never
    emptied, e.g. a feasible candidate, or an infeasible one that ran out of time).
    """

    feasible: np.ndarray
    arrival_time: np.ndarray
    node_index: np.ndarray
    arrival_step: np.ndarray
    first_blocked: np.ndarray


@ti.func
def _bit(reach: ti.template(), c, m, n):
    return (reach[c, m, n >> 5] >> ti.u32(n & 31)) & ti.u32(1)


@ti.kernel
def _search(forb: ti.types.ndarray(dtype=ti.u8, ndim=3), cnt: ti.types.ndarray(dtype=ti.i32, ndim=1),
            amin: ti.types.ndarray(dtype=ti.i32, ndim=2), amax: ti.types.ndarray(dtype=ti.i32, ndim=2),
            slab: ti.types.ndarray(dtype=ti.i32, ndim=1), goal_ok: ti.types.ndarray(dtype=ti.u8, ndim=2),
            frac: ti.types.ndarray(dtype=ti.f32, ndim=1), reach: ti.types.ndarray(dtype=ti.u32, ndim=3),
            span: ti.types.ndarray(dtype=ti.i32, ndim=3), pre: ti.types.ndarray(dtype=ti.i32, ndim=2),
            node: ti.types.ndarray(dtype=ti.i32, ndim=2), arrive: ti.types.ndarray(dtype=ti.i32, ndim=1),
            blocked: ti.types.ndarray(dtype=ti.i32, ndim=1), n_cand: ti.i32, steps: ti.i32):
    """One thread per candidate. R_m is stored as bits of reach[c, m] valid on span[c, m] = [lo, hi]
    (bits outside the span are stale and never read); pre[c, i] = |R_m & [span_lo, i)|."""
    for c in range(n_cand):
        goal = cnt[c] - 1
        reach[c, 0, 0] = ti.u32(1)  # R_0 = {0}
        span[c, 0, 0] = 0
        span[c, 0, 1] = 0
        arrived = -1
        empty = -1
        m = 0
        while m < steps and arrived < 0 and empty < 0:
            k = slab[m]
            a = amin[c, m]
            b = amax[c, m]
            r0 = span[c, m, 0]
            r1 = span[c, m, 1]
            pre[c, r0] = 0
            for i in range(r0, r1 + 1):
                pre[c, i + 1] = pre[c, i] + ti.cast(_bit(reach, c, m, i), ti.i32)
            # Arrival from n in R_m: N - n <= b and vertices [n-1, N] free. Only a forbidden
            # vertex at or above max(r0, N - b) - 1 can matter, so the scan stops there.
            lo = ti.max(goal - b, r0)
            if goal_ok[c, k] != 0 and lo <= r1:
                i = goal
                while i >= ti.max(lo - 1, 0):
                    if forb[c, k, i] != 0:
                        lo = ti.max(lo, i + 2)
                        break
                    i -= 1
                if lo <= r1 and pre[c, r1 + 1] > pre[c, lo]:
                    arrived = m
            if arrived < 0:
                # Ordinary step: n' in R_{m+1} iff some n in R_m with n' - b <= n <= n' - a and
                # vertices [n-1, n'+1] free; with f the last forbidden vertex <= n'+1 that is
                # n >= f + 2. f only matters from r0 - 1 up, so it starts there.
                q0 = r0 + a
                q1 = ti.min(r1 + b, goal - 1)
                f = -1
                for i in range(ti.max(r0 - 1, 0), ti.min(q0, goal) + 1):
                    if forb[c, k, i] != 0:
                        f = i
                s0 = goal
                s1 = -1
                word = ti.u32(0)
                for n2 in range(q0, q1 + 1):
                    if forb[c, k, n2 + 1] != 0:
                        f = n2 + 1
                    lo2 = ti.max(n2 - b, r0)
                    if f >= 0:
                        lo2 = ti.max(lo2, f + 2)
                    hi2 = ti.min(n2 - a, r1)
                    if lo2 <= hi2 and pre[c, hi2 + 1] > pre[c, lo2]:
                        word |= ti.u32(1) << ti.u32(n2 & 31)
                        s0 = ti.min(s0, n2)
                        s1 = n2
                    if (n2 & 31) == 31 or n2 == q1:
                        reach[c, m + 1, n2 >> 5] = word
                        word = ti.u32(0)
                if s1 < 0:
                    empty = m
                span[c, m + 1, 0] = s0
                span[c, m + 1, 1] = s1
            m += 1
        arrive[c] = arrived
        blocked[c] = empty
        for j in range(steps + 1):
            node[c, j] = -1
        if arrived >= 0:
            for j in range(arrived + 1, steps + 1):
                node[c, j] = goal
            # Backtrack: the admissible predecessor closest to uniform progress.
            n2 = goal
            j = arrived
            while j >= 0:
                k = slab[j]
                hi = ti.min(n2 - amin[c, j], span[c, j, 1])
                if j == arrived:
                    hi = ti.min(goal - 1, span[c, j, 1])
                lo = ti.max(n2 - amax[c, j], span[c, j, 0])
                i = ti.min(n2 + 1, goal)
                while i >= ti.max(lo - 1, 0):
                    if forb[c, k, i] != 0:
                        lo = ti.max(lo, i + 2)
                        break
                    i -= 1
                target = ti.cast(n2, ti.f32) * frac[j]
                best = -1
                dist = ti.f32(3.0e38)
                for n in range(lo, hi + 1):
                    if _bit(reach, c, j, n) != 0:
                        d = ti.abs(ti.cast(n, ti.f32) - target)
                        if d < dist:
                            dist = d
                            best = n
                node[c, j] = best
                n2 = best
                j -= 1


class _Workspace:
    """Device buffers of the search, grown on demand and reused across calls."""

    def __init__(self) -> None:
        self.shape = (0, 0, 0)
        self.reach = None
        self.span = None
        self.pre = None

    def get(self, n_cand: int, nodes: int, verts: int):
        need = (n_cand, nodes, verts)
        if any(n > h for n, h in zip(need, self.shape)):
            self.shape = tuple(max(n, h) for n, h in zip(need, self.shape))
            c, m, p = self.shape
            self.reach = ti.ndarray(ti.u32, shape=(c, m, (p + 31) // 32))
            self.span = ti.ndarray(ti.i32, shape=(c, m, 2))
            self.pre = ti.ndarray(ti.i32, shape=(c, p + 1))
        return self.reach, self.span, self.pre


_workspace = _Workspace()


def _check(forbidden, count, arc_step, node_times, slab_of_step, v_min, v_max):
    forb = np.asarray(forbidden)
    if forb.ndim != 3 or forb.dtype != bool:
        raise ValueError(f"forbidden: expected a (C, K, P) bool array, got {forb.dtype} {forb.shape}")
    c, k, p = forb.shape
    cnt = np.ascontiguousarray(count, dtype=np.int32)
    if cnt.shape != (c,) or ((cnt < 2) | (cnt > p)).any():
        raise ValueError(f"count: expected shape ({c},) with entries in [2, {p}]")
    ds = np.asarray(arc_step, dtype=np.float64)
    if ds.shape != (c,) or not (np.isfinite(ds) & (ds > 0)).all():
        raise ValueError(f"arc_step: expected shape ({c},) of finite values > 0")
    tau = np.asarray(node_times, dtype=np.float64)
    if tau.ndim != 1 or tau.size < 2 or not np.isfinite(tau).all() or (np.diff(tau) <= 0).any():
        raise ValueError("node_times: expected (M+1,) finite, strictly increasing, M >= 1")
    slab = np.ascontiguousarray(slab_of_step, dtype=np.int32)
    if slab.shape != (tau.size - 1,) or ((slab < 0) | (slab >= k)).any():
        raise ValueError(f"slab_of_step: expected shape ({tau.size - 1},) with entries in [0, {k - 1}]")
    v_min = np.broadcast_to(np.asarray(v_min, dtype=np.float64), (c,))
    v_max = np.broadcast_to(np.asarray(v_max, dtype=np.float64), (c,))
    if not ((0.0 <= v_min) & (v_min <= v_max) & (v_max > 0) & np.isfinite(v_max)).all():
        raise ValueError(f"speeds: need 0 <= v_min <= v_max, v_max > 0 finite; got {v_min}, {v_max}")
    return forb, cnt, ds, tau, slab, v_min, v_max


def speed_profiles(forbidden, count, arc_step, node_times, slab_of_step, v_min, v_max,
                   hold: bool) -> SpeedProfiles:
    """Earliest-arrival lattice speed profile of every candidate (see the module docstring).

    forbidden: (C, K, P) bool, True where vertex v of candidate c is forbidden in slab k;
    count: (C,) int vertices used (>= 2); arc_step: (C,) vertex spacing (m);
    node_times: (M+1,) s; slab_of_step: (M,) int slab of each step; v_min, v_max: m/s, scalars or
    (C,) per candidate (vertex-index speeds, i.e. in units of arc_step per second x arc_step);
    hold: the flyer stays at its goal after arrival (goal must stay free to slab K-1).
    """
    forb, cnt, ds, tau, slab, v_min, v_max = _check(forbidden, count, arc_step, node_times, slab_of_step,
                                                    v_min, v_max)
    runtime.ensure()
    n_cand, n_slab, _ = forb.shape
    steps = tau.size - 1
    goal = cnt - 1
    dt = np.diff(tau)
    # Admissible vertex advance per ordinary step, in whole vertices.
    amin = np.ceil(v_min[:, None] * dt[None, :] / ds[:, None] - _EPS)
    amax = np.floor(v_max[:, None] * dt[None, :] / ds[:, None] + _EPS)
    amin = np.minimum(amin, (goal + 1)[:, None]).astype(np.int32)
    amax = np.minimum(amax, goal[:, None]).astype(np.int32)
    rows = np.arange(n_cand)
    if hold:
        goal_blocked = forb[rows, :, goal]  # (C, K)
        goal_ok = ~np.logical_or.accumulate(goal_blocked[:, ::-1], axis=1)[:, ::-1]
    else:
        goal_ok = np.ones((n_cand, n_slab), bool)
    frac = ((tau[:-1] - tau[0]) / (tau[1:] - tau[0])).astype(np.float32)

    reach, span, pre = _workspace.get(n_cand, steps + 1, forb.shape[2])
    node = np.empty((n_cand, steps + 1), np.int32)
    arrive = np.empty(n_cand, np.int32)
    blocked = np.empty(n_cand, np.int32)
    if n_cand:
        _search(np.ascontiguousarray(forb).view(np.uint8), cnt, np.ascontiguousarray(amin),
                np.ascontiguousarray(amax), slab, np.ascontiguousarray(goal_ok).view(np.uint8), frac,
                reach, span, pre, node, arrive, blocked, n_cand, steps)

    feasible = arrive >= 0
    arrival_time = np.full(n_cand, np.nan)
    if feasible.any():
        m = arrive[feasible]
        left = (goal[feasible] - node[feasible, m]) * ds[feasible]
        v_arr = np.maximum(v_min[feasible], left / dt[m])
        arrival_time[feasible] = np.minimum(tau[m] + left / v_arr, tau[m + 1])
    return SpeedProfiles(feasible, arrival_time, node, arrive, blocked)


def best(profiles: SpeedProfiles, lengths) -> int:
    """Index of the feasible candidate of least length, then earliest arrival (then lowest index); -1 if none."""
    lengths = np.asarray(lengths, dtype=np.float64)
    if lengths.shape != profiles.feasible.shape:
        raise ValueError(f"lengths: expected shape {profiles.feasible.shape}, got {lengths.shape}")
    idx = np.flatnonzero(profiles.feasible)
    if idx.size == 0:
        return -1
    order = np.lexsort((idx, profiles.arrival_time[idx], lengths[idx]))
    return int(idx[order[0]])


def _knots(node_times, node_index, arrival_time: float, arc_step: float):
    """Knots (t, s) of the piecewise-linear s(t) of one profile, and the goal vertex index."""
    tau = np.asarray(node_times, dtype=np.float64)
    nodes = np.asarray(node_index, dtype=np.int64)
    if nodes.shape != tau.shape or (nodes < 0).any():
        raise ValueError("node_index: expected the (M+1,) indices of a feasible profile")
    goal = int(nodes[-1])
    m_arr = int(np.argmax(nodes == goal)) - 1  # arrival step
    if m_arr < 0 or not (tau[m_arr] < arrival_time <= tau[m_arr + 1] + 1e-9 * max(1.0, abs(tau[-1]))):
        raise ValueError("arrival_time is not inside the arrival step of node_index")
    ds = float(arc_step)
    if not (np.isfinite(ds) and ds > 0):
        raise ValueError(f"arc_step must be finite and > 0, got {arc_step}")
    knot_t = np.append(tau[: m_arr + 1], arrival_time)
    knot_s = np.append(nodes[: m_arr + 1], goal) * ds
    return knot_t, knot_s, goal


def arc_at(arc_step: float, node_times, node_index, arrival_time: float, times) -> np.ndarray:
    """(T,) arc length s(t) (m) of one profile at ``times`` (T,) s: piecewise linear through
    (tau_m, n_m ds) up to the arrival step, then (arrival_time, goal ds), constant after; s(tau_0) = 0
    before tau_0."""
    knot_t, knot_s, _ = _knots(node_times, node_index, arrival_time, arc_step)
    return np.interp(np.asarray(times, dtype=np.float64), knot_t, knot_s)


def positions_at(vertices, arc_step: float, node_times, node_index, arrival_time: float, times) -> np.ndarray:
    """(T, 3) positions (m) of one profile at ``times`` (T,) s.

    vertices: (P, 3) polyline (NaN past the goal allowed); arc_step: its vertex spacing (m);
    node_index: (M+1,) int from ``SpeedProfiles.node_index[c]`` (goal = node_index[-1]);
    arrival_time: its arrival (s). s(t) as ``arc_at``; before tau_0 the result is NaN, from
    arrival on the goal vertex exactly.
    """
    verts = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    knot_t, knot_s, goal = _knots(node_times, node_index, arrival_time, arc_step)
    if verts.ndim != 2 or verts.shape[1] != 3 or verts.shape[0] <= goal:
        raise ValueError(f"vertices: expected (P, 3) with P > {goal}")
    u = np.interp(t, knot_t, knot_s) / float(arc_step)  # arc length s(t) in vertex units
    seg = np.clip(np.floor(u).astype(np.int64), 0, max(goal - 1, 0))
    w = (u - seg)[:, None]
    out = verts[seg] * (1.0 - w) + verts[np.minimum(seg + 1, goal)] * w
    out[t >= arrival_time] = verts[goal]
    out[t < knot_t[0]] = np.nan
    return out
