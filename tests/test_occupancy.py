"""Occupancy kernel against a brute-force numpy evaluation of the marking rule."""
import numpy as np
import pytest

from taichi_porous import runtime
from taichi_porous.grid import Grid

runtime.ensure()
from taichi_porous.kernels.occupancy import Occupancy  # noqa: E402

K = 4


def _grid(planar: bool) -> Grid:
    # Anisotropic spacing on purpose (hx != hy != hz).
    if planar:
        return Grid.from_bounds((-1.0, 2.0, 5.0), (11.0, 9.0, 5.0), cells=(16, 10, 1))
    return Grid.from_bounds((-1.0, 2.0, 0.0), (11.0, 9.0, 4.0), cells=(12, 9, 7))


def _agent(rng, grid: Grid, n_cand: int = 3, p: int = 9):
    """Random candidate family: uniform-spacing polylines (NaN-padded), monotone windows."""
    lo, hi = grid.lo, grid.hi
    verts = np.full((n_cand, p, 3), np.nan, np.float32)
    arc = np.full((n_cand, p), np.nan, np.float32)
    count = rng.integers(1, p + 1, size=n_cand).astype(np.int32)
    count[0] = p
    windows = np.empty((n_cand, K, 2), np.float32)
    for c in range(n_cand):
        n = count[c]
        ds = rng.uniform(0.4, 1.2)
        step = rng.normal(size=(n, 3))
        step /= np.linalg.norm(step, axis=1, keepdims=True)
        if grid.planar:
            step[:, 2] = 0.0
            step /= np.linalg.norm(step, axis=1, keepdims=True)
        # Start may lie a little outside the grid: marks must clip, not wrap.
        start = rng.uniform(lo - 1.0, hi + 1.0)
        if grid.planar:
            start[2] = grid.z_plane
        pts = start + np.concatenate([[np.zeros(3)], np.cumsum(step[1:] * ds, axis=0)])
        verts[c, :n] = pts
        arc[c, :n] = np.arange(n) * ds
        length = (n - 1) * ds
        a = np.sort(rng.uniform(-0.2 * length, 1.1 * length, size=K))
        b = np.sort(rng.uniform(-0.2 * length, 1.1 * length, size=K))
        windows[c, :, 0] = np.minimum(a, b) + rng.uniform(0, 0.3)
        windows[c, :, 1] = np.maximum(a, b)
        windows[c, rng.integers(K)] = (1.0, -1.0)  # one empty slab
    return verts, count, arc, windows


def _brute_marks(grid: Grid, verts, count, arc, windows, radius) -> np.ndarray:
    """(K, nx, ny, nz) bool: the documented rule, evaluated cell x vertex in float64."""
    centres = grid.centers().reshape(-1, 3)
    reach = radius + grid.half_diagonal
    out = np.zeros((K, grid.cells), bool)
    for c in range(verts.shape[0]):
        n = count[c]
        if n == 0:
            continue
        ds = (float(arc[c, n - 1]) - float(arc[c, 0])) / (n - 1) if n > 1 else 0.0
        x = verts[c, :n].astype(np.float64)
        d = centres[:, None, :] - x[None, :, :]
        if grid.planar:
            d = d[..., :2]
        near = np.sqrt((d * d).sum(-1)) <= reach  # (cells, n)
        s = arc[c, :n].astype(np.float64)
        lo = windows[c, :, 0].astype(np.float64)
        hi = windows[c, :, 1].astype(np.float64)
        active = (lo <= hi)[None, :] & (s[:, None] >= lo - ds) & (s[:, None] <= hi + ds)  # (n, K)
        out |= (near.astype(np.int64) @ active.astype(np.int64) > 0).T
    return out.reshape(K, *grid.shape)


@pytest.mark.parametrize("planar", [True, False])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mark_equals_brute_force(planar, seed):
    rng = np.random.default_rng(seed)
    grid = _grid(planar)
    occ = Occupancy(grid, K)
    verts, count, arc, windows = _agent(rng, grid)
    radius = rng.uniform(0.0, 1.5)
    occ.mark(verts, count, arc, windows, radius)
    expected = _brute_marks(grid, verts, count, arc, windows, radius)
    got = occ.scratch_numpy()
    assert expected.any() and not expected.all()
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("planar", [True, False])
def test_mark_is_conservative(planar):
    """Any point within ``radius`` of an active vertex lies in a marked cell."""
    rng = np.random.default_rng(7)
    grid = _grid(planar)
    occ = Occupancy(grid, K)
    verts, count, arc, windows = _agent(rng, grid)
    radius = 0.8
    occ.mark(verts, count, arc, windows, radius)
    marks = occ.scratch_numpy()
    checked = 0
    for c in range(verts.shape[0]):
        n = count[c]
        ds = arc[c, n - 1] / (n - 1) if n > 1 else 0.0
        for k in range(K):
            lo, hi = windows[c, k]
            if lo > hi:
                continue
            sel = (arc[c, :n] >= lo - ds) & (arc[c, :n] <= hi + ds)
            for x in verts[c, :n][sel]:
                off = rng.normal(size=(64, 3))
                if planar:
                    off[:, 2] = 0.0
                off *= radius * rng.uniform(0, 1, size=(64, 1)) / np.linalg.norm(off, axis=1, keepdims=True)
                pts = x + off
                pts = pts[grid.contains(pts)]
                idx = grid.cell_of(pts)
                assert marks[k, idx[:, 0], idx[:, 1], idx[:, 2]].all()
                checked += len(pts)
    assert checked > 100


def _occupancy(grid, slabs, column_loops):
    """An Occupancy; with ``column_loops`` its add and clear compile the loops GPUs get (a thread
    per (k, i, j) column of the whole box), checked here on the CPU like the per-slab ones."""
    occ = Occupancy(grid, slabs)
    if column_loops:
        occ._cpu = False  # read when add and clear first compile, after construction
    return occ


@pytest.mark.parametrize("column_loops", [False, True])
@pytest.mark.parametrize("clear", [False, True])
def test_count_is_sum_of_scratches_and_remove(column_loops, clear):
    """The count is the sum of the scratches added, less those taken out; with ``clear`` each add
    also empties the scratch, in the same pass."""
    rng = np.random.default_rng(3)
    grid = _grid(False)
    occ = _occupancy(grid, K, column_loops)
    agents = [_agent(rng, grid) for _ in range(4)]
    radius = 0.6
    scratches = []
    for a in agents:
        occ.mark(*a, radius)
        scratches.append(occ.scratch_numpy())
        occ.add_scratch(clear=clear)
        assert occ.scratch_numpy().any() != clear
    total = np.sum(scratches, axis=0)
    assert total.max() >= 2  # the agents overlap somewhere
    np.testing.assert_array_equal(occ.count_numpy(), total)
    occ.mark(*agents[1], radius)  # recompute agent 1's set and take it out
    occ.add_scratch(-1, clear=clear)
    np.testing.assert_array_equal(occ.count_numpy(), total - scratches[1])
    occ.clear_scratch()
    assert not occ.scratch_numpy().any()
    occ.mark(*agents[2], radius)  # a reset empties a scratch that holds marks too (its boxes only)
    occ.reset()
    assert not occ.count_numpy().any() and not occ.scratch_numpy().any()
    occ.mark(*agents[3], radius)  # and the scratch marks afresh after it
    np.testing.assert_array_equal(occ.scratch_numpy(), scratches[3])


@pytest.mark.parametrize("column_loops", [False, True])
@pytest.mark.parametrize("planar", [False, True])
def test_snapshot_puts_back_the_same_marks(column_loops, planar):
    """``add_scratch(snapshot=True)`` copies the scratch out in its pass; ``restore`` gives the
    same cells and boxes as marking again, so a count built from restored sets is the same."""
    rng = np.random.default_rng(5)
    grid = _grid(planar)
    occ = _occupancy(grid, K, column_loops)
    agents = [_agent(rng, grid) for _ in range(3)]
    radius = 0.7
    kept, scratches, boxes = [], [], []
    for a in agents:
        occ.mark(*a, radius)
        scratches.append(occ.scratch_numpy())
        boxes.append((occ._box(), occ.scratch_slab_boxes(0, K)))
        version = occ.version
        kept.append(occ.add_scratch(+1, clear=True, snapshot=True))
        assert occ.version != version and not occ.scratch_numpy().any()
    assert kept[0].cells.size == scratches[0].sum() > 0
    total = occ.count_numpy()
    np.testing.assert_array_equal(total, np.sum(scratches, axis=0))
    occ.mark(*agents[2], radius)  # restore replaces whatever the scratch holds
    for i in (1, 0, 2):
        occ.restore(kept[i])
        np.testing.assert_array_equal(occ.scratch_numpy(), scratches[i])
        assert occ._box() == boxes[i][0]
        np.testing.assert_array_equal(occ.scratch_slab_boxes(0, K), boxes[i][1])
        occ._box_known = False  # the device's box, not the host's copy
        assert occ._box() == boxes[i][0]
        occ.add_scratch(-1, clear=True)
    assert not occ.count_numpy().any() and not occ.scratch_numpy().any()
    occ.clear_scratch()
    empty = occ.add_scratch(+1, clear=True, snapshot=True)  # nothing marked: an empty copy
    assert empty.box is None and empty.cells.size == 0
    occ.restore(empty)
    assert not occ.scratch_numpy().any() and occ._box() is None


@pytest.mark.parametrize("planar", [True, False])
def test_add_marks_counts_a_copy_as_the_scratch_pass_does(planar):
    """``add_marks`` adds a kept copy straight to the count: the same count and tracked window
    (``occupied_fraction``) as adding the marked scratch, the scratch left as it was; -1 takes a
    copy out again."""
    rng = np.random.default_rng(6)
    grid = _grid(planar)
    occ = Occupancy(grid, K)
    occ.track(1, K - 1)
    agents = [_agent(rng, grid) for _ in range(3)]
    kept = []
    for a in agents:
        occ.mark(*a, 0.7)
        kept.append(occ.add_scratch(+1, clear=True, snapshot=True))
    count, fraction = occ.count_numpy(), occ.occupied_fraction(1, K - 1)
    assert (count > 1).any() and fraction.any()  # the sets overlap: held counts each cell once
    occ.reset()
    occ.mark(*agents[0], 0.7)
    scratch = occ.scratch_numpy()
    for m in kept:
        occ.add_marks(m, +1)
    np.testing.assert_array_equal(occ.count_numpy(), count)
    np.testing.assert_array_equal(occ.occupied_fraction(1, K - 1), fraction)
    np.testing.assert_array_equal(occ.scratch_numpy(), scratch)
    for m in kept[1:]:
        occ.add_marks(m, -1)
    occ.add_scratch(-1, clear=True)  # the first one's through the scratch
    assert not occ.count_numpy().any() and not occ.occupied_fraction(1, K - 1).any()


def test_mark_clears_unless_accumulate():
    rng = np.random.default_rng(4)
    grid = _grid(True)
    occ = Occupancy(grid, K)
    a, b = _agent(rng, grid), _agent(rng, grid)
    occ.mark(*a, 0.5)
    sa = occ.scratch_numpy()
    occ.mark(*b, 0.5)
    sb = occ.scratch_numpy()
    occ.mark(*a, 0.5, accumulate=True)
    np.testing.assert_array_equal(occ.scratch_numpy(), sa | sb)
    occ.mark(*a, 0.5)
    np.testing.assert_array_equal(occ.scratch_numpy(), sa)


@pytest.mark.parametrize("planar", [True, False])
def test_forbidden_excludes_own_marks(planar):
    rng = np.random.default_rng(5)
    grid = _grid(planar)
    occ = Occupancy(grid, K)
    agents = [_agent(rng, grid) for _ in range(3)]
    radius = 1.0
    marks = []
    for a in agents:
        occ.mark(*a, radius)
        marks.append(occ.scratch_numpy())
        occ.add_scratch()
    total = np.sum(marks, axis=0)
    for i, (verts, count, arc, windows) in enumerate(agents):
        occ.mark(verts, count, arc, windows, radius)
        got = occ.forbidden(verts, count, own=True)
        others = total - marks[i]
        used = np.arange(verts.shape[1])[None, :] < count[:, None]
        idx = grid.cell_of(np.where(used[..., None], verts, 0.0))  # (C, P, 3)
        expected = others[:, idx[..., 0], idx[..., 1], idx[..., 2]].transpose(1, 0, 2) > 0  # (C, K, P)
        expected &= used[:, None, :]
        assert got.dtype == bool and got.shape == expected.shape
        np.testing.assert_array_equal(got, expected)
        # Its own marks are on its own vertices wherever a window is active: own=False sees them.
        blind = occ.forbidden(verts, count, own=False)
        assert (blind >= got).all() and blind.sum() > got.sum()
        # a slab window reads those slabs exactly and leaves the others False
        first, end = i, K - 1
        part = occ.forbidden(verts, count, own=True, slabs=(first, end))
        np.testing.assert_array_equal(part[:, first:end], expected[:, first:end])
        assert not part[:, :first].any() and not part[:, end:].any()
        # an empty window (end <= first, or past the last slab) reads nothing
        assert expected.any() and not occ.forbidden(verts, count, own=True, slabs=(end, first)).any()
        assert not occ.forbidden(verts, count, own=True, slabs=(K, K + 2)).any()


def test_memory_and_overflow_guard():
    grid = _grid(True)
    occ = Occupancy(grid, K)
    assert occ.memory_bytes() == K * grid.cells * (2 + 1) + 32 + K * 6 * 4 + 4 * grid.cells
    assert Occupancy(grid, K, count_dtype="int32").memory_bytes() == K * grid.cells * (4 + 1) + 32 + K * 6 * 4 + 4 * grid.cells
    occ._added = occ.max_agents  # as if 32767 agents were in: one more must be refused
    with pytest.raises(OverflowError):
        occ.add_scratch()


def test_rejects_bad_shapes():
    grid = _grid(True)
    occ = Occupancy(grid, K)
    verts, count, arc, windows = _agent(np.random.default_rng(0), grid)
    with pytest.raises(ValueError):
        occ.mark(verts, count, arc, windows[:, :2], 1.0)
    with pytest.raises(ValueError):
        occ.mark(verts[..., :2], count, arc, windows, 1.0)
    with pytest.raises(ValueError):
        occ.mark(verts, count, arc, windows, -1.0)
    with pytest.raises(ValueError):
        occ.forbidden(verts, count + 100, own=True)


def test_occupied_fraction_matches_numpy():
    from taichi_porous.grid import Grid
    from taichi_porous.kernels.occupancy import Occupancy

    g = Grid.from_bounds([0, 0, 0], [2, 2, 1], cells=[12, 10, 4])
    occ = Occupancy(g, 6)
    occ.reset()
    rng = np.random.default_rng(3)
    verts = rng.uniform([0.2, 0.2, 0.2], [1.8, 1.8, 0.8], (2, 5, 3)).astype(np.float32)
    arc = np.tile(np.arange(5, dtype=np.float32) * 0.3, (2, 1))
    win = np.tile(np.array([[0.0, 0.6], [0.3, 1.2], [1.0, 0.0], [0.0, 1.2], [0.9, 1.2], [1.5, 0.0]], np.float32), (2, 1, 1))
    occ.mark(verts, np.array([5, 5], np.int32), arc, win, 0.2)
    occ.add_scratch(+1)
    occ.mark(verts[::-1].copy(), np.array([5, 5], np.int32), arc, win[:, ::-1].copy(), 0.3)
    occ.add_scratch(+1)
    count = occ.count_numpy()
    for first, last in ((0, 6), (1, 4), (5, 6)):
        want = (count[first:last] > 0).mean(axis=0)
        assert np.allclose(occ.occupied_fraction(first, last), want)
    scratch = occ.scratch_numpy()
    want = ((count - scratch)[0:6] > 0).mean(axis=0)
    assert np.allclose(occ.occupied_fraction(0, 6, minus_scratch=True), want)


@pytest.mark.parametrize("column_loops", [False, True])
@pytest.mark.parametrize("clear", [False, True])
def test_tracked_window_fraction_follows_adds_and_removals(column_loops, clear):
    """With a tracked window, occupied_fraction of that window comes from per-cell counts kept by
    add_scratch: after random marks added and removed (some twice) it equals numpy's fraction of
    the count grid, for a window tracked before and one tracked after the adds."""
    from taichi_porous.grid import Grid

    g = Grid.from_bounds([0, 0, 0], [2, 2, 1], cells=[12, 10, 4])
    occ = _occupancy(g, 6, column_loops)
    occ.reset()
    occ.track(1, 5)
    rng = np.random.default_rng(11)
    arc = np.tile(np.arange(5, dtype=np.float32) * 0.3, (2, 1))
    sets = []
    for _ in range(6):
        verts = rng.uniform([0.2, 0.2, 0.2], [1.8, 1.8, 0.8], (2, 5, 3)).astype(np.float32)
        lo = rng.uniform(0, 1.2, (2, 6, 1)).astype(np.float32)
        sets.append((verts, np.concatenate([lo, lo + rng.uniform(-0.3, 0.6, (2, 6, 1)).astype(np.float32)], -1)))
    for verts, win in sets + sets[:2]:  # the first two sets are counted twice
        occ.mark(verts, np.array([5, 5], np.int32), arc, win, 0.25)
        occ.add_scratch(+1, clear=clear)
    occ.clear_scratch()
    for verts, win in sets[1:4]:
        occ.mark(verts, np.array([5, 5], np.int32), arc, win, 0.25)
        occ.add_scratch(-1, clear=clear)
    occ.clear_scratch()
    count = occ.count_numpy()
    assert count.max() >= 2 and count.min() == 0
    assert np.allclose(occ.occupied_fraction(1, 5), (count[1:5] > 0).mean(axis=0))
    occ.track(0, 3)  # recounted from the grid
    assert np.allclose(occ.occupied_fraction(0, 3), (count[0:3] > 0).mean(axis=0))
    assert np.allclose(occ.occupied_fraction(2, 6), (count[2:6] > 0).mean(axis=0))  # untracked
    for window in ((0, 3), (2, 6)):  # a risk field: gain x the fraction, at most 1, tracked or not
        fraction = occ.occupied_fraction(*window)
        risk = occ.occupied_fraction(*window, gain=2.5)
        assert risk.dtype == np.float32 and (risk == 1.0).any() and ((risk > 0) & (risk < 1)).any()
        np.testing.assert_array_equal(risk, np.clip(2.5 * fraction, 0.0, 1.0))


@pytest.mark.parametrize("planar", [True, False])
def test_one_count_grid_serves_every_slab_count_up_to_its_capacity(planar):
    """``occupancy_for`` hands successive plans one instance per grid (its kernels compile once per
    instance and stay in the process; one per slab count grew a sweep over horizons without
    bound): after a plan over more slabs has left marks and counts in it, a plan over fewer reads
    exactly what a fresh instance of that size does; a plan over more than its capacity gets one
    of at least twice the capacity, and every smaller count after that reuses it."""
    from taichi_porous.kernels import occupancy

    grid = _grid(planar)
    rng = np.random.default_rng(5)
    n_big, n_small = 10, 9
    big = occupancy.occupancy_for(grid, n_big)
    assert big.capacity >= n_big
    verts, count, arc, windows = _agent(rng, grid)
    big.mark(verts, count, arc, np.tile(windows, (1, 3, 1))[:, :n_big], 0.7)
    big.add_scratch(+1)  # the scratch kept as well: use() must zero both
    big.track(0, n_big)
    assert big.count_numpy().any()

    small = occupancy.occupancy_for(grid, n_small)
    assert small is big and small.slabs == n_small
    assert not small.count_numpy().any() and not small.scratch_numpy().any()
    assert small.count_numpy().shape == (n_small, *grid.shape)
    fresh = Occupancy(grid, n_small)
    verts, count, arc, windows = _agent(rng, grid)
    windows = np.tile(windows, (1, 3, 1))[:, :n_small]
    for occ in (small, fresh):
        occ.mark(verts, count, arc, windows, 0.7)
        occ.add_scratch(+1, clear=True)
        occ.mark(verts[:1], count[:1], arc[:1], windows[:1], 0.3)
    np.testing.assert_array_equal(small.count_numpy(), fresh.count_numpy())
    np.testing.assert_array_equal(small.scratch_numpy(), fresh.scratch_numpy())
    np.testing.assert_array_equal(small.occupied_fraction(1, n_small, minus_scratch=True),
                                  fresh.occupied_fraction(1, n_small, minus_scratch=True))
    assert small.scratch_slab_boxes(0, n_small).tolist() == fresh.scratch_slab_boxes(0, n_small).tolist()
    fresh.destroy()

    grown = occupancy.occupancy_for(grid, big.capacity + 1)
    assert grown is not big and grown.capacity >= 2 * big.capacity
    assert all(occupancy.occupancy_for(grid, k) is grown for k in (1, 3, grown.capacity // 2, grown.capacity))
    assert occupancy._kept[grid] is grown and len(occupancy._kept) <= occupancy._KEPT


def test_slab_capacity_rounds_up_by_at_most_a_quarter():
    from taichi_porous.kernels.occupancy import slab_capacity

    for k in range(1, 2000):
        c = slab_capacity(k)
        assert k <= c <= max(k, 1.25 * k) and slab_capacity(c) == c
