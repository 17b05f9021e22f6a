"""Speed-profile kernel against an explicit lattice search, plus independent profile checks."""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from taichi_porous import runtime

runtime.ensure()
from taichi_porous.kernels.speed_profile import best, positions_at, speed_profiles  # noqa: E402

EPS = 1e-9  # vertex units, the documented tolerance of the speed bounds
TOL = 1e-6


def _free(forb_k, n_goal, a, b):
    """Vertices max(a, 0) .. min(b, N) all free in one slab."""
    return not forb_k[max(a, 0): min(b, n_goal) + 1].any()


def _lattice_search(forb, n_goal, ds, tau, slab, v_min, v_max, hold):
    """Breadth-first search over (node, vertex) states, one integer path edge at a time.

    Returns ("arrive", step), ("blocked", step) or ("late", -1).
    """
    reach = {0}
    for m in range(len(tau) - 1):
        dt = tau[m + 1] - tau[m]
        k = slab[m]
        goal_ok = not (hold and forb[k:, n_goal].any())
        if goal_ok and any(n_goal - n <= v_max * dt / ds + EPS and _free(forb[k], n_goal, n - 1, n_goal)
                           for n in reach):
            return "arrive", m
        nxt = set()
        for n in reach:
            for n2 in range(n, n_goal):
                if v_min * dt / ds - EPS <= n2 - n <= v_max * dt / ds + EPS and _free(forb[k], n_goal, n - 1, n2 + 1):
                    nxt.add(n2)
        if not nxt:
            return "blocked", m
        reach = nxt
    return "late", -1


def _check_profile(forb, n_goal, ds, tau, slab, v_min, v_max, hold, nodes, arrival_step, arrival_time):
    """Every documented constraint of one returned profile, checked from scratch."""
    m_arr = arrival_step
    assert nodes[0] == 0
    assert (np.diff(nodes) >= 0).all()
    assert nodes[m_arr] < n_goal and (nodes[m_arr + 1:] == n_goal).all()
    for j in range(m_arr + 1):
        dt = tau[j + 1] - tau[j]
        n, n2 = int(nodes[j]), int(nodes[j + 1])
        assert _free(forb[slab[j]], n_goal, n - 1, n2 + 1), f"step {j} crosses a forbidden vertex"
        if j < m_arr:
            v = (n2 - n) * ds / dt
            assert v_min * (1 - TOL) - TOL <= v <= v_max * (1 + TOL), f"step {j} speed {v}"
    left = (n_goal - nodes[m_arr]) * ds
    t0, t1 = tau[m_arr], tau[m_arr + 1]
    assert left <= v_max * (t1 - t0) * (1 + TOL)
    assert t0 < arrival_time <= t1 + TOL
    v_arr = left / (arrival_time - t0)
    assert v_min * (1 - TOL) <= v_arr <= v_max * (1 + TOL)
    np.testing.assert_allclose(v_arr, max(v_min, left / (t1 - t0)), rtol=1e-9)
    if hold:
        assert not forb[slab[m_arr]:, n_goal].any(), "goal not held free after arrival"


@st.composite
def instances(draw):
    n_slab = draw(st.integers(1, 6))
    bounds = np.concatenate([[0.0], np.cumsum(draw(st.lists(st.floats(0.5, 2.0), min_size=n_slab,
                                                             max_size=n_slab)))])
    t_start = bounds[0] + draw(st.floats(0.0, 0.9)) * (bounds[1] - bounds[0])
    deadline = t_start + draw(st.floats(0.3, 1.0)) * (bounds[-1] - t_start)
    inner = bounds[(bounds > t_start) & (bounds < deadline)]
    tau = np.concatenate([[t_start], inner, [deadline]])
    tau = tau[np.concatenate([[True], np.diff(tau) > 1e-6])]
    slab = np.clip(np.searchsorted(bounds, tau[:-1], side="right") - 1, 0, n_slab - 1).astype(np.int32)
    n_cand = draw(st.integers(1, 4))
    p = draw(st.integers(2, 9))
    count = np.array(draw(st.lists(st.integers(2, p), min_size=n_cand, max_size=n_cand)), np.int32)
    ds = np.array(draw(st.lists(st.floats(0.3, 1.5), min_size=n_cand, max_size=n_cand)), np.float32)
    v_max = draw(st.floats(0.3, 4.0))
    v_min = draw(st.sampled_from([0.0, 0.0, 0.3, 0.8])) * v_max
    hold = draw(st.booleans())
    density = draw(st.sampled_from([0.0, 0.1, 0.25, 0.4]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    forb = rng.random((n_cand, n_slab, p)) < density
    return forb, count, ds, tau, slab, v_min, v_max, hold


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(instances())
def test_matches_lattice_search(inst):
    forb, count, ds, tau, slab, v_min, v_max, hold = inst
    res = speed_profiles(forb, count, ds, tau, slab, v_min, v_max, hold)
    for c in range(len(count)):
        n_goal = int(count[c]) - 1
        f = forb[c, :, : n_goal + 1]
        d = float(ds[c])
        kind, step = _lattice_search(f, n_goal, d, tau, slab, v_min, v_max, hold)
        assert res.feasible[c] == (kind == "arrive")
        if kind == "arrive":
            assert res.arrival_step[c] == step
            _check_profile(f, n_goal, d, tau, slab, v_min, v_max, hold, res.node_index[c],
                           int(res.arrival_step[c]), float(res.arrival_time[c]))
        else:
            assert res.first_blocked[c] == step
            assert (res.node_index[c] == -1).all() and np.isnan(res.arrival_time[c])


def _line(p, ds):
    return np.stack([np.arange(p) * ds, np.zeros(p), np.zeros(p)], axis=1)


def test_hover_waits_out_a_blocked_slab():
    # During the long slab 1 vertices 0, 1 and 5 are forbidden: the only way through is to
    # hover at vertex 3, which a hover-capable flyer does and one held to 0.2 m/s cannot.
    p, ds = 11, 1.0
    forb = np.zeros((1, 3, p), bool)
    forb[0, 1, [0, 1, 5]] = True
    tau = np.array([0.0, 1.0, 4.0, 7.0])
    slab = np.array([0, 1, 2], np.int32)
    args = (forb, np.array([p], np.int32), np.array([ds], np.float32), tau, slab)
    hover = speed_profiles(*args, 0.0, 4.0, hold=True)
    assert hover.feasible[0]
    assert hover.node_index[0].tolist() == [0, 3, 3, 10]
    assert hover.arrival_time[0] == pytest.approx(7.0)
    slow = speed_profiles(*args, 0.2, 4.0, hold=True)
    assert not slow.feasible[0] and slow.first_blocked[0] == 1


@pytest.mark.parametrize("behind, feasible", [(1, False), (0, True)])
def test_vertex_just_behind_counts(behind, feasible):
    # Exactly 2 vertices per step: the flyer is at vertex 2 when slab 1 starts, so the segment
    # 1-2 it sits on is blocked by vertex 1 but not by vertex 0.
    p = 7
    forb = np.zeros((1, 3, p), bool)
    forb[0, 1, behind] = True
    res = speed_profiles(forb, np.array([p], np.int32), np.array([1.0], np.float32),
                         np.array([0.0, 1.0, 2.0, 3.0]), np.array([0, 1, 2], np.int32), 2.0, 2.0, hold=False)
    assert res.feasible[0] == feasible
    if feasible:
        assert res.node_index[0].tolist() == [0, 2, 4, 6]
    else:
        assert res.first_blocked[0] == 1


def test_hold_requires_free_goal_after_arrival():
    p = 6
    forb = np.zeros((1, 3, p), bool)
    forb[0, 2, p - 1] = True  # goal occupied in the last slab
    tau = np.array([0.0, 1.0, 2.0, 3.0])
    args = (forb, np.array([p], np.int32), np.array([1.0], np.float32), tau, np.array([0, 1, 2], np.int32))
    assert not speed_profiles(*args, 0.0, 10.0, hold=True).feasible[0]
    free = speed_profiles(*args, 0.0, 10.0, hold=False)
    assert free.feasible[0] and free.arrival_step[0] == 0


def test_min_speed_makes_arrival_early():
    # 4 m to go in a 10 s step at v_min = 1 m/s: arrival after 4 s, not at the step's end.
    p = 5
    forb = np.zeros((1, 1, p), bool)
    res = speed_profiles(forb, np.array([p], np.int32), np.array([1.0], np.float32),
                         np.array([0.0, 10.0]), np.array([0], np.int32), 1.0, 2.0, hold=False)
    assert res.feasible[0]
    assert res.arrival_time[0] == pytest.approx(4.0)


def test_best_prefers_short_then_early():
    forb = np.zeros((4, 2, 8), bool)
    forb[3] = True  # infeasible
    count = np.array([8, 8, 6, 8], np.int32)
    ds = np.array([1.0, 0.5, 1.0, 0.1], np.float32)
    res = speed_profiles(forb, count, ds, np.array([0.0, 1.0, 2.0]), np.array([0, 1], np.int32), 0.0, 4.0, True)
    lengths = (count - 1) * ds
    assert res.feasible.tolist() == [True, True, True, False]
    # Candidates 1 (3.5 m) and 2 (5 m): 1 is shorter.
    assert best(res, lengths) == 1
    assert best(res, np.array([5.0, 5.0, 5.0, 0.1])) == int(np.argmin(res.arrival_time[:3]))
    none = speed_profiles(forb[3:], count[3:], ds[3:], np.array([0.0, 1.0, 2.0]), np.array([0, 1], np.int32),
                          0.0, 4.0, True)
    assert best(none, lengths[3:]) == -1


def _s_of_t(t, ds, tau, nodes, arrival):
    """Arc length at t, step by step (independent of positions_at)."""
    goal = nodes[-1]
    if t < tau[0]:
        return np.nan
    if t >= arrival:
        return goal * ds
    j = int(np.searchsorted(tau, t, side="right")) - 1
    t_end = min(tau[j + 1], arrival)
    end = goal if nodes[j + 1] == goal else nodes[j + 1]
    return ds * (nodes[j] + (end - nodes[j]) * (t - tau[j]) / (t_end - tau[j]))


def _point_at(verts, s):
    seg = np.linalg.norm(np.diff(verts, axis=0), axis=1)
    acc = np.concatenate([[0.0], np.cumsum(seg)])
    i = min(int(np.searchsorted(acc, s, side="right")) - 1, len(seg) - 1)
    w = (s - acc[i]) / seg[i]
    return verts[i] + w * (verts[i + 1] - verts[i])


@pytest.mark.parametrize("v_min", [0.0, 0.7])
def test_positions_follow_the_profile(v_min):
    rng = np.random.default_rng(11)
    p, ds = 25, 0.5
    dirs = rng.normal(size=(p - 1, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    verts = np.concatenate([[np.zeros(3)], np.cumsum(dirs * ds, axis=0)])  # zigzag, uniform spacing
    forb = np.zeros((1, 4, p), bool)
    forb[0, 1, 12] = True  # forces a slow step 1 (must stay at or below vertex 10)
    forb[0, 0, 20] = True
    tau = np.array([0.3, 1.0, 2.0, 3.0, 4.0])
    res = speed_profiles(forb, np.array([p], np.int32), np.array([ds], np.float32), tau,
                         np.arange(4, dtype=np.int32), v_min, 6.0, hold=True)
    assert res.feasible[0]
    nodes, arrival = res.node_index[0], float(res.arrival_time[0])
    times = np.concatenate([[0.0, 0.2], np.linspace(0.3, 4.5, 57), tau, [arrival]])
    pos = positions_at(verts, ds, tau, nodes, arrival, times)
    for t, x in zip(times, pos):
        s = _s_of_t(t, ds, tau, nodes, arrival)
        if np.isnan(s):
            assert np.isnan(x).all()
        else:
            np.testing.assert_allclose(x, _point_at(verts, s), atol=1e-9)
    after = times >= arrival
    assert (pos[after] == verts[-1]).all()  # exactly the goal vertex
    ok = ~np.isnan(pos[:, 0])
    order = np.argsort(times[ok])
    step = np.linalg.norm(np.diff(pos[ok][order], axis=0), axis=1)
    dt = np.diff(times[ok][order])
    assert (step <= 6.0 * dt * (1 + 1e-9) + 1e-12).all()


def test_rejects_bad_input():
    forb = np.zeros((1, 2, 5), bool)
    good = (forb, np.array([5], np.int32), np.array([1.0], np.float32), np.array([0.0, 1.0]), np.array([0], np.int32))
    with pytest.raises(ValueError):
        speed_profiles(forb.astype(np.uint8), *good[1:], 0.0, 1.0, True)
    with pytest.raises(ValueError):
        speed_profiles(forb, np.array([1], np.int32), *good[2:], 0.0, 1.0, True)
    with pytest.raises(ValueError):
        speed_profiles(*good[:3], np.array([1.0, 0.0]), good[4], 0.0, 1.0, True)
    with pytest.raises(ValueError):
        speed_profiles(*good[:4], np.array([2], np.int32), 0.0, 1.0, True)
    with pytest.raises(ValueError):
        speed_profiles(*good, 2.0, 1.0, True)


@settings(max_examples=60, deadline=None)
@given(v_min=st.floats(0.2, 10.0), spread=st.floats(1.05, 3.0), omega=st.floats(0.1, 2.0),
       dt=st.floats(0.05, 1.0), seg_fraction=st.floats(0.02, 0.5), bend=st.floats(0.3, 1.0),
       phase=st.floats(0.0, 1.0))
def test_chords_of_a_path_flown_at_the_chord_speed_floor_are_at_least_v_min(v_min, spread, omega, dt, seg_fraction,
                                                                            bend, phase):
    """The plan's motion is linear between samples: a polyline as curved as the families allow
    (every vertex turning by curvature omega_max / v_max x its segment, here ``bend`` of that),
    flown at ``single.chord_speed_floor`` and sampled every ``dt`` from any phase, has no chord
    shorter than v_min dt."""
    from types import SimpleNamespace

    from taichi_porous.planning.single import chord_speed_floor

    v_max = spread * v_min
    agent = SimpleNamespace(v_min=v_min, v_max=v_max, omega_max=omega)
    seg = seg_fraction * v_min * dt
    v = chord_speed_floor(agent, dt, seg)
    assert v_min <= v <= v_max
    if v >= v_max:
        return  # no speed keeps these chords at v_min: the floor says so by giving v_max
    n = int(np.ceil((20 * v * dt) / seg)) + 2
    heading = np.cumsum(np.full(n - 1, bend * omega / v_max * seg))  # a full-rate circle, at vertices
    pts = np.concatenate([[[0.0, 0.0]], np.cumsum(seg * np.stack([np.cos(heading), np.sin(heading)], 1), 0)])
    s = (phase + np.arange(16)) * v * dt  # arc lengths of the samples
    k = np.minimum((s // seg).astype(int), n - 2)
    p = pts[k] + (s - k * seg)[:, None] / seg * (pts[k + 1] - pts[k])
    chords = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert chords.min() >= v_min * dt * (1 - 1e-9)
