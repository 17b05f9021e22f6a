"""Time-slabbed occupancy: prediction-set voxel marks and their count over all agents.

Time is cut into global slabs k = 0..K-1. A *candidate* c is a polyline with ``count[c]``
vertices at arc lengths ``arc[c, v]`` (m), uniform spacing ``ds_c = arc[c, n-1] / (n - 1)``
(``ds_c = 0`` for a single vertex). During slab k the flyer of c occupies arcs
``[lo_ck, hi_ck]`` (``windows[c, k]``; empty when ``lo > hi``). The conservative mark of slab k:

    cell marked  iff  |centre - x_v| <= radius + grid.half_diagonal
                      for some vertex v with  lo_ck - ds_c <= s_v <= hi_ck + ds_c  (window not empty)

The extra vertex on each side covers the segments between vertices; the caller folds ds,
separation and any other margin into ``radius``. Planar grids (nz == 1) measure distance in xy.
Distances are evaluated in the runtime precision (f32 by default), so a cell within rounding of
the sphere may go either way: margins belong in ``radius``.

Marking runs one thread per (candidate, vertex): it scans the windows of its candidate's flight
(the slabs between its first and last non-empty window), then walks the (i, j)
columns of its ball, writing one contiguous run of z cells per column for each active slab. The
box of everything marked is kept, and the box of each slab's marks, so ``add_scratch`` and
``clear_scratch`` touch only those.

Memory is O(K * cells) whatever the number of agents: one count grid ``count[k, i, j, l]`` (int16
by default: exact while at most 32767 agents are added, which ``add_scratch`` enforces) and one
uint8 scratch holding a single agent's marks. A caller may keep an agent's set as a sparse copy
(``Marks``, 4 bytes per marked (slab, cell) pair, copied out by the ``add_scratch`` pass) and
``restore`` it into the scratch instead of marking it again: marking writes each cell once per
vertex ball that reaches it (tens of times), a restore once.
"""

import collections
import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from .. import runtime
from ..grid import Grid

_COUNT_TYPES = {"int16": (ti.i16, 2, np.iinfo(np.int16).max), "int32": (ti.i32, 4, np.iinfo(np.int32).max)}
_BIG = np.iinfo(np.int32).max


@dataclass(frozen=True)
class Marks:
    """A copy of one agent's scratch marks (``Occupancy.add_scratch(snapshot=True)``; ``restore``
    puts it back): cells (n,) int32 flat indices
    ((k * nx + i) * ny + j) * nz + l of the marked (slab, cell) pairs, box the inclusive
    (k0, k1, i0, i1, j0, j1, l0, l1) of all of them (None: nothing marked), and slab_boxes
    (k1 - k0 + 1, 6) the per-slab boxes from first_slab = k0 on."""

    cells: np.ndarray
    box: tuple | None
    first_slab: int
    slab_boxes: np.ndarray

    @property
    def nbytes(self) -> int:
        return self.cells.nbytes + self.slab_boxes.nbytes


@ti.data_oriented
class Occupancy:
    """Count grid over K slabs plus one agent's scratch marks on ``grid``.

    grid: the planning grid; slabs: K; count_dtype: "int16" (default) or "int32"; capacity: the
    slabs the fields hold (default K): ``use`` then sets any K up to it, with the same kernels.
    """

    def __init__(self, grid: Grid, slabs: int, count_dtype: str = "int16", capacity: int | None = None) -> None:
        runtime.ensure()
        if int(slabs) < 1:
            raise ValueError(f"slabs must be >= 1, got {slabs}")
        if count_dtype not in _COUNT_TYPES:
            raise ValueError(f"count_dtype {count_dtype!r}: expected one of {', '.join(_COUNT_TYPES)}")
        self.grid = grid
        self.slabs = int(slabs)
        self.capacity = self.slabs if capacity is None else int(capacity)
        if self.capacity < self.slabs:
            raise ValueError(f"capacity {capacity}: expected >= slabs = {slabs}")
        ctype, self._count_itemsize, self.max_agents = _COUNT_TYPES[count_dtype]
        shape = (self.capacity, *grid.shape)
        # in a tree of their own, so that ``destroy`` frees them (fields made with ti.field(shape=)
        # live until ti.reset)
        builder = ti.FieldsBuilder()

        def make(dtype, dims):
            f = ti.field(dtype)
            builder.dense(ti.axes(*range(len(dims))), dims).place(f)
            return f

        self.count = make(ctype, shape)
        self.scratch = make(ti.u8, shape)
        # Box of what the scratch holds: [k0, k1, i0, i1, j0, j1, l0, l1] (inclusive), so that
        # adding and clearing touch only that box, not the whole K x cells grid.
        self.box = make(ti.i32, (8,))
        # and per slab [i0, i1, j0, j1, l0, l1]: a set is a worm whose slabs hold short stretches of
        # it, so the per-slab boxes hold several times fewer cells than K x the whole box
        self.slab_box = make(ti.i32, (self.capacity, 6))
        # cells' number of slabs held in the tracked window [track[0], track[1]) (``track``), kept
        # by _add, so that ``occupied_fraction`` of that window reads one grid, not K of them
        self.held = make(ti.i32, grid.shape)
        self._cells_out = make(ti.i32, (1,))  # cells copied out by ``_add``
        self._no_cells = np.empty(1, np.int32)  # ``_add``'s output when it copies nothing
        self._tree = builder.finalize()
        self.track_window = (0, 0)
        # Grid constants are baked into the kernels (they are fixed per instance).
        self._origin = tuple(float(v) for v in grid.origin)
        self._spacing = tuple(float(v) for v in grid.spacing)
        self._half_diag = float(grid.half_diagonal)
        self._planar = bool(grid.planar)
        self._real = runtime.real_dtype()
        self._cpu = runtime.ensure().cpu  # slab by slab (``_for_marked``)
        self._added = 0  # net number of add_scratch(+1) calls: bounds every count
        self.version = 0  # changes whenever the scratch may have (a caller's test that it holds what it marked)
        # a snapshot's flat int32 indices reach every (slab, cell) pair
        self.can_snapshot = self.capacity * grid.cells < 2**31
        self._box_known, self._box_value = False, None  # the host's copy of ``box`` (``_box``)
        self.scratch.fill(0)
        self._empty_box()
        self.reset()

    # ------------------------------------------------------------------ host API
    def destroy(self) -> None:
        """Free the fields (the instance is unusable afterwards)."""
        self._tree.destroy()

    def use(self, slabs: int) -> None:
        """Count over ``slabs`` (<= ``capacity``) slabs from now on, zeroed (``reset``)."""
        if not 1 <= int(slabs) <= self.capacity:
            raise ValueError(f"slabs {slabs}: expected 1 to the capacity {self.capacity}")
        self.slabs = int(slabs)
        self.track_window = (0, 0)
        self.reset()

    def memory_bytes(self) -> int:
        """Device bytes held: count grid + scratch + boxes + held slabs per cell (for ``capacity``)."""
        n = self.capacity * self.grid.cells
        return n * self._count_itemsize + n + 8 * 4 + self.capacity * 6 * 4 + 4 * self.grid.cells

    def reset(self) -> None:
        """Zero the counts and the scratch (the tracked window stays, with nothing held). The
        scratch is zero outside its slab boxes, so only those are cleared: a fill of the whole
        scratch was more than half of a reset's time on the 1000-agent bench city's grid (the
        planner resets once per placement pass)."""
        self.count.fill(0)
        self.clear_scratch()
        self.held.fill(0)
        self._added = 0

    def mark(self, vertices, count, arc, windows, radius: float, accumulate: bool = False) -> None:
        """Mark one agent's prediction set into the scratch.

        vertices: (C, P, 3) float (m), NaN past ``count``; count: (C,) int vertices used;
        arc: (C, P) float arc length of each vertex (m), arc[:, 0] = 0, uniform spacing;
        windows: (C, K, 2) float [lo, hi] arc window per slab (m), empty when lo > hi;
        radius: dilation (m) >= 0. The scratch is cleared first unless ``accumulate`` (then the
        marks are OR-ed onto what it holds, e.g. a family passed in several batches). A cell is
        1 however many candidates or vertices reach it. No monotonicity of the windows in k is
        assumed: each vertex scans its candidate's windows from the first non-empty one to the last.
        """
        verts, cnt, arcs = self._check_candidates(vertices, count, arc)
        win = np.ascontiguousarray(windows, dtype=runtime.np_real())
        if win.shape != (verts.shape[0], self.slabs, 2):
            raise ValueError(f"windows: expected shape {(verts.shape[0], self.slabs, 2)}, got {win.shape}")
        if np.isnan(win).any():
            raise ValueError("windows: NaN")
        radius = float(radius)
        if not (math.isfinite(radius) and radius >= 0.0):
            raise ValueError(f"radius must be finite and >= 0, got {radius}")
        if not accumulate:
            self.clear_scratch()
        self.version += 1
        if verts.shape[0] and verts.shape[1]:
            self._box_known = False
            self._mark(verts, cnt, arcs, win, _spans(win), radius + self._half_diag)

    def add_scratch(self, sign: int = 1, clear: bool = False, snapshot: bool = False) -> Marks | None:
        """count += sign * scratch (sign = +1 adds the scratch's agent, -1 removes it); with
        ``clear``, then ``clear_scratch`` in the same pass over the cells. With ``snapshot``, the
        same pass copies the scratch's marks out, and they are returned (``restore`` puts them
        back: a set marked once need not be marked again; marking costs a ball per vertex and
        slab, the copy one store per marked cell)."""
        self._check_sign(sign)
        if snapshot and not self.can_snapshot:
            raise ValueError(f"{self.capacity} slabs x {self.grid.cells} cells: past the int32 indices of a snapshot")
        box = self._box()
        marks = Marks(np.empty(0, np.int32), None, 0, np.empty((0, 6), np.int32)) if snapshot else None
        if box is not None:
            if snapshot:
                rows = self.scratch_slab_boxes(box[0], box[1] + 1)
                extent = np.maximum(rows[:, 1::2] - rows[:, 0::2] + 1, 0)
                out = np.empty(int(extent.prod(axis=1).sum()), np.int32)
                n = self._add(sign, *self.track_window, *box[:6], bool(clear), True, out)
                marks = Marks(out[:n].copy(), box, box[0], rows)
            else:
                self._add(sign, *self.track_window, *box[:6], bool(clear), False, self._no_cells)
        self._added += sign
        if clear:
            self._empty_box()
        return marks

    def _check_sign(self, sign: int) -> None:
        """An add's sign is +1 or -1, and the count's dtype holds one more agent."""
        if sign not in (1, -1):
            raise ValueError(f"sign must be +1 or -1, got {sign}")
        if sign > 0 and self._added + 1 > self.max_agents:
            raise OverflowError(f"more than {self.max_agents} agents in the count grid; use count_dtype='int32'")

    def add_marks(self, marks: Marks, sign: int = 1) -> None:
        """count += sign x the set ``marks`` holds (from ``add_scratch(snapshot=True)`` on this
        instance since its last ``use``), straight from its cells: the scratch is not touched, and
        only the marked cells are (``add_scratch`` reads every cell of the set's slab boxes)."""
        self._check_sign(sign)
        if marks.cells.size:
            self._add_cells(marks.cells, sign, *self.track_window)
        self._added += sign

    def track(self, first: int, last: int) -> None:
        """Keep, from now on, each cell's number of slabs in [first, last) that the count holds,
        so that ``occupied_fraction(first, last)`` costs one pass over the cells (the planner asks
        for one window per epoch, once per agent)."""
        first, last = self._window(first, last)
        if (first, last) != self.track_window:
            self.track_window = (first, last)
            self._recount(first, last)

    def clear_scratch(self) -> None:
        """Zero the scratch inside the box of what was marked since the last clear."""
        box = self._box()
        if box is not None:
            self._clear(*box[:6])
        self._empty_box()

    def restore(self, marks: Marks) -> None:
        """Replace the scratch by ``marks`` (from ``add_scratch(snapshot=True)`` on this instance
        since its last ``use``)."""
        self.clear_scratch()
        if marks.box is not None:
            self._restore(marks.cells, np.asarray(marks.box, np.int32), marks.first_slab, marks.slab_boxes)
            self._box_known, self._box_value = True, marks.box
        self.version += 1

    def occupied_fraction(self, first: int, last: int, minus_scratch: bool = False, gain: float = 1.0) -> np.ndarray:
        """(nx, ny, nz) float32: the fraction of slabs [first, last) in which a cell is held by the
        count grid (minus the scratch when asked), times ``gain`` and at most 1 (a risk field), in
        one kernel over the cells."""
        first, last = self._window(first, last)
        if (first, last) == self.track_window and not minus_scratch:
            # a table of the value per count of held slabs (the float32 arithmetic of the numpy
            # expression over the cells), looked up per cell: one pass, no division
            fraction = (np.arange(last - first + 1, dtype=np.int32) / np.float32(last - first)).astype(np.float32)
            table = np.clip(gain * fraction, 0.0, 1.0).astype(np.float32)
            out = np.empty(self.grid.shape, np.float32)
            self._held_lookup(table, out)
            return out
        out = np.zeros(self.grid.shape, np.float32)
        self._fraction(first, last, 1 if minus_scratch else 0, out)
        return out if gain == 1.0 else np.clip(gain * out, 0.0, 1.0).astype(np.float32)

    @ti.kernel
    def _held_lookup(self, table: ti.types.ndarray(dtype=ti.f32, ndim=1), out: ti.types.ndarray(dtype=ti.f32, ndim=3)):
        for i, j, l in self.held:
            out[i, j, l] = table[self.held[i, j, l]]

    def _window(self, first: int, last: int) -> tuple[int, int]:
        first = max(0, min(int(first), self.slabs - 1))
        return first, max(first + 1, min(int(last), self.slabs))

    @ti.kernel
    def _recount(self, k0: ti.i32, k1: ti.i32):
        for i, j in ti.ndrange(self.grid.shape[0], self.grid.shape[1]):  # columns, as _fraction
            for l in range(self.grid.shape[2]):
                self.held[i, j, l] = 0
            for k in range(k0, k1):
                for l in range(self.grid.shape[2]):
                    if self.count[k, i, j, l] > 0:
                        self.held[i, j, l] += 1

    @ti.kernel
    def _fraction(self, k0: ti.i32, k1: ti.i32, minus: ti.i32, out: ti.types.ndarray(dtype=ti.f32, ndim=3)):
        # a thread per (i, j) column walks the slabs, each a contiguous run of z cells (a thread per
        # cell reading its K slabs, 2 x cells bytes apart, ran 3x slower)
        for i, j in ti.ndrange(self.grid.shape[0], self.grid.shape[1]):
            for l in range(self.grid.shape[2]):
                out[i, j, l] = 0.0
            for k in range(k0, k1):
                for l in range(self.grid.shape[2]):
                    c = ti.cast(self.count[k, i, j, l], ti.i32) - minus * ti.cast(self.scratch[k, i, j, l], ti.i32)
                    if c > 0:
                        out[i, j, l] += 1.0
            for l in range(self.grid.shape[2]):
                out[i, j, l] /= ti.cast(k1 - k0, ti.f32)

    def scratch_slab_boxes(self, first: int, last: int) -> np.ndarray:
        """int32 (last - first, 6): per slab of [first, last), the inclusive box [i0, i1, j0, j1, l0,
        l1] of the scratch's marks since the last clear; a slab without marks has i0 > i1."""
        first, last = self._window(first, last)
        out = np.empty((last - first, 6), np.int32)
        self._read_slab_boxes(first, out)
        return out

    @ti.kernel
    def _read_slab_boxes(self, first: ti.i32, out: ti.types.ndarray(dtype=ti.i32, ndim=2)):
        for k, a in ti.ndrange(out.shape[0], 6):
            out[k, a] = self.slab_box[first + k, a]

    def scratch_numpy(self) -> np.ndarray:
        """(K, nx, ny, nz) bool: the scratch."""
        return self.scratch.to_numpy()[: self.slabs].astype(bool)

    def count_numpy(self) -> np.ndarray:
        """(K, nx, ny, nz) int32: agents marking each cell in each slab."""
        return self.count.to_numpy()[: self.slabs].astype(np.int32)

    def forbidden(self, vertices, count, own: bool, slabs: tuple[int, int] | None = None) -> np.ndarray:
        """(C, K, P) bool: the cell holding vertex v of candidate c is marked by another agent in slab k.

        vertices: (C, P, 3) float (m), NaN past ``count``; count: (C,) int. own=True: the scratch
        holds the asking agent's own set and that agent is in the count grid, so the test is
        count - scratch > 0; own=False: the agent is not in the count grid, test count > 0.
        Vertices outside the grid use the nearest border cell; entries past ``count`` are False.
        slabs: (first, end), clipped to the grid's slabs: only those slabs are read (none when
        end <= first), the others are False (a caller that reads only its own flight's slabs need
        not pay for the whole horizon's).
        """
        verts, cnt, _ = self._check_candidates(vertices, count, None)
        first, end = (0, self.slabs) if slabs is None else slabs
        first = min(max(int(first), 0), self.slabs)
        end = min(max(int(end), first), self.slabs)
        out = np.zeros((verts.shape[0], self.slabs, verts.shape[1]), np.uint8)
        if out.size and end > first:
            self._forbidden(verts, cnt, out, int(bool(own)), first, end)
        return out.view(bool)

    # ------------------------------------------------------------------ helpers
    def _check_candidates(self, vertices, count, arc):
        real = runtime.np_real()
        verts = np.ascontiguousarray(vertices, dtype=real)
        if verts.ndim != 3 or verts.shape[2] != 3:
            raise ValueError(f"vertices: expected shape (C, P, 3), got {verts.shape}")
        c, p = verts.shape[:2]
        cnt = np.ascontiguousarray(count, dtype=np.int32)
        if cnt.shape != (c,):
            raise ValueError(f"count: expected shape ({c},), got {cnt.shape}")
        if ((cnt < 0) | (cnt > p)).any():
            raise ValueError(f"count: entries must lie in [0, {p}]")
        used = np.arange(p)[None, :] < cnt[:, None]
        if not np.isfinite(verts[used]).all():
            raise ValueError("vertices: non-finite coordinate among the used vertices")
        arcs = None
        if arc is not None:
            arcs = np.ascontiguousarray(arc, dtype=real)
            if arcs.shape != (c, p):
                raise ValueError(f"arc: expected shape ({c}, {p}), got {arcs.shape}")
            if not np.isfinite(arcs[used]).all():
                raise ValueError("arc: non-finite value among the used vertices")
        return verts, cnt, arcs

    def _box(self):
        """Inclusive box (k0, k1, i0, i1, j0, j1, l0, l1) of the marks, or None if nothing is marked.
        Read from the device once per mark: until the next mark the host keeps it (``_box_known``;
        a read waits for the device, and add and clear each ask for it)."""
        if not self._box_known:
            b = self._read_box()
            self._box_value = None if b[1] < b[0] else tuple(int(v) for v in b)
            self._box_known = True
        return self._box_value

    def _empty_box(self):
        """Empty the boxes (nothing to do when they are known to be empty already)."""
        if not (self._box_known and self._box_value is None):
            self._empty_boxes()
        self._box_known, self._box_value = True, None
        self.version += 1

    # one launch each (a field's to_numpy / from_numpy costs ~10 x more, and these run per mark)
    @ti.kernel
    def _empty_boxes(self):
        for k in range(self.capacity):  # not self.slabs: ``use`` changes it, a kernel keeps its constants
            for a in ti.static(range(3)):
                self.slab_box[k, 2 * a] = _BIG
                self.slab_box[k, 2 * a + 1] = -1
        for a in range(4):
            self.box[2 * a] = _BIG
            self.box[2 * a + 1] = -1

    @ti.kernel
    def _read_box(self) -> ti.types.vector(8, ti.i32):
        return ti.Vector([self.box[a] for a in ti.static(range(8))])

    # ------------------------------------------------------------------ kernels
    @ti.func
    def _axis_range(self, x, reach, axis: ti.template()):
        """Inclusive index range of cells along ``axis`` whose centre is within ``reach`` of x."""
        o = ti.static(self._origin[axis])
        h = ti.static(self._spacing[axis])
        n = ti.static(self.grid.shape[axis])
        a = ti.max(ti.cast(ti.ceil((x - reach - o) / h - 0.5), ti.i32), 0)
        b = ti.min(ti.cast(ti.floor((x + reach - o) / h - 0.5), ti.i32), n - 1)
        return a, b

    @ti.func
    def _slab_active(self, win: ti.template(), c, k, s, ds) -> bool:
        lo = win[c, k, 0]
        hi = win[c, k, 1]
        return lo <= hi and s >= lo - ds and s <= hi + ds

    @ti.kernel
    def _mark(self, verts: ti.types.ndarray(ndim=3), cnt: ti.types.ndarray(ndim=1),
              arcs: ti.types.ndarray(ndim=2), win: ti.types.ndarray(ndim=3), spans: ti.types.ndarray(ndim=2),
              reach: ti.f64):
        real = self._real
        o = ti.static(self._origin)
        h = ti.static(self._spacing)
        r = ti.cast(reach, real)
        r2 = r * r
        for c, v in ti.ndrange(verts.shape[0], verts.shape[1]):
            n = cnt[c]
            if v < n:
                ds = ti.cast(0.0, real)
                if n > 1:
                    ds = (arcs[c, n - 1] - arcs[c, 0]) / (n - 1)
                s = arcs[c, v]
                k0 = self.capacity  # none yet
                k1 = -1
                for k in range(spans[c, 0], spans[c, 1] + 1):  # only where c's windows are not empty
                    if self._slab_active(win, c, k, s, ds):
                        k0 = ti.min(k0, k)
                        k1 = k
                x = ti.Vector([verts[c, v, 0], verts[c, v, 1], verts[c, v, 2]])
                i0, i1 = self._axis_range(x[0], r, 0)
                j0, j1 = self._axis_range(x[1], r, 1)
                l0, l1 = 0, 0
                if ti.static(not self._planar):
                    l0, l1 = self._axis_range(x[2], r, 2)
                if k0 <= k1 and i0 <= i1 and j0 <= j1 and l0 <= l1:
                    ti.atomic_min(self.box[0], k0)
                    ti.atomic_max(self.box[1], k1)
                    ti.atomic_min(self.box[2], i0)
                    ti.atomic_max(self.box[3], i1)
                    ti.atomic_min(self.box[4], j0)
                    ti.atomic_max(self.box[5], j1)
                    ti.atomic_min(self.box[6], l0)
                    ti.atomic_max(self.box[7], l1)
                    for k in range(k0, k1 + 1):
                        if self._slab_active(win, c, k, s, ds):
                            self._grow_slab_box(k, i0, i1, j0, j1, l0, l1)
                    for i, j in ti.ndrange((i0, i1 + 1), (j0, j1 + 1)):
                        dx = o[0] + (i + 0.5) * h[0] - x[0]
                        dy = o[1] + (j + 0.5) * h[1] - x[1]
                        rest = r2 - dx * dx - dy * dy
                        if rest >= 0:
                            # The ball meets this (i, j) column in one run of cells: no per-cell test.
                            la, lb = 0, 0
                            if ti.static(not self._planar):
                                la, lb = self._axis_range(x[2], ti.sqrt(rest), 2)
                            for k in range(k0, k1 + 1):
                                if self._slab_active(win, c, k, s, ds):
                                    for l in range(la, lb + 1):
                                        # Every writer stores 1: the race is benign.
                                        self.scratch[k, i, j, l] = ti.u8(1)

    @ti.func
    def _grow_slab_box(self, k, i0, i1, j0, j1, l0, l1):
        ti.atomic_min(self.slab_box[k, 0], i0)
        ti.atomic_max(self.slab_box[k, 1], i1)
        ti.atomic_min(self.slab_box[k, 2], j0)
        ti.atomic_max(self.slab_box[k, 3], j1)
        ti.atomic_min(self.slab_box[k, 4], l0)
        ti.atomic_max(self.slab_box[k, 5], l1)

    @ti.func
    def _in_slab_box(self, k, i, j) -> bool:
        return (self.slab_box[k, 0] <= i <= self.slab_box[k, 1]) and (self.slab_box[k, 2] <= j <= self.slab_box[k, 3])

    @ti.func
    def _for_marked(self, k0, k1, i0, i1, j0, j1, body: ti.template(), sign, t0, t1, out: ti.template(),
                    flags: ti.template()):
        """``body(k, i, j, l, sign, t0, t1, out, flags)`` on every cell of each slab's box in slabs [k0, k1]
        ((i0..i1, j0..j1): the box of all of them). On CPU the slabs are walked in turn, each over
        its own box (a set's slabs hold short stretches of it: their boxes add up to far fewer
        columns than K x the whole box; Taichi 1.7 gives a CPU thread at least 512 consecutive
        iterations of a loop, so a loop over K < 513 slabs runs on one thread anyway); elsewhere a
        thread per (k, i, j) column of the whole box skips those outside slab k's box."""
        if ti.static(self._cpu):
            for k in range(k0, k1 + 1):
                for i, j in ti.ndrange((self.slab_box[k, 0], self.slab_box[k, 1] + 1),
                                       (self.slab_box[k, 2], self.slab_box[k, 3] + 1)):
                    for l in range(self.slab_box[k, 4], self.slab_box[k, 5] + 1):
                        body(k, i, j, l, sign, t0, t1, out, flags)
        else:
            for k, i, j in ti.ndrange((k0, k1 + 1), (i0, i1 + 1), (j0, j1 + 1)):
                if self._in_slab_box(k, i, j):
                    for l in range(self.slab_box[k, 4], self.slab_box[k, 5] + 1):
                        body(k, i, j, l, sign, t0, t1, out, flags)

    @ti.func
    def _add_cell(self, k, i, j, l, sign, t0, t1, out: ti.template(), flags: ti.template()):
        """flags: (clear, copy), both static."""
        clear, copy = ti.static(flags)
        # each count cell has one writer, so a plain read-modify-write; held (per cell, over the
        # slabs [t0, t1)) is shared by the slabs, so atomic. Cells the scratch does not hold (most
        # of a box) are only read: a store would dirty their lines of the count grid (far larger
        # than the caches), each written back
        s = ti.cast(self.scratch[k, i, j, l], ti.i32)
        if s != 0:
            old = ti.cast(self.count[k, i, j, l], ti.i32)
            c = old + sign * s
            self.count[k, i, j, l] = ti.cast(c, self.count.dtype)
            if t0 <= k < t1 and (old > 0) != (c > 0):
                ti.atomic_add(self.held[i, j, l], 1 if c > 0 else -1)
            if ti.static(clear):
                self.scratch[k, i, j, l] = ti.u8(0)
            if ti.static(copy):
                out[ti.atomic_add(self._cells_out[0], 1)] = self._flat(k, i, j, l)

    @ti.func
    def _clear_cell(self, k, i, j, l, unused_sign, unused_t0, unused_t1, unused_out: ti.template(),
                    unused_flags: ti.template()):
        self.scratch[k, i, j, l] = ti.u8(0)

    @ti.kernel
    def _add(self, sign: ti.i32, t0: ti.i32, t1: ti.i32, k0: ti.i32, k1: ti.i32, i0: ti.i32, i1: ti.i32,
             j0: ti.i32, j1: ti.i32, clear: ti.template(), copy: ti.template(),
             out: ti.types.ndarray(dtype=ti.i32, ndim=1)) -> ti.i32:
        # copy: each marked cell's flat index into out (the scratch of one agent: ``Marks``)
        self._cells_out[0] = 0
        self._for_marked(k0, k1, i0, i1, j0, j1, self._add_cell, sign, t0, t1, out, (clear, copy))
        return self._cells_out[0]

    @ti.kernel
    def _clear(self, k0: ti.i32, k1: ti.i32, i0: ti.i32, i1: ti.i32, j0: ti.i32, j1: ti.i32):
        self._for_marked(k0, k1, i0, i1, j0, j1, self._clear_cell, 0, 0, 0, self.held, ())

    @ti.func
    def _flat(self, k, i, j, l):
        return ((k * self.grid.shape[0] + i) * self.grid.shape[1] + j) * self.grid.shape[2] + l

    @ti.func
    def _unflat(self, f):
        """(k, i, j, l) of the flat index ``_flat`` gives."""
        nx, ny, nz = ti.static(self.grid.shape)
        return f // (nx * ny * nz), f // (ny * nz) % nx, f // nz % ny, f % nz

    @ti.kernel
    def _add_cells(self, cells: ti.types.ndarray(dtype=ti.i32, ndim=1), sign: ti.i32, t0: ti.i32, t1: ti.i32):
        # one set's cells are distinct, so each count cell has one writer; held is shared by the slabs
        for t in range(cells.shape[0]):
            k, i, j, l = self._unflat(cells[t])
            old = ti.cast(self.count[k, i, j, l], ti.i32)
            c = old + sign
            self.count[k, i, j, l] = ti.cast(c, self.count.dtype)
            if t0 <= k < t1 and (old > 0) != (c > 0):
                ti.atomic_add(self.held[i, j, l], 1 if c > 0 else -1)

    @ti.kernel
    def _restore(self, cells: ti.types.ndarray(dtype=ti.i32, ndim=1), box: ti.types.ndarray(dtype=ti.i32, ndim=1),
                 k0: ti.i32, rows: ti.types.ndarray(dtype=ti.i32, ndim=2)):
        for t in range(cells.shape[0]):
            k, i, j, l = self._unflat(cells[t])
            self.scratch[k, i, j, l] = ti.u8(1)
        for a in range(8):
            self.box[a] = box[a]
        for k, a in ti.ndrange(rows.shape[0], 6):
            self.slab_box[k0 + k, a] = rows[k, a]

    @ti.kernel
    def _forbidden(self, verts: ti.types.ndarray(ndim=3), cnt: ti.types.ndarray(ndim=1),
                   out: ti.types.ndarray(ndim=3), own: ti.i32, first: ti.i32, end: ti.i32):
        o = ti.static(self._origin)
        h = ti.static(self._spacing)
        shape = ti.static(self.grid.shape)
        for c, kk, v in ti.ndrange(verts.shape[0], end - first, verts.shape[1]):
            k = first + kk
            if v < cnt[c]:
                i = ti.min(ti.max(ti.cast(ti.floor((verts[c, v, 0] - o[0]) / h[0]), ti.i32), 0), shape[0] - 1)
                j = ti.min(ti.max(ti.cast(ti.floor((verts[c, v, 1] - o[1]) / h[1]), ti.i32), 0), shape[1] - 1)
                l = 0
                if ti.static(not self._planar):
                    l = ti.min(ti.max(ti.cast(ti.floor((verts[c, v, 2] - o[2]) / h[2]), ti.i32), 0), shape[2] - 1)
                others = ti.cast(self.count[k, i, j, l], ti.i32)
                if own:
                    others -= ti.cast(self.scratch[k, i, j, l], ti.i32)
                out[c, k, v] = ti.u8(1) if others > 0 else ti.u8(0)


def _spans(win: np.ndarray) -> np.ndarray:
    """int32 (C, 2): each candidate's first and last slab with a non-empty window in ``win``
    (C, K, 2) (K and -1 when none): a vertex scans only those (a flight spans a part of the
    horizon, and the scan of all K ran once per vertex)."""
    nonempty = win[..., 0] <= win[..., 1]
    k = win.shape[1]
    some = nonempty.any(axis=1)
    first = np.where(some, nonempty.argmax(axis=1), k)
    last = np.where(some, k - 1 - nonempty[:, ::-1].argmax(axis=1), -1)
    return np.stack([first, last], axis=1).astype(np.int32)


_KEPT = 4  # grids whose count grid is kept for reuse (one plan at a time uses one)
_kept: "collections.OrderedDict[Grid, Occupancy]" = collections.OrderedDict()


def slab_capacity(slabs: int) -> int:
    """``slabs`` rounded up to a quarter octave (at most 25 % more; 59 -> 64, 240 -> 256)."""
    step = max(1, 1 << max(int(slabs).bit_length() - 3, 0))
    return -(-int(slabs) // step) * step


def occupancy_for(grid: Grid, slabs: int) -> Occupancy:
    """The process's zeroed count grid over ``slabs`` slabs of ``grid``, shared by successive plans.
    Each instance compiles its own kernels, which stay in the process however the instance ends,
    so one per grid serves every slab count up to its capacity; a plan over more slabs replaces it
    by one of at least twice the capacity (the old one's fields are freed), and so do the grids
    beyond the ``_KEPT`` most recently used. One per (grid, slab count) grew a sweep over horizons
    by 4.7 MiB per plan of a small planar case, and a 3D sweep by 7-8 MiB. One plan at a time
    uses it."""
    occ = _kept.pop(grid, None)
    if occ is None or occ.capacity < slabs:
        capacity = slab_capacity(max(int(slabs), 2 * occ.capacity if occ is not None else 0))
        if occ is not None:
            occ.destroy()
        occ = Occupancy(grid, int(slabs), capacity=capacity)  # zeroed already
    else:
        occ.use(int(slabs))
    _kept[grid] = occ
    while len(_kept) > _KEPT:
        _kept.popitem(last=False)[1].destroy()
    return occ
