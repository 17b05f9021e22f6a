"""Prediction sets contain every trajectory an agent can fly (DESIGN section 4), and more: every
point within ``separation`` of it, so another UAV centre outside the set is provably separated."""
import numpy as np
from hypothesis import given, settings, strategies as st

from taichi_porous import runtime
from taichi_porous.grid import Grid
from taichi_porous.kernels.occupancy import Occupancy
from taichi_porous.planning import paths
from taichi_porous.planning.prediction import Slabs, mark_radius, windows

runtime.init("cpu")
GRID = Grid.from_bounds([0, 0, 0], [4, 4, 0], cells=[40, 40, 1])
SEP = 0.25
SLABS = Slabs.cover(24.0, 0.1, 16)
OCC = Occupancy(GRID, SLABS.count)  # one instance: kernels compile once


def _family(rng, count):
    starts = np.array([0.5, 0.5, 0.0])
    goal = np.array([3.5, 3.2, 0.0])
    k = 12
    t = np.linspace(0, 1, k)[None, :, None]
    mid = rng.uniform(0.5, 3.5, (count, 1, 3)) * np.array([1, 1, 0])
    curve = (1 - t) ** 2 * starts + 2 * t * (1 - t) * mid + t**2 * goal
    v = paths.resample(curve, 80)
    for _ in range(3):
        v = paths.resample(v, 80)
    length = np.nanmax(paths.arc_lengths(v), axis=1)
    return paths.Family(v, length / 79, length, np.zeros(count, int))


def _profile(rng, L, t0, T, v_min, v_max, dt):
    """A random admissible s(t) sampled every dt: speeds in [v_min, v_max], arrival by T."""
    n = int(np.ceil((T - t0) / dt)) + 1
    base = rng.uniform(v_min, v_max, n)
    for lam in np.linspace(0, 1, 41):
        v = base + lam * (v_max - base)
        s = np.concatenate([[0], np.cumsum(v * dt)])
        i = int(np.searchsorted(s, L))
        if i < len(s) and (i - 1) * dt + (L - s[i - 1]) / v[i - 1] <= T - t0 + 1e-9:
            return t0 + np.arange(len(s)) * dt, np.minimum(s, L)
    raise AssertionError("unreachable: the candidate is feasible at v_max")


def _point_at(vertices, arc_step, s):
    x = s / arc_step
    i = np.clip(np.floor(x).astype(int), 0, len(vertices) - 2)
    w = (x - i)[:, None]
    return vertices[i] * (1 - w) + vertices[i + 1] * w


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.0, 0.8), st.floats(0.9, 1.6), st.floats(1.0, 3.0))
def test_every_admissible_trajectory_stays_inside_dilated_prediction_set(seed, v_min, v_max, slack):
    rng = np.random.default_rng(seed)
    fam = _family(rng, 3)
    t0 = 0.0
    T = t0 + fam.length.max() / v_max * slack
    slabs = SLABS
    assert T + 1.0 <= slabs.edges[-1]
    win = windows(fam, slabs, t0, T, v_min, v_max)
    radius = mark_radius(SEP, float(fam.arc_step.max()), v_max, 1.0, 0.1)
    occ = OCC
    occ.reset()
    occ.clear_scratch()
    arc = (fam.arc_step[:, None] * np.arange(80)[None, :]).astype(np.float32)
    occ.mark(fam.vertices.astype(np.float32), np.full(3, 80, np.int32), arc, win, radius)
    marked = occ.scratch_numpy()
    c = int(rng.integers(3))
    times, s = _profile(rng, fam.length[c], t0, T, v_min, v_max, 0.05)
    p = _point_at(fam.vertices[c], fam.arc_step[c], s)
    # points on a circle of radius SEP around each position, and the position itself
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang), 0 * ang], -1) * SEP
    for t, q in zip(times, p):
        if t > slabs.edges[-1]:
            break
        probe = np.concatenate([q[None], q[None] + ring])
        probe = probe[GRID.contains(probe)]
        idx = GRID.cell_of(probe)
        for k in {slabs.index(t), slabs.index(max(t - 1e-9, 0.0))}:
            assert marked[k, idx[:, 0], idx[:, 1], idx[:, 2]].all(), (t, k)


def test_slab_target_with_updates_bounds_the_sweep_by_the_separation_within_a_budget():
    """Decentralized with updates: slabs of at most UPDATE_SLAB_SWEEP separations at the fastest
    v_max (at least 64 over the horizon), no more than the memory budget allows; without updates
    64; a given count wins; the trajectory planners keep one slab per time step."""
    from taichi_porous import scenario
    from taichi_porous.bench.scenarios import random_city
    from taichi_porous.planning import prediction

    s = scenario.from_dict(random_city(4, 0, cells=(32, 32, 8), size=(2000.0, 2000.0, 120.0), towers=4,
                                       departure_window=120.0))
    v_max = max(a.v_max for a in s.agents)
    longest = prediction.UPDATE_SLAB_SWEEP * s.separation / v_max
    k = prediction.slab_target(s, None, "decentralized", 30.0)
    assert k > 64 and s.horizon / k <= longest + 1e-9
    slabs = prediction.plan_slabs(s, None, "decentralized", 30.0)  # as the planner builds them: aligned to updates
    assert slabs.duration <= longest + 1e-9 and (30.0 / slabs.duration) % 1 == 0
    assert prediction.slab_target(s, None, "decentralized", None) == 64
    assert prediction.slab_target(s, 99, "decentralized", 30.0) == 99
    steps = int(np.ceil(s.horizon / s.time_step - 1e-9))
    assert prediction.slab_target(s, None, "sequential", 30.0) == max(
        64, min(steps, prediction.FINE_SLAB_BYTES // (3 * s.grid.cells)))
    big = scenario.from_dict(random_city(4, 0, cells=(256, 256, 64), size=(2000.0, 2000.0, 120.0), towers=4,
                                         departure_window=120.0))
    assert prediction.slab_target(big, None, "decentralized", 30.0) == max(
        64, prediction.UPDATE_SLAB_BYTES // (3 * big.grid.cells))
