"""A launch's work in phases, each split in PARTS fixed parts that whichever CPU threads run it take.

Why. A solve of a few ten thousand cells is cheaper in one launch than in a launch per sweep, but a
single-threaded launch leaves the other core idle, and Taichi 1.7 gives each CPU thread a block of at
least ``runtime.CPU_TASK_ITEMS`` iterations, so a launch can start one worker per block and no more.
Workers must then wait for each other between sweeps; a barrier that waits for a *worker* deadlocks
when Taichi runs both blocks on one thread (one thread, or the other one late). Here a barrier waits
for the *parts* of a phase instead: each worker claims the phase's parts that are left, does them,
and waits only for parts that another running worker has claimed. Any number of threads, one
included, completes.

Guarantee. A phase's parts are fixed ranges of cells, whoever does them, and a phase's partial sums
are added in part order: the results do not depend on the thread count or on timing. Every worker
walks the same phases: control flow may depend only on kernel arguments and on phase sums (kept per
phase for the whole launch, so a worker that comes late reads what the others read). Counters and
sums are per phase, ``max_phases`` of them per launch; the last worker out resets the counters.

Memory order: a part's writes must be visible to a worker that has seen its count in ``dones``.
On x86-64 each atomic is a locked instruction, a full barrier, and the tests compare the results bit
for bit with a one-thread run; on arm64 that relies on the ordering Taichi gives its atomics, which
was not checked (no such machine here).
"""
import taichi as ti

PARTS = 2  # fixed, so that a plan does not depend on how many threads ran it


@ti.data_oriented
class Phases:
    """Counters for up to ``max_phases`` phases per launch; fields are placed in ``builder``."""

    def __init__(self, max_phases: int, builder: ti.FieldsBuilder) -> None:
        self.max_phases = int(max_phases)
        self.claims, self.dones = ti.field(ti.i32), ti.field(ti.i32)
        builder.dense(ti.i, self.max_phases).place(self.claims, self.dones)
        self.sums = ti.field(ti.f64)
        builder.dense(ti.ij, (self.max_phases, PARTS)).place(self.sums)
        self.cursor = ti.field(ti.i32)  # per worker: its current phase
        builder.dense(ti.i, PARTS).place(self.cursor)
        self.exits = ti.field(ti.i32)
        self.zero = ti.field(ti.i32)  # always 0: an addend the compiler cannot fold away
        builder.place(self.exits, self.zero)

    @ti.func
    def begin(self, w) -> ti.i32:
        """Worker w's first part of its current phase (>= PARTS: none left)."""
        return ti.atomic_add(self.claims[self.cursor[w]], 1)

    @ti.func
    def next(self, w, part, value) -> ti.i32:
        """Record ``part`` done with partial sum ``value``; the next part to do (>= PARTS: none)."""
        q = self.cursor[w]
        self.sums[q, part] = value
        ti.atomic_add(self.dones[q], 1)
        return ti.atomic_add(self.claims[q], 1)

    @ti.func
    def end(self, w) -> ti.f64:
        """Wait until every part of the phase is done; the phase's partial sums in part order."""
        q = self.cursor[w]
        while ti.atomic_add(self.dones[q], self.zero[None]) < PARTS:
            pass
        self.cursor[w] = q + 1
        total = ti.f64(0.0)
        for p in ti.static(range(PARTS)):
            total += self.sums[q, p]
        return total

    @ti.func
    def split(self, n, part, whole):
        """[first, end) of part ``part`` of n items: an equal share, or with ``whole`` all of
        them in part 0 (where a share would cost more to hand over than to do)."""
        i0, i1 = part * n // PARTS, (part + 1) * n // PARTS
        if whole:
            i0 = 0 if part == 0 else n
            i1 = n
        return i0, i1

    @ti.func
    def finish(self, w):
        """Worker w leaves the launch; the last one out resets the counters for the next launch."""
        if ti.atomic_add(self.exits[None], 1) == PARTS - 1:
            for q in range(self.cursor[w]):
                self.claims[q] = 0
                self.dones[q] = 0
            for p in ti.static(range(PARTS)):
                self.cursor[p] = 0
            self.exits[None] = 0
